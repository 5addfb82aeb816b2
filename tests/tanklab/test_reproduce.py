"""`tanklab reproduce` shortened (2 episodes, short holds) at max speed, as a user runs it, and
the report's parts checked against each other and against the raw data they came from."""

from __future__ import annotations

import asyncio
import csv
import json
import math
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

from hc900 import Tuning
from hmi_client.analysis.evaluation import Evaluation, Metrics, summarise
from hmi_client.config import PlcConnection
from hmi_client.data import read_rows
from loopmath.model import LoopModel
from rl_agent.config import AgentConfig
from rl_agent.history import EpisodeLog
from rl_agent.session import train_in_lab
from tanklab import outdir, report
from tanklab.report import mean_std, ordering, tables
from tanklab.results import StudyResults, StudyTuning
from tanklab.study import fresh_rig
from tests.tanklab.helpers import run_tanklab

SHORT = ["--seeds", "1", "--episodes", "2", "--hold-s", "60", "--eval-hold-s", "60", "--settle-s", "30",
         "--step-hold-s", "400", "--tc", "20", "--tc", "30", "--best-budget", "4",
         "--bo-budget", "3"]  # fmt: skip
PNG = b"\x89PNG\r\n\x1a\n"
# a shortened study takes one to two minutes on a 2-core machine; the fixture runs one
pytestmark = pytest.mark.timeout(900)


def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return run_tanklab("reproduce", *args, timeout=timeout)


_STUDY: list[tuple[Path, dict[str, Any], str]] = []


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any], str]:
    # once per process: pytest-xdist's worker tears a module fixture down when its queue runs
    # short and builds it again for the next test (the study, a minute, ran twice)
    if not _STUDY:
        out = tmp_path_factory.mktemp("reproduce") / "study"
        r = run("--out", str(out), *SHORT)
        assert r.returncode == 0, r.stderr[-3000:]
        results = json.loads((out / "results.json").read_text(encoding="utf-8"))
        _STUDY.append((out, results, r.stdout + r.stderr))
    return _STUDY[0]


def test_the_study_writes_every_part_of_the_report(study: tuple[Path, dict[str, Any], str]) -> None:
    out, res, text = study
    assert (out / "report.md").stat().st_size > 1000
    for name in ("evaluation", "step_test", "training_heatmap", "gains", "learning_curve"):
        png = Path(res["files"]["figures"][name])
        assert png.parent == out / "figures"
        assert png.read_bytes()[:8] == PNG and png.stat().st_size > 10_000, name
    for name in ("tunings", "metrics", "nominal", "robustness", "learning_curve"):
        assert Path(res["files"][name]).exists(), name
    # the grid of the paper: 3 RL experiments, the SIMC Tc asked for, relay slow and fast;
    # then the peers: the pretrained agent from both starts, BO with its budget and the
    # best-PID search; each evaluated nominally and under both robustness conditions
    assert list(res["tunings"]) == ["rl_kp4_s0", "rl_kp2_s0", "rl_kp4c_s0", "meta_kp4_s0",
                                    "meta_kp2_s0", "simc_tc20", "simc_tc30", "amigo",
                                    "relay_slow", "relay_fast", "bo", "best",
                                    "robust_best"]  # fmt: skip
    # the pretrained agent: 3 episodes (the default), its first write past the trust region
    for key in ("meta_kp4_s0", "meta_kp2_s0"):
        hist = res["training"][key]["history"]
        assert [h["episode"] for h in hist] == [0, 1, 2, 3]
        assert max(hist[1][g] / hist[0][g] for g in ("kp", "ki", "kd")) > 1.25
    assert "meta-RL (pretrained), 3 episodes (2 runs)" in res["tables"]["nominal"]
    assert res["verdict"]["meta"].startswith("meta-RL (pretrained), 3 episodes (2 runs): IAE")
    assert "and the pretrained agent: meta-RL (pretrained)" in text
    # each search ran its budget, and its best is its row; BO tries SIMC Tc=20 of the fitted
    # model first (a PI: kd at its floor), the oracle the fitted second-lag model's optima
    for key, budget in (("bo", 3), ("best", 4)):
        s = res["searches"][key]
        assert len(s["trials"]) == budget
        if key == "bo":
            assert s["trials"][0]["kd"] == pytest.approx(1e-3)
        else:
            assert [t["phase"] for t in s["trials"]] == ["start"] * 4
            assert s["trials"][0]["kd"] > 5.0
        b = s["trials"][s["best_trial"] - 1]
        assert (b["kp"], b["ki"]) == (res["tunings"][key]["kp"], res["tunings"][key]["ki"])
        with open(Path(res["data"]) / "search" / key / "search.csv", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))  # the history, a row per trial, on the PLC or batch
        assert [int(r["trial"]) for r in rows] == list(range(1, budget + 1))
        assert float(rows[s["best_trial"] - 1]["kp"]) == pytest.approx(b["kp"])
    for name, ev in res["evaluations"].items():
        assert set(ev) == {"nominal", "valve50", "flowkp50"}, name
    # progress: which run, and the time left
    assert "[1/" in text and "min left" in text and "evaluate relay fast, flowkp50" in text
    assert "the paper's ordering" in text and res["wall_s"] > 0


