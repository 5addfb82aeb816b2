"""A plant's history, read and screened: the HMI's recordings and a historian's CSV export."""

from __future__ import annotations

import csv
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest

from hmi_client import data, historian
from hmi_client.historian import HistoryError, HistoryRefused, check_excitation, read_export, screen

COLUMNS = "time=Timestamp,pv=LIC101.PV,sp=LIC101.SP,out=LIC101.OP,mode=LIC101.MODE,gain=LIC101.GAIN,reset=LIC101.RESET,rate=LIC101.RATE"
T0 = datetime(2026, 3, 1, 6, 0, tzinfo=UTC).timestamp()


def export(rows: list[data.Row], path: Path, *, mode: list[str] | None = None,
           stamps: list[float] | None = None, out: list[float] | None = None,
           pv: list[float] | None = None) -> Path:  # fmt: skip
    """The rows as a historian would export them: its own column names, ISO stamps."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["Timestamp", "LIC101.PV", "LIC101.SP", "LIC101.OP", "LIC101.MODE",
                    "LIC101.GAIN", "LIC101.RESET", "LIC101.RATE", "FIC102.PV"])  # fmt: skip
        for i, r in enumerate(rows):
            t = stamps[i] if stamps is not None else T0 + r.plant_time_s
            w.writerow([datetime.fromtimestamp(t, UTC).isoformat(), pv[i] if pv else r.pv, r.sp,
                        out[i] if out else r.out, mode[i] if mode else "AUTO", r.gain, r.reset,
                        r.rate, r.flow_pv])  # fmt: skip
    return path


def read(path: Path, columns: str = COLUMNS) -> historian.History:
    return read_export(path, historian.parse_columns(columns), sample_s=1.0, span=(0.0, 100.0))


def test_a_recording_is_read_as_it_is(operations_record: Path) -> None:
    h = historian.read_recorded(operations_record)
    scr = screen(h)
    check_excitation(scr)
    rep = scr.report()
    assert h.dt_s == 1.0 and h.span == (0.0, 100.0) and not h.notes  # the span the run logged
    assert rep["used_fraction"] > 0.95 and rep["tunings"] == 2 and rep["setpoint_moves"] >= 3
    assert {round(s.kp, 3) for s in scr.segments} == {2.997, round(float(h.kp[-1]), 3)}


def test_an_export_reads_like_the_recording(operations_record: Path, tmp_path: Path) -> None:
    rows = data.read_rows(operations_record)
    h = read(export(rows, tmp_path / "lic101.csv"))
    rec = historian.read_recorded(operations_record)
    assert len(h) == len(rec)
    assert np.allclose(h.pv, rec.pv) and np.allclose(h.out, rec.out)
    assert np.allclose(h.kp, rec.kp, rtol=1e-6) and np.allclose(h.ki, rec.ki, rtol=1e-5)
    assert screen(h).report()["tunings"] == 2


def test_gaps_repeats_manual_and_saturation_are_found_and_reported(
    operations_record: Path, tmp_path: Path
) -> None:
    rows = data.read_rows(operations_record)
    n = len(rows)
    stamps = [T0 + r.plant_time_s for r in rows]
    keep = [i for i in range(n) if not 2000 <= i < 2120]  # two minutes missing
    keep.insert(100, 100)  # a row exported twice: a repeated stamp
    mode = ["AUTO"] * n
    mode[4000:4600] = ["MAN"] * 600  # ten minutes in manual
    out = [r.out for r in rows]
    out[6000:6300] = [100.0] * 300  # five minutes at the output's high limit
    h = read(export([rows[i] for i in keep], tmp_path / "x.csv", stamps=[stamps[i] for i in keep],
                    mode=[mode[i] for i in keep], out=[out[i] for i in keep]))  # fmt: skip
    rep = screen(h).report()
    assert rep["repeated_stamps_dropped"] == 1
    why = rep["not_used_s"]
    assert why["manual"] == pytest.approx(600, abs=2)
    assert why["output saturated"] == pytest.approx(300 + 60, abs=2)  # and the minute after
    assert why["after a gap, restart or fallback"] == pytest.approx(60, abs=2)
    assert rep["used_hours"] < rep["hours"] - 0.25


def test_a_loop_in_manual_throughout_is_refused(operations_record: Path, tmp_path: Path) -> None:
    rows = data.read_rows(operations_record)[:5000]
    h = read(export(rows, tmp_path / "m.csv", mode=["MAN"] * len(rows)))
    with pytest.raises(HistoryRefused, match="manual throughout"):
        check_excitation(screen(h))


def test_data_without_moves_or_upsets_are_refused(operations_record: Path, tmp_path: Path) -> None:
    rows = data.read_rows(operations_record)[:3000]
    # a loop held at its setpoint all along: the PV within noise of it, no move, no upset
    steady = [r.replace(sp=60.0, pv=60.0 + 0.01 * np.sin(i)) for i, r in enumerate(rows)]
    h = read(export(steady, tmp_path / "q.csv"))
    with pytest.raises(HistoryRefused, match="too little excitation: no setpoint changes"):
        check_excitation(screen(h))


def test_data_that_are_not_a_closed_level_loop_are_refused(
    operations_record: Path, tmp_path: Path
) -> None:
    rows = data.read_rows(operations_record)[:6000]
    rng = np.random.default_rng(0)
    walk = list(50.0 + np.cumsum(rng.normal(0, 0.3, len(rows))))  # a PV that ignores the loop
    h = read(export(rows, tmp_path / "w.csv", pv=walk))
    with pytest.raises(HistoryRefused, match="not a closed level loop"):
        check_excitation(screen(h))


@pytest.mark.parametrize(
    ("columns", "needle"),
    [
        ("time=Timestamp,pv=LIC101.PV,sp=LIC101.SP", "no out"),
        ("time=Timestamp,pv=LIC101.PV,sp=LIC101.SP,out=LIC101.OUT", "no column 'LIC101.OUT'"),
        ("time=Timestamp,pv=LIC101.PV,sp=LIC101.SP,out=LIC101.OP,speed=X", "unknown key 'speed'"),
        ("time=Timestamp,pv=LIC101.PV,sp=LIC101.SP,out=LIC101.OP,kp=A,gain=LIC101.GAIN", "not both"),
        ("time", "not KEY=COLUMN"),
    ],
)
def test_a_bad_column_map_names_what_is_wrong(
    columns: str, needle: str, operations_record: Path, tmp_path: Path
) -> None:
    path = export(data.read_rows(operations_record)[:50], tmp_path / "c.csv")
    with pytest.raises(HistoryError, match=needle):
        read(path, columns)


def test_a_bad_value_names_its_line_and_column(operations_record: Path, tmp_path: Path) -> None:
    path = export(data.read_rows(operations_record)[:50], tmp_path / "v.csv")
    lines = path.read_text().splitlines()
    cells = lines[7].split(",")
    cells[1] = "Bad Input"
    lines[7] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(HistoryError, match=r"line 8: LIC101.PV: 'Bad Input' is not a number"):
        read(path)
    with pytest.raises(HistoryError, match="--sample-s"):
        read_export(path, historian.parse_columns(COLUMNS), sample_s=0, span=(0, 100))
