"""Tuning from the historian, through the real path: ``python -m bench.offline``.

On the paper's rig and five held-out tanks of the family (``twotank.family.heldout()[1:6]``),
each served by its own soft-PLC at ``--speed max``, the HMI runs a day of operation
(``hmi-client run operations``: 8 plant hours at SIMC Tc = 20 from the tank's step test) in
three scenarios:

- ``moves``: the operator's setpoint moves only;
- ``moves+valve``: the same with valve disturbances (one per 3 h);
- ``retunes``: moves, valve disturbances and two retunes by hand.

Then ``rl-agent offline`` proposes a tuning from each recording by each method (``model``,
``context``, and the classical peer ``simc``: SIMC on the model identified from the same
closed-loop data), and every proposal, and the tuning in force at the end of the record, is
judged on the noise-free tank (the batched simulator) against the tank's best:

- ``--objective robust`` (the default, ``rl-agent offline``'s): the robust merit
  (``loopmath.robust``: the mean evaluation IAE over nominal, valve at 50 % and flow Gain
  halved) against the tank's robust best (``twotank.best.robust_oracles``), and whether it
  meets the constraints (% OS <= 10 / 20, a load step no worse than SIMC Tc = 20's);
- ``--objective nominal``: the paper's evaluation against the tank's best PID (the oracle, 80
  evaluations), as issue 32 judged it.

Targets: ``model`` within 1.25 times the best from ``moves``, within 1.15 from ``retunes``
(issue 32; issue 39 asks 1.10 of the robust best); no proposal worse than the tuning in force
or above the Ms limit.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from bench.common import ROOT, free_port, member_files, process, soft_plc, wait_port
from hc900 import Tuning
from loopmath.tuning_rules import simc_pi
from twotank import batch, family
from twotank import best as best_mod
from twotank.best import oracles
from twotank.tank import Tank

SCENARIOS: dict[str, dict[str, Any]] = {
    "moves": {"retunes": 0, "disturbances": 0},
    "moves+valve": {"retunes": 0, "disturbances": None},
    "retunes": {"retunes": 2, "disturbances": None},
}
METHODS = ("model", "context", "simc")
TARGET = {"moves": 1.25, "retunes": 1.15}


def _run(cmd: list[str], timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *cmd], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, check=False)  # fmt: skip


def record_and_propose(job: dict[str, Any]) -> dict[str, Any]:
    """One tank, one scenario: a day of operation recorded through a soft-PLC, then a proposal
    by each method."""
    tank = Tank(**job["tank"])
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        ops = Path(job["keep"]) / f"heldout-{job['tank_index']:02d}-{job['scenario']}" if job["keep"] else tmp / "ops"
        plant, regmap_file = member_files(tank, tmp)
        port = free_port()
        g = job["in_force"]
        band = f"{tank.setpoint(-5.0):.3f},{tank.setpoint(5.0):.3f}"
        t0 = time.perf_counter()
        recorded = ops.is_dir() and any(ops.glob("process-*.csv"))
        with contextlib.ExitStack() as stack:
            if not recorded:  # --keep: a record made before is proposed from again
                stack.enter_context(process(soft_plc(port, "max", "--seed", str(job["seed"]), "--plant", str(plant))))
                wait_port(port)
            flags = ["--retunes", str(job["retunes"])]
            if job["disturbances"] is not None:
                flags += ["--disturbances", str(job["disturbances"])]
            cmd = ["-m", "hmi_client.cli", "--port", str(port), "--map", str(regmap_file),
                   "run", "operations", "--hours", str(job["hours"]), "--seed", str(job["seed"]),
                   "--band", band, "--gains", f"{g['kp']},{g['ki']},{g['kd']}",
                   "--out", str(ops), "--json", *flags]  # fmt: skip
            if not recorded:
                r = _run(cmd, 3600)
                if r.returncode != 0:
                    raise RuntimeError(f"operations failed: {r.stderr[-2000:]}")
        record_s = time.perf_counter() - t0
        out: dict[str, Any] = {**job, "record_s": record_s, "proposals": {}}
        for m in job.get("methods", METHODS):
            t1 = time.perf_counter()
            r = _run(["-m", "rl_agent.cli", "offline", "--data", str(ops), "--out",
                      str(tmp / f"{m}.json"), "--method", m, "--objective", job["objective"]],
                     900)  # fmt: skip
            doc = json.loads((tmp / f"{m}.json").read_text()) if (tmp / f"{m}.json").exists() else None
            out["proposals"][m] = {"rc": r.returncode, "doc": doc, "stderr": r.stderr[-1500:],
                                   "wall_s": time.perf_counter() - t1}  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.offline", description=__doc__.split("\n")[0])
    ap.add_argument("--hours", type=float, default=8.0, help="plant hours per record (default 8)")
    ap.add_argument("--tanks", type=int, default=6, help="the rig, then held-out tanks (default 6)")
    ap.add_argument("--scenarios", nargs="+", choices=list(SCENARIOS), default=list(SCENARIOS))
    ap.add_argument("--jobs", type=int, default=2, help="records side by side (default 2)")
    ap.add_argument("--json", type=Path, default=ROOT / "out" / "offline.json")
    ap.add_argument("--objective", choices=("robust", "nominal"), default="robust",
                    help="what the proposals aim at and are judged on (default robust)")
    ap.add_argument("--keep", type=Path,
                    help="keep the records here; a record already there is proposed from again")  # fmt: skip
    a = ap.parse_args(argv)
    held = family.heldout()[: a.tanks]
    quiet = [best_mod.quiet(t) for t in held]
    t0 = time.perf_counter()
    models = batch.step_test(quiet)
    robust = a.objective == "robust"
    search = None
    if robust:
        search = best_mod.robust_oracles(quiet, models)
        bests = [o.best for o in search.oracles]
    else:
        bests = [o.best for o in oracles(quiet, models, 80)]
    simc20 = [simc_pi(m.fopdt.k_pct, m.fopdt.tau, m.fopdt.theta, 20.0).gains for m in models]
    jobs = [{"tank_index": j, "tank": held[j].model_dump(), "scenario": s, "hours": a.hours,
             "seed": 100 * j + k, "in_force": simc20[j].model_dump(), **SCENARIOS[s],
             "keep": str(a.keep) if a.keep else None, "objective": a.objective}
            for j in range(len(held)) for k, s in enumerate(a.scenarios)]  # fmt: skip
    with ProcessPoolExecutor(max_workers=a.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        runs = list(pool.map(record_and_propose, jobs))
    # judge every proposal and each record's final tuning in force on the noise-free tank
    judged: list[tuple[int, Tuning]] = []
    for r in runs:
        for m in METHODS:
            doc = r["proposals"][m]["doc"]
            if doc is not None:
                r.setdefault("final", Tuning(**{k: doc["in_force"][k] for k in ("kp", "ki", "kd")}))
            if doc is not None and doc["proposed"] is not None:
                judged.append((r["tank_index"], Tuning(**{k: doc["proposed"][k] for k in ("kp", "ki", "kd")})))
        judged.append((r["tank_index"], r.get("final", Tuning(**r["in_force"]))))
    if search is not None:
        ev = iter((sc.merit, sc.worst_os_pct, sc.feasible)
                  for sc in search.scores(judged, quiet))  # fmt: skip
    else:
        ev = iter((iae, os_, True) for iae, os_ in best_mod.evaluate_many(judged, quiet))
    rows = []
    for r in runs:
        j = r["tank_index"]
        row: dict[str, Any] = {"tank": j, "scenario": r["scenario"], "best": bests[j].iae,
                               "best_gains": bests[j].gains.model_dump(), "record_s": r["record_s"]}  # fmt: skip
        for m in METHODS:
            p = r["proposals"][m]
            doc = p["doc"]
            if doc is not None and doc["proposed"] is not None:
                iae, os_, ok = next(ev)
                row[m] = {"ratio": iae / bests[j].iae, "iae": iae, "os": os_, "feasible": ok,
                          "ms": doc["proposed"]["ms"],
                          "gains": {k: doc["proposed"][k] for k in ("kp", "ki", "kd")},
                          "change_pct": doc["predicted_change_pct"], "model": doc["model"],
                          "used": doc["data"]["used_fraction"], "wall_s": p["wall_s"]}  # fmt: skip
            else:
                row[m] = {"ratio": None, "reason": (doc or {}).get("reason") or p["stderr"][-300:],
                          "rc": p["rc"]}  # fmt: skip
        iae, _, ok = next(ev)
        row["in_force"] = {"ratio": iae / bests[j].iae, "iae": iae, "feasible": ok,
                           "gains": r.get("final", Tuning(**r["in_force"])).model_dump()}  # fmt: skip
        rows.append(row)
    wall = time.perf_counter() - t0
    print(f"{'tank':<11}{'scenario':<13}{'best':>7}{'in force':>10}" + "".join(f"{m:>9}" for m in METHODS)
          + ("   (robust merit / robust best; * over a constraint; - : no proposal)" if robust
             else "   (evaluation IAE / best; - : no proposal)"))  # fmt: skip
    for row in rows:
        cells = "".join(f"{row[m]['ratio']:8.3f}" + (" " if row[m]["feasible"] else "*")
                        if row[m]["ratio"] is not None else f"{'-':>9}" for m in METHODS)  # fmt: skip
        inf = row["in_force"]
        print(f"heldout-{row['tank']:02d} {row['scenario']:<13}{row['best']:7.2f}"
              f"{inf['ratio']:9.3f}{' ' if inf['feasible'] else '*'}{cells}")  # fmt: skip
    for s in a.scenarios:
        part = [r for r in rows if r["scenario"] == s]
        for m in METHODS:
            rs = [r[m]["ratio"] for r in part if r[m]["ratio"] is not None]
            made = f"{len(rs)} of {len(part)} proposed"
            if rs:
                bad = sum(not r[m]["feasible"] for r in part if r[m]["ratio"] is not None)
                made += f", {bad} over a constraint" if robust else ""
                print(f"{s:<12} {m:<8} median {statistics.median(rs):.3f} worst {max(rs):.3f} x best ({made})"
                      + (f"; target {TARGET[s]:g}" if s in TARGET and m == "model" else ""))  # fmt: skip
            else:
                print(f"{s:<12} {m:<8} none proposed")
    worse = [(r["tank"], r["scenario"], m) for r in rows for m in METHODS
             if r[m]["ratio"] is not None and r[m]["ratio"] > r["in_force"]["ratio"]]  # fmt: skip
    over = [(r["tank"], r["scenario"], m) for r in rows for m in METHODS
            if r[m]["ratio"] is not None and r[m]["ms"] > 2.0 + 1e-9]  # fmt: skip
    print(f"proposals worse than the tuning in force: {len(worse)} {worse}; above the Ms limit: {len(over)}")
    print(f"wall {wall:.0f} s with {a.jobs} jobs; a record of {a.hours:g} h took "
          f"{statistics.median(r['record_s'] for r in runs):.0f} s (median)")
    a.json.parent.mkdir(parents=True, exist_ok=True)
    a.json.write_text(json.dumps({"rows": rows, "wall_s": wall, "objective": a.objective}, indent=1,
                                 default=str), encoding="utf-8")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