def test_numbers_agree_between_json_csv_report_and_raw_data(
    study: tuple[Path, dict[str, Any], str],
) -> None:
    out, res, _ = study
    per = res["tables"]["per_tuning"]
    # metrics.csv holds the same numbers as results.json
    with open(out / "metrics.csv", encoding="utf-8") as f:
        for row in csv.DictReader(f):
            for k in ("iae", "ise", "tv", "tv_u", "os_pct", "ms"):
                assert float(row[k]) == pytest.approx(per[row["tuning"]][row["condition"]][k])
    # the evaluation's metrics are those of its recorded data
    for name in ("simc_tc20", "rl_kp4_s0", "relay_fast"):
        ev = res["evaluations"][name]["valve50"]
        again = summarise(read_rows(Path(ev["data_file"])))
        assert again["iae"] == pytest.approx(ev["average"]["iae"])
        assert again["os_pct"] == pytest.approx(ev["average"]["os_pct"])
    # the RL row is the mean and std of the RL runs
    rl = [n for n, t in res["tunings"].items() if t["family"] == "rl"]
    m, s = res["tables"]["nominal"]["RL (3 runs)"]["iae"]
    assert m == pytest.approx(sum(per[n]["nominal"]["iae"] for n in rl) / 3)
    assert s == pytest.approx(mean_std([per[n]["nominal"]["iae"] for n in rl])[1])
    # the tuned gains are the agent's last written gains
    for n in rl:
        gains_csv = Path(res["training"][n]["data_dir"]) / "agent" / "gains.csv"
        with open(gains_csv, encoding="utf-8") as f:
            last = list(csv.DictReader(f))[-1]
        assert float(last["kp"]) == pytest.approx(res["tunings"][n]["kp"])
        assert float(last["ki"]) == pytest.approx(res["tunings"][n]["ki"])
    # report.md shows the same numbers and the same verdict
    md = (out / "report.md").read_text(encoding="utf-8")
    assert f"| RL (3 runs) | ours | {m:.2f} ± {s:.2f} |" in md
    simc = per["simc_tc20"]["nominal"]
    assert f"| SIMC Tc=20 | ours | {simc['iae']:.2f} | {simc['ise']:.2f} |" in md
    assert ("**Reproduced**" in md) == res["verdict"]["reproduced"]
    # every row's IAE as a ratio to the best PID's
    # every row's IAE as a ratio to the robust best PID's (on the batch, with the study's timing)
    ratio = res["tables"]["iae_vs_best"]["nominal"]
    assert res["tables"]["iae_vs_best"]["against"] == "robust best PID (oracle --robust)"
    assert ratio["robust best PID (oracle --robust)"] == pytest.approx(1.0)
    assert ratio["SIMC Tc=20"] == pytest.approx(simc["iae"] / per["robust_best"]["nominal"]["iae"])
    assert f"| {ratio['SIMC Tc=20']:.2f} |" in md
    assert res["tables"]["robustness_cost"] == pytest.approx(
        per["robust_best"]["nominal"]["iae"] / per["best"]["nominal"]["iae"]
    )
    assert f"the robust best's nominal IAE is {res['tables']['robustness_cost']:.2f} times" in md
    b = res["tunings"]["best"]
    assert f"found by the oracle (`loopmath.oracle`: a direct search from the step test's models, 4 evaluations at most, each the paper's sequence on the batched rig, noise-free; its row is measured over Modbus): best PID (oracle), kp {b['kp']:.3f}" in md
    # results.json reads back (a metric that does not exist is null there, NaN in the model)
    # and gives the same tables
    back = StudyResults.model_validate({k: v for k, v in res.items() if k in StudyResults.model_fields})
    again = report._json_safe(tables(back.tunings, back.evaluations, back.load, back.load_limit,
                                     back.model.tau))  # fmt: skip
    assert again["robust"] == res["tables"]["robust"] and again["nominal"] == res["tables"]["nominal"]
    # the robust table: each tuning's conditions as measured, its load step on the batch
    rob = res["tables"]["robust"]
    assert set(res["load"]) == set(res["tunings"]) and res["load_limit"] > 0
    assert res["tables"]["load_limit"] == res["load"]["simc_tc20"]  # the study's own SIMC row
    assert rob["SIMC Tc=20"]["load_ratio"] == pytest.approx(1.0)
    for n, t in res["tunings"].items():
        r = rob[t["label"]]
        assert r["merit"] == pytest.approx(sum(per[n][c]["iae"] for c in res["evaluations"][n]) / 3)
        assert r["load_iae"] == res["load"][n] and r["ti_over_tau"] == pytest.approx(
            t["kp"] / t["ki"] / res["model"]["tau"])
    # Ms on the rig's own response per condition, beside the models' (the robust table's cells)
    for n, t in res["tunings"].items():
        rig = res["rig_ms"][n]
        assert set(rig) == {"nominal", "valve50", "flowkp50"} and min(rig.values()) > 1.0, n
        cells = "/".join(f"{rig[c]:.2f}" for c in ("nominal", "valve50", "flowkp50"))
        assert f"| {cells} | {t['ms']:.2f} / {t['ms_check']:.2f} |" in md, n
    rs = res["searches"]["robust_best"]
    assert len(rs["trials"]) == 600 and rs["feasible"]
    assert rs["trials"][rs["best_trial"] - 1]["kp"] == res["tunings"]["robust_best"]["kp"]
    assert ("within the agent's bounds" in md) == (b["kd"] <= 20.0)
    for c in res["verdict"]["checks"]:
        assert f"- {'✓' if c['holds'] else '✗'} {c['check']}: {c['detail']}" in md
    # the fitted model and the paper's, side by side
    assert f"| ours (fitted) | {res['model']['K']:.3f} |" in md and "| paper | 3.44 |" in md
    # and the one with a second lag, that the agent checks its tunings against
    lag = res["check_model"]
    assert f"| ours, second lag (the agent's stability check) | {lag['K']:.3f} |" in md
    assert lag["tau2"] > 0 and lag["theta"] < res["model"]["theta"]
    # each tuning's Ms against both models; the agent's are within its check's wall on the
    # second-lag one
    wall = AgentConfig().max_ms
    for n, t in res["tunings"].items():
        assert t["ms_check"] > 1.0 and t["ms"] > 1.0, n
        row = f"| {t['label']} | {t['kp']:.4f} |"
        assert any(line.startswith(row) and line.endswith(f"| {t['ms_check']:.3f} |")
                   for line in md.splitlines()), n  # fmt: skip
    assert all(res["tunings"][n]["ms_check"] <= wall + 2e-3 for n in rl)
    with open(out / "tunings.csv", encoding="utf-8") as f:
        for r in csv.DictReader(f):
            assert float(r["ms_check"]) == pytest.approx(res["tunings"][r["tuning"]]["ms_check"])
    # the learning curve has the initial gains and one point per episode for every run
    with open(out / "learning_curve.csv", encoding="utf-8") as f:
        curve = list(csv.DictReader(f))
    # (the 3 RL runs' 2 episodes, the 2 pretrained runs' 3)
    rl_curve = [r for r in curve if r["run"].startswith("rl_")]
    assert len(rl_curve) == 3 * 3 and {r["episode"] for r in rl_curve} == {"0", "1", "2"}
    meta_curve = [r for r in curve if r["run"].startswith("meta_")]
    assert len(meta_curve) == 2 * 4 and {r["episode"] for r in meta_curve} == {"0", "1", "2", "3"}


