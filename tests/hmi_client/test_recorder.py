"""The recorder against real soft-PLC processes: restarts, gaps, no duplicates, torn lines."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import pytest

from hmi_client import data
from hmi_client.config import PlcConnection
from hmi_client.recorder import Recorder
from hmi_client.tags import TagClient
from tests.conftest import free_port
from tests.rows import sample_row


def test_recorder_survives_a_plc_restart(plc_process: Any, tmp_path: Path) -> None:
    port = free_port()
    plc = plc_process("--port", str(port), "--speed", "10")
    conn = PlcConnection(port=port, retries=0, backoff_s=0.1, backoff_max_s=0.3, timeout_s=1)
    rec = Recorder(TagClient(conn), tmp_path)
    restarted: list[Any] = []

    async def scenario() -> None:
        stop = asyncio.Event()
        task = asyncio.create_task(rec.run(stop))
        await asyncio.sleep(2.0)
        await asyncio.to_thread(plc.stop)
        await asyncio.sleep(1.0)
        restarted.append(await asyncio.to_thread(plc_process, "--port", str(port), "--speed", "10"))
        await asyncio.sleep(2.0)
        stop.set()
        await asyncio.wait_for(task, timeout=10)

    asyncio.run(asyncio.wait_for(scenario(), timeout=60))
    rows = data.read_rows(tmp_path)
    runs = [[r for r in rows if r.plc_run == k] for k in (0, 1)]
    assert len(runs[0]) >= 10 and len(runs[1]) >= 10, (len(runs[0]), len(runs[1]))
    assert {r.plc_run for r in rows} == {0, 1}
    first_after = runs[1][0]
    assert first_after.has(data.FLAG_RESTART) and first_after.has(data.FLAG_RECONNECT)
    keys = [(r.plc_run, r.scan) for r in rows]
    assert len(keys) == len(set(keys)), "duplicate samples"
    for run_rows in runs:
        scans = [r.scan for r in run_rows]
        assert scans == sorted(scans)
        assert all(s % 10 == 0 for s in scans)  # level-loop samples only
    events = data.read_events(tmp_path)
    assert [e["event"] for e in events] == ["recording_start", "plc_lost", "plc_back"]
    assert events[0]["pv_span"] == [0.0, 100.0]  # what a history reader takes the PV's span from
    assert rec.stats.reconnects == 1 and rec.stats.restarts == 1


def test_recorder_keeps_up_and_keys_rows_on_plc_time(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "20")
    rec = Recorder(TagClient(PlcConnection(port=plc.port)), tmp_path)

    async def go() -> None:
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(3.0, stop.set)
        await asyncio.wait_for(rec.run(stop), timeout=20)

    asyncio.run(go())
    rows = data.read_rows(tmp_path)
    assert len(rows) >= 30
    scans = [r.scan for r in rows]
    assert len(set(scans)) == len(scans)
    assert [r.plant_time_s for r in rows] == pytest.approx([s * 0.1 for s in scans])
    # every sample between the first and last row is there, or counted as missed
    expected = (scans[-1] - scans[0]) // 10 + 1
    assert len(rows) + sum(r.missed for r in rows[1:]) == expected
    assert rows[0].kp == pytest.approx(4.0) and rows[0].ki == pytest.approx(4 / 60)


def test_missed_samples_are_recorded_as_a_gap(plc_process: Any, tmp_path: Path) -> None:
    plc = plc_process("--speed", "50")
    rec = Recorder(TagClient(PlcConnection(port=plc.port)), tmp_path, rate_hz=5)  # far too slow

    async def go() -> None:
        stop = asyncio.Event()
        asyncio.get_running_loop().call_later(2.0, stop.set)
        await asyncio.wait_for(rec.run(stop), timeout=20)

    asyncio.run(go())
    rows = data.read_rows(tmp_path)
    gaps = [r for r in rows if r.has(data.FLAG_GAP)]
    assert gaps and all(r.missed > 0 for r in gaps)
    assert rec.stats.missed == sum(r.missed for r in rows)


def test_a_torn_last_line_is_never_read(tmp_path: Path) -> None:
    f = data.AppendOnlyCsv(tmp_path / "process-x.csv")
    row = sample_row(wall_time=1.0, scan=10, plant_time_s=1.0, pv=59.0, out=30.0, u_hat=30.0)
    f.append(row)
    f.append(row.replace(scan=20))
    f.close()
    line = ",".join(
        repr(v) if isinstance(v, float) else str(v) for v in row.replace(scan=30).values()
    )
    cut = len(line) // 3
    with open(tmp_path / "process-x.csv", "a", encoding="utf-8") as torn:
        torn.write(line[:cut])  # a crash mid-row
    rows, cursor = data.read_new_rows(tmp_path)
    assert [r.scan for r in rows] == [10, 20]
    assert data.read_rows(tmp_path / "process-x.csv") == rows  # one file reads as its directory
    more, cursor = data.read_new_rows(tmp_path, cursor)
    assert more == []
    with open(tmp_path / "process-x.csv", "a", encoding="utf-8") as rest:
        rest.write(line[cut:] + "\n")
    more, _ = data.read_new_rows(tmp_path, cursor)
    assert [r.scan for r in more] == [30]  # the line, once complete, is read exactly once


OLD_HEADER = (  # the column order of files recorded before the sample block was declared once
    "wall_time,plc_run,scan,plant_time_s,episode,sp,pv,out,u_hat,gain,reset,rate,kp,ki,kd,ktau,"
    "auto,flow_pv,pump_pct,valve_pct,flow_gain,fallbacks,missed,flags"
)


def test_files_are_read_by_their_header(tmp_path: Path) -> None:
    row = sample_row(wall_time=1.0, scan=10, pv=59.0, flags="gap")
    by_name = dict(zip(data.COLUMNS, row.values(), strict=True))
    old = OLD_HEADER.split(",")
    (tmp_path / "process-old.csv").write_text(
        OLD_HEADER + "\n" + ",".join(str(by_name[c]) for c in old) + "\n"
    )
    newer = {c: by_name[c] for c in data.COLUMNS if c not in old}  # columns added since

    def as_read(rows: list[data.Row]) -> list[data.Row]:
        return [r.replace(**newer) for r in rows]

    assert as_read(data.read_rows(tmp_path / "process-old.csv")) == [row]
    with open(tmp_path / "process-old.csv", "a", encoding="utf-8") as f:
        f.write(",".join(str(by_name[c]) for c in old) + "\n")
    offsets = {"process-old.csv": len(OLD_HEADER) + 1}  # a cursor checkpointed without headers
    assert as_read(data.read_new_rows(tmp_path, data.Cursor(offsets))[0]) == [row, row]
    (tmp_path / "process-bad.csv").write_text("wall_time,scan\n1.0,10\n")
    with pytest.raises(ValueError, match=r"no column .*pv"):
        data.read_rows(tmp_path / "process-bad.csv")


def test_a_column_added_after_a_file_was_written_reads_as_absent(tmp_path: Path) -> None:
    row = sample_row(scan=10, pv=59.0)
    keep = [c for c in data.COLUMNS if c not in ("flow_gain", "missed", "flags")]
    by_name = dict(zip(data.COLUMNS, row.values(), strict=True))
    (tmp_path / "process-old.csv").write_text(
        ",".join(keep) + "\n" + ",".join(str(by_name[c]) for c in keep) + "\n"
    )
    (got,) = data.read_rows(tmp_path / "process-old.csv")
    assert math.isnan(got.flow_gain) and got.missed == 0 and got.flags == ""
    assert got.replace(flow_gain=row.flow_gain) == row