def test_a_study_is_repeatable_bit_for_bit(
    study: tuple[Path, dict[str, Any], str], tmp_path: Path
) -> None:
    """Lockstep, the plant held between runs, seeded agents: the same numbers again, also where
    a previous study was (refused without --overwrite: its data would be read with the new)."""
    out, first, _ = study
    assert {p.name for p in out.iterdir()} <= set(outdir.STUDY)
    shutil.copytree(out, tmp_path / "again", symlinks=True)
    before = {str(p): p.stat().st_mtime_ns for p in (tmp_path / "again").rglob("*")}
    refused = run("--out", str(tmp_path / "again"), *SHORT, timeout=60)
    assert refused.returncode == 2 and "holds a previous run (runs, logs" in refused.stderr
    assert {str(p): p.stat().st_mtime_ns for p in (tmp_path / "again").rglob("*")} == before
    r = run("--out", str(tmp_path / "again"), "--overwrite", *SHORT)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "replaced the previous run" in r.stderr
    again = json.loads((tmp_path / "again" / "results.json").read_text(encoding="utf-8"))
    assert again["tables"] == first["tables"]
    assert again["tunings"] == first["tunings"]
    assert again["verdict"] == first["verdict"]


def test_an_rl_run_of_the_study_does_not_depend_on_what_ran_before_it(
    study: tuple[Path, dict[str, Any], str], plc_process: Any, tmp_path: Path
) -> None:
    """Each RL run starts from ``fresh_rig`` (the PLC reseeded, the rig at rest, the run's
    setpoint and starting gains), so the study's kp = 2 run of seed 0, after the step test,
    the relay, the searches and the kp = 4 run on the same PLC, is gain for gain and sample for
    sample the run on a soft-PLC that ran nothing before it."""
    _, res, _ = study
    m = res["check_model"]
    model = LoopModel(k=m["K"], tau=m["tau"], tau2=m["tau2"], theta=m["theta"])
    cfg = AgentConfig(seed=0, init_kp=2.0, model=model)
    kp, ki, kd, ktau = cfg.initial_gains
    plc = plc_process("--speed", "max", "--start-held", "--seed", "7")  # another stream at first
    conn = PlcConnection(port=plc.port)
    hist: list[EpisodeLog] = []

    async def alone() -> None:
        await fresh_rig(conn, seed=0, every=10, sp=60.0,
                        gains=Tuning(kp=kp, ki=ki, kd=kd, ktau=ktau))  # fmt: skip
        await train_in_lab(conn, cfg, tmp_path / "alone", episodes=res["config"]["episodes"],
                           hold_s=res["config"]["hold_s"], on_episode=hist.append, release=False)  # fmt: skip

    asyncio.run(asyncio.wait_for(alone(), timeout=300))
    # the episodes' IAE and return are the plant's (its noise, the exploration steps, where
    # the rig was): without the reset they differ from the first episode on
    runs = [(h.episode, h.kp, h.ki, h.kd, h.iae, h.ret) for h in hist]
    in_study = [(h["episode"], h["kp"], h["ki"], h["kd"], h["iae"], h["return"])
                for h in res["training"]["rl_kp2_s0"]["history"][1:]]  # fmt: skip
    assert len(runs) == 2 and runs == in_study
    study_rows = read_rows(next(Path(res["training"]["rl_kp2_s0"]["data_dir"]).glob("*.csv")))
    alone_rows = read_rows(next((tmp_path / "alone").glob("*.csv")))
    assert len(study_rows) == len(alone_rows) > 200
    assert [(r.pv, r.out, r.episode) for r in study_rows] == [
        (r.pv, r.out, r.episode) for r in alone_rows
    ]


Fake = tuple[dict[str, StudyTuning], dict[str, dict[str, Evaluation]]]


def _fake(values: dict[str, tuple[str, dict[str, float]]]) -> Fake:
    """Tunings with given nominal metrics (and the same under the two other conditions)."""
    tun, ev = {}, {}
    for name, (family, m) in values.items():
        label = {"simc_tc20": "SIMC Tc=20", "relay_slow": "relay slow", "best": "best PID"}.get(
            name, name
        )
        tun[name] = StudyTuning(label=label, family=family, ms=1.3, kp=1.0, ki=0.01, kd=0.0,
                           gain=1.0, reset=0.6, rate=0.0, mode="slow" if family == "relay" else None,
                           tc=20.0 if name == "simc_tc20" else None)  # fmt: skip
        full = {"iae": 1.0, "ise": 1.0, "tv": 1.0, "tv_u": 1.0, "os_pct": 1.0, "st_s": 1.0, **m}
        ev[name] = {
            c: Evaluation(condition=c, gains=None, steps={}, average=Metrics.of(full), data_file="")
            for c in ("nominal", "valve50", "flowkp50")
        }
    return tun, ev


def test_ordering_holds_when_rl_is_better_and_the_relay_noisiest() -> None:
    res = _fake({
        "rl_a": ("rl", {"iae": 30.0, "ise": 20.0, "tv": 1.1, "os_pct": 8.0, "tv_u": 2.0}),
        "rl_b": ("rl", {"iae": 34.0, "ise": 22.0, "tv": 1.2, "os_pct": 6.0, "tv_u": 2.1}),
        "simc_tc20": ("simc", {"iae": 40.0, "ise": 25.0, "tv": 1.0, "os_pct": 7.0, "tv_u": 2.0}),
        "relay_slow": ("relay", {"iae": 50.0, "ise": 30.0, "tv_u": 9.0}),
        "best": ("best", {"iae": 25.0}),
    })  # fmt: skip
    tab = tables(*res)
    assert tab["nominal"]["RL (2 runs)"]["iae"] == (32.0, pytest.approx(math.sqrt(8.0)))
    assert tab["iae_vs_best"]["nominal"]["RL (2 runs)"] == pytest.approx(32.0 / 25.0)
    assert tab["iae_vs_best"]["robustness"]["SIMC Tc=20"] == pytest.approx(40.0 / 25.0)
    v = ordering(tab, res[0])
    assert v["reproduced"] and all(c["holds"] for c in v["checks"])
    assert len(v["checks"]) == 7


def test_with_a_robust_best_the_ratios_are_against_it_and_the_robust_table_scores_each() -> None:
    res = _fake({
        "rl_a": ("rl", {"iae": 30.0, "ise": 20.0, "tv": 1.1, "os_pct": 8.0, "tv_u": 2.0}),
        "simc_tc20": ("simc", {"iae": 40.0, "ise": 25.0, "tv": 1.0, "os_pct": 7.0, "tv_u": 2.0}),
        "relay_slow": ("relay", {"iae": 50.0, "ise": 30.0, "tv_u": 9.0}),
        "best": ("best", {"iae": 25.0, "os_pct": 12.0}),
        "robust_best": ("robust_best", {"iae": 27.5, "tv_u": 20.0}),
    })  # fmt: skip
    tun, ev = res
    ev["robust_best"]["valve50"] = ev["robust_best"]["valve50"].model_copy(
        update={"average": Metrics.of({**ev["robust_best"]["valve50"].average.as_dict(),
                                       "iae": 30.5})}
    )
    load = {"rl_a": 500.0, "simc_tc20": 900.0, "relay_slow": 1500.0, "best": 1200.0,
            "robust_best": 300.0}  # fmt: skip
    tab = tables(tun, ev, load, 880.0, 100.0)  # the study's own SIMC Tc=20 row is the limit
    assert tab["iae_vs_best"]["against"] == "robust_best"
    assert tab["iae_vs_best"]["nominal"]["best PID"] == pytest.approx(25.0 / 27.5)
    assert tab["robustness_cost"] == pytest.approx(27.5 / 25.0)
    rob = tab["robust"]
    assert rob["robust_best"]["merit"] == pytest.approx((27.5 + 30.5 + 27.5) / 3)
    assert rob["robust_best"]["load_ratio"] == pytest.approx(300.0 / 900.0)
    assert tab["load_limit"] == 900.0
    assert rob["robust_best"]["feasible"] and rob["SIMC Tc=20"]["feasible"]  # its own limit
    assert not rob["relay slow"]["feasible"]  # the load
    assert not rob["best PID"]["feasible"]  # 12 % OS nominal, and the load
    assert rob["rl_a"]["ti_over_tau"] == pytest.approx(1.0 / 0.01 / 100.0)
    # a peer's TV_u is not the paper's row the relay's is judged against
    v = ordering(tab, tun)
    tvu = next(c for c in v["checks"] if "worst TV_u" in c["check"])
    assert tvu["holds"] and "robust_best" not in tvu["detail"]


def test_the_relay_tv_u_check_compares_the_tables_rows_with_rl_as_its_mean() -> None:
    """As the paper's table does, and as the IAE and ISE checks take RL: one RL run noisier than
    the relay (a run that walked kp down with 20 s of derivative) does not make RL the noisier
    method while the mean of its runs is not; a mean above the relay's does."""
    rows = {
        "simc_tc20": ("simc", {"iae": 40.0, "ise": 25.0, "tv": 1.0, "os_pct": 7.0, "tv_u": 2.0}),
        "relay_slow": ("relay", {"iae": 50.0, "ise": 30.0, "tv_u": 7.0}),
    }
    run = {"iae": 30.0, "ise": 20.0, "tv": 1.1, "os_pct": 8.0}
    one_noisy = _fake({"rl_a": ("rl", {**run, "tv_u": 8.6}), "rl_b": ("rl", {**run, "tv_u": 3.0}),
                       **rows})  # fmt: skip
    v = ordering(tables(*one_noisy), one_noisy[0])
    tvu = next(c for c in v["checks"] if "worst TV_u" in c["check"])
    assert v["reproduced"] and tvu["holds"]
    assert "(RL (2 runs)): 7.00 vs 5.80" in tvu["detail"]
    all_noisy = _fake({"rl_a": ("rl", {**run, "tv_u": 8.6}), "rl_b": ("rl", {**run, "tv_u": 7.2}),
                       **rows})  # fmt: skip
    v = ordering(tables(*all_noisy), all_noisy[0])
    assert not v["reproduced"]
    assert [c["check"] for c in v["checks"] if not c["holds"]] == [
        "relay slow (the paper's Accutune III mode) has the worst TV_u"
    ]


SLOW = "RL beats relay slow (the paper's Accutune III)"


@pytest.mark.parametrize(
    ("rl", "relay", "failing"),
    [
        ({"iae": 45.0}, {}, "RL beats SIMC Tc=20 on IAE"),
        ({"ise": 25.0}, {}, "RL beats SIMC Tc=20 on ISE"),  # equal is not better
        ({"os_pct": 12.5}, {}, "RL's % OS comparable to SIMC's"),  # 7 + 5 points is the limit
        ({"tv": 1.3}, {}, "RL's TV comparable to SIMC's"),  # 1.25 x SIMC's 1.0 is the limit
        ({"tv_u": 9.5}, {}, "relay slow (the paper's Accutune III mode) has the worst TV_u"),
        ({}, {"iae": 30.0}, f"{SLOW} on IAE"),  # equal is not better
        ({}, {"ise": 19.0}, f"{SLOW} on ISE"),
    ],
)
def test_ordering_fails_plainly(
    rl: dict[str, float], relay: dict[str, float], failing: str
) -> None:
    base = {"iae": 30.0, "ise": 20.0, "tv": 1.1, "os_pct": 8.0, "tv_u": 2.0, **rl}
    res = _fake({
        "rl_a": ("rl", base),
        "simc_tc20": ("simc", {"iae": 40.0, "ise": 25.0, "tv": 1.0, "os_pct": 7.0, "tv_u": 2.0}),
        "relay_slow": ("relay", {"iae": 50.0, "ise": 30.0, "tv_u": 9.0, **relay}),
    })  # fmt: skip
    v = ordering(tables(*res), res[0])
    assert not v["reproduced"]
    assert [c["check"] for c in v["checks"] if not c["holds"]] == [failing]
    detail = next(c["detail"] for c in v["checks"] if not c["holds"])
    assert " %" in detail or "x " in detail or " points" in detail  # by how much it fails


def test_mean_std_is_the_sample_std_and_skips_missing() -> None:
    assert mean_std([1.0, 2.0, 3.0]) == (2.0, 1.0)
    assert mean_std([5.0]) == (5.0, 0.0)
    assert mean_std([4.0, float("nan")]) == (4.0, 0.0)
    assert all(math.isnan(x) for x in mean_std([float("nan")]))
    assert report._json_safe({"a": [float("nan"), 1.0]}) == {"a": [None, 1.0]}


@pytest.mark.parametrize(
    ("args", "field"),
    [
        (["--seeds", "0"], "seeds"),
        (["--speed", "fast"], "speed"),
        (["--tc", "-5"], "tcs"),
        (["--episodes", "x"], "--episodes"),
    ],
)
def test_bad_flags_name_the_field_and_start_nothing(
    tmp_path: Path, args: list[str], field: str
) -> None:
    out = tmp_path / "never"
    r = run("--out", str(out), *args, timeout=60)
    assert r.returncode == 2
    assert field in r.stderr
    assert not out.exists()


def test_the_appendix_grid_runs_on_ray_beside_the_papers_table(tmp_path: Path) -> None:
    out = tmp_path / "appendix"
    short = ["--seeds", "1", "--episodes", "3", "--hold-s", "40", "--eval-hold-s", "40", "--settle-s", "20",
             "--perturbed-settle-s", "60", "--step-hold-s", "400", "--tc", "20",
             "--best-budget", "0", "--bo-budget", "0", "--robust-budget", "0", "--no-curve"]  # fmt: skip
    r = run("--out", str(out), "--appendix", "--workers", "2", *short, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    # RL-1..10, SIMC Tc=20, AMIGO and the relay's two: each a Ray task with a PLC of its own
    assert "the appendix's runs: 10 RL and 4 fixed tunings on a local Ray" in r.stderr
    assert "[14/14]" in r.stderr
    res = json.loads((out / "results.json").read_text(encoding="utf-8"))
    rl = [k for k, t in res["tunings"].items() if t["family"] in ("rl", "rl_grid")]
    assert rl == [f"rl{i}_s0" for i in (2, 3, 8)] + [f"rl{i}_s0" for i in (1, 4, 5, 6, 7, 9, 10)]
    assert "RL (3 runs)" in res["tables"]["nominal"]  # the paper's headline: RL-2, 3 and 8
    md = (out / "report.md").read_text(encoding="utf-8")
    for i in range(1, 11):  # ours, and the paper's row beside it
        assert f"| RL-{i} (seed 0) | ours |" in md
        assert f"| RL-{i} (kp=" in md
    # RL-9 trains on 65/60 only, RL-10 on the 65, 60, 63, 60 cycle (3 episodes: 65, 60, 63)
    runs = out / "runs" / "appendix" / "runs"
    sp9 = {row.sp for row in read_rows(runs / "kp4_hybrid_c_65-60_s0" / "data") if row.episode}
    sp10 = {row.sp for row in read_rows(runs / "kp4_hybrid_c_s0" / "data") if row.episode}
    assert sp9 == {65.0, 60.0} and sp10 == {65.0, 60.0, 63.0}
    assert all(t["ms"] > 0 for t in res["tunings"].values())
    # every tuning was evaluated in its run, on its PLC, under each condition, from its gains
    for name, t in res["tunings"].items():
        assert set(res["evaluations"][name]) == {"nominal", "valve50", "flowkp50"}
        for cond, ev in res["evaluations"][name].items():
            where = Path(ev["data_file"]).relative_to(runs).parts[0]
            trained = res["training"].get(name)
            assert where == (Path(trained["data_dir"]).parent.name if trained else f"{name}_s0")
            assert Path(ev["data_file"]).is_relative_to(runs / where / "evaluation" / cond)
            assert {k: ev["gains"][k] for k in ("kp", "ki", "kd")} == {
                k: t[k] for k in ("kp", "ki", "kd")
            }
    sweep = json.loads((out / "runs" / "appendix" / "sweep.json").read_text(encoding="utf-8"))
    simc = next(e for e in sweep["runs"] if e["key"] == "simc_tc20_s0")
    assert simc["config"]["kind"] == "fixed" and len(simc["history"]) == 1


def test_a_bad_pretrained_file_is_refused_before_anything_starts(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 64)
    out = tmp_path / "never"
    r = run("--out", str(out), "--pretrained", str(bad), timeout=60)
    assert r.returncode == 2
    assert "reproduce.pretrained:" in r.stderr and "bad.pt: not a readable model file" in r.stderr
    assert not out.exists()
