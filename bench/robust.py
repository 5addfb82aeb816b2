"""Benchmark: every tuner on the robust merit, against each tank's robust best.

The suite is the paper's rig and the held-out split (``twotank.family.heldout``, 20 tanks, the
rig first). For each tank, noise-free on the batched simulator (``twotank.batch``, which is the
soft-PLC's scan and ``hmi-client evaluate --condition`` to 1e-4, tests/twotank/test_batch.py):

- its step test, its **robust best** (the robust oracle, ``twotank.best.robust_oracles``: the
  least mean evaluation IAE over nominal, valve at 50 % and flow Gain halved, with % OS <= 10 /
  20 and a load step no worse than SIMC Tc = 20's, the reference) and the reference's
  load IAE; and **SIMC Tc = 20** from the step test, each condition's IAE and its load IAE.

Then each tuner, through the real path (a soft-PLC serving the tank's member file at speed
max, its noise on, over Modbus), its tunings judged on the tank's robust score:

- ``meta``: the pretrained agent (``rl-agent train --pretrained``, the shipped model or
  ``--model FILE``) from the paper's kp = 2 and kp = 4 starts scaled by the step test's K, 10
  episodes, the gains after 1, 3 and 10 (``bench.meta``'s runs);
- ``offline``: ``rl-agent offline`` (its default, the robust objective) from 8 plant hours of
  operation at SIMC Tc = 20 with setpoint moves (``bench.offline``'s records);
- ``td3``: the paper's TD3 from both starts, 15 episodes (slow: not in the default set).

Prints each tuning's ratio to the tank's robust best (* where it breaks a constraint), the
medians and worst cases against the issue's targets (1.10 in median, no run above 1.25; the
pretrained agent after 1 episode 1.10 / 1.25, after 3 1.05 / 1.15), the tunings worse than
SIMC Tc = 20 under any single condition or on the load step, and the wall time; ``--json``
keeps every number.

Usage: python -m bench.robust [--only 0 3] [--agents meta offline] [--jobs 2] [--json FILE]
       [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from bench import meta as bench_meta
from bench import offline as bench_offline
from hc900 import Tuning
from loopmath.robust import CONDITIONS, RobustScore, settling_pi
from loopmath.tuning_rules import simc_pi
from twotank import batch, family
from twotank import best as best_mod
from twotank.family import scaled_start

TARGET = {"median": 1.10, "worst": 1.25}
META_TARGET = {1: (1.10, 1.25), 3: (1.05, 1.15)}
KINDS = ("meta", "offline", "td3")


def _run(job: dict[str, Any]) -> dict[str, Any]:
    if job["kind"] == "offline":
        return {"job": job, "out": bench_offline.record_and_propose(job)}
    return {"job": job, "out": bench_meta.agent_run(job)}


def worse_than(score: RobustScore, simc: RobustScore) -> list[str]:
    """The conditions (and "load") where ``score`` is worse than SIMC Tc = 20's."""
    out = [c for c in CONDITIONS if score.outcomes[c].iae > simc.outcomes[c].iae]
    return out + (["load"] if score.load_iae > simc.load_iae else [])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.robust", description=__doc__.split("\n")[0])
    ap.add_argument("--only", type=int, nargs="+", help="these held-out tanks only (indices)")
    ap.add_argument("--agents", nargs="+", choices=KINDS, default=["meta", "offline"],
                    help="the tuners run through the real path (default meta offline)")  # fmt: skip
    ap.add_argument("--model", default="shipped", help="the pretrained model (default: shipped)")
    ap.add_argument("--hours", type=float, default=8.0, help="offline: plant hours recorded")
    ap.add_argument("--model-episodes", type=int, default=0,
                    help="meta: the agent's pretrained_model_episodes (default 0, its default)")
    ap.add_argument("--jobs", type=int, default=2, help="runs side by side (default 2)")
    ap.add_argument("--keep", type=Path,
                    help="offline: keep the records here; a record already there is proposed from "
                    "again (the proposal alone, minutes instead of the record's hour)")  # fmt: skip
    ap.add_argument("--json", type=Path, help="write every number here")
    ap.add_argument("--card", type=Path,
                    help="write the pretrained agent's figures into this model card (its section "
                    "'Held-out results through the real path')")  # fmt: skip
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    held = family.heldout()
    picked = a.only if a.only else list(range(len(held)))
    tanks = [held[j] for j in picked]
    quiet = [best_mod.quiet(t) for t in tanks]
    models = batch.step_test(quiet)
    search = best_mod.robust_oracles(quiet, models)
    found = search.oracles
    oracle_s = time.perf_counter() - t0
    bests = [o.best for o in found]
    simc = [simc_pi(m.fopdt.k_pct, m.fopdt.tau, m.fopdt.theta, 20.0).gains for m in models]
    safe = [settling_pi(m.fopdt) for m in models]
    jobs: list[dict[str, Any]] = []
    for i, (j, t, m) in enumerate(zip(picked, tanks, models, strict=True)):
        fit = {"k": m.sopdt.k_pct, "tau_s": m.sopdt.tau, "theta_s": m.sopdt.theta, "tau2_s": m.sopdt.tau2}
        for kind in a.agents:
            if kind == "offline":
                jobs.append({"kind": "offline", "i": i, "tank_index": j, "tank": t.model_dump(),
                             "scenario": "moves", "hours": a.hours, "seed": 100 * j,
                             "in_force": simc[i].model_dump(), "objective": "robust",
                             "keep": str(a.keep) if a.keep else None,
                             "methods": ["model"], **bench_offline.SCENARIOS["moves"]})  # fmt: skip
                continue
            for kp0 in (2.0, 4.0):
                jobs.append({"kind": kind, "i": i, "group": "suite", "tank_index": j,
                             "tank": t.model_dump(), "kp0": kp0, "seed": 0,
                             "start": scaled_start(kp0, m.fopdt.k_pct).model_dump(), "model_fit": fit,
                             "model": a.model, "safe": safe[i].model_dump(),
                             "model_episodes": a.model_episodes,
                             "cpu": 2 * (len(jobs) % max(a.jobs, 1))})  # fmt: skip
    with ProcessPoolExecutor(max_workers=a.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        runs = list(pool.map(_run, jobs))
    # every tuning written, judged on its tank's robust score (noise-free, the batch)
    judged: list[tuple[str, int, str, Tuning]] = []  # (tuner, tank i, label, gains)
    for i in range(len(tanks)):
        judged.append(("simc20", i, "SIMC Tc = 20", simc[i]))
        judged.append(("oracle", i, "robust best (batch)", bests[i].gains))
    for r in runs:
        job, out = r["job"], r["out"]
        if job["kind"] == "offline":
            doc = out["proposals"]["model"]["doc"]
            if doc is not None and doc["proposed"] is not None:
                g = Tuning(**{k: doc["proposed"][k] for k in ("kp", "ki", "kd")})
                judged.append(("offline", job["i"], "offline", g))
            continue
        for ep, g in out["gains"].items():
            judged.append((f"{job['kind']}@{ep}", job["i"], f"kp0 {job['kp0']:g}", Tuning(**g)))
    scores = search.scores([(i, g) for _, i, _, g in judged], quiet)
    by_tank_simc = {i: sc for (who, i, _, _), sc in zip(judged, scores, strict=True) if who == "simc20"}
    rows: list[dict[str, Any]] = []
    for (who, i, label, g), sc in zip(judged, scores, strict=True):
        rows.append({"tuner": who, "tank": picked[i], "label": label, "gains": g.model_dump(),
                     "ratio": sc.merit / bests[i].iae, "feasible": sc.feasible, **sc.as_dict(),
                     "worse_than_simc20": worse_than(sc, by_tank_simc[i]) if who != "simc20" else []})  # fmt: skip
    wall = time.perf_counter() - t0
    tuners = sorted({r["tuner"] for r in rows} - {"simc20"}, key=lambda s: (s.split("@")[0], int(s.split("@")[1]) if "@" in s else 0))  # fmt: skip
    width = {name: 16 if name.startswith(("meta@", "td3@")) else 10 for name in ["simc20", *tuners]}
    print(f"{'tank':<11}{'best':>8}" + "".join(f"{name:>{width[name]}}" for name in ["simc20", *tuners])
          + "   (robust merit / robust best; * over a constraint)")  # fmt: skip
    for i, j in enumerate(picked):
        cells = []
        for name in ["simc20", *tuners]:
            mine = [r for r in rows if r["tank"] == j and r["tuner"] == name]
            cells.append(" ".join(f"{r['ratio']:.3f}{' ' if r['feasible'] else '*'}"
                                  for r in mine).rjust(width[name]))  # fmt: skip
        print(f"heldout-{j:02d}{bests[i].iae:8.2f}" + "".join(cells))
    summary: dict[str, Any] = {}
    for name in tuners:
        rs = [r["ratio"] for r in rows if r["tuner"] == name]
        bad = sum(not r["feasible"] for r in rows if r["tuner"] == name)
        worse = sum(bool(r["worse_than_simc20"]) for r in rows if r["tuner"] == name)
        med, worst = statistics.median(rs), max(rs)
        ep = int(name.split("@")[1]) if name.startswith("meta@") else 0
        tm, tw = META_TARGET.get(ep, (TARGET["median"], TARGET["worst"]))
        ok = med <= tm and worst <= tw
        summary[name] = {"median": med, "worst": worst, "runs": len(rs), "over_constraint": bad,
                      "worse_than_simc20": worse, "target": [tm, tw], "met": ok}  # fmt: skip
        print(f"{name:<11} median {med:.3f} worst {worst:.3f} x robust best ({len(rs)} runs, {bad} over "
              f"a constraint, {worse} worse than SIMC Tc = 20 somewhere); target {tm:g} / {tw:g}: "
              f"{'met' if ok else 'NOT met'}")  # fmt: skip
    print(f"wall {wall:.0f} s with {a.jobs} jobs (the robust oracles on the batch: {oracle_s:.0f} s)")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"rows": rows, "summary": summary, "wall_s": wall,
                                      "oracle_s": oracle_s}, indent=1), encoding="utf-8")  # fmt: skip
    if a.card and "meta" in a.agents:
        write_card(a.card, summary, wall, a.agents)
    return 0


def write_card(path: Path, summary: dict[str, Any], wall: float, agents: list[str]) -> None:
    """The pretrained agent's figures as the model card's real-path section (replaced if
    there; ``bench.meta.CARD_SECTION``)."""
    lines = [bench_meta.CARD_SECTION, "",
             "`python -m bench.robust`: the rig and the 19 other held-out tanks from the paper's "
             "kp = 2 and kp = 4 starts, each run through a soft-PLC over Modbus (its noise on), "
             "the HMI's schedule and supervisor (safe gains SIMC Tc = 2 theta), the Ms check "
             "(<= 2.0) on the tank's step-test model; the gains after 1, 3 and 10 episodes "
             "judged on the tank's noise-free robust merit against its robust best (the robust "
             "oracle, 600 scores, each condition's IAE no worse than SIMC Tc = 20's).", "",
             "| after | median | worst | over a constraint | worse than SIMC Tc = 20 somewhere |",
             "|---|---|---|---|---|"]  # fmt: skip
    for ep in bench_meta.META_AT:
        s = summary[f"meta@{ep}"]
        lines.append(f"| {ep} | {s['median']:.3f} | {s['worst']:.3f} | {s['over_constraint']} of "
                     f"{s['runs']} | {s['worse_than_simc20']} of {s['runs']} |")  # fmt: skip
    others = [a for a in agents if a != "meta"]
    lines += ["", f"Wall time {wall / 60:.0f} min on 2 cores (2 runs side by side"
              + (f", with the {' and '.join(others)} runs)." if others else ")."), ""]  # fmt: skip
    text = path.read_text(encoding="utf-8")
    head = text.split(bench_meta.CARD_SECTION)[0].rstrip() + "\n\n"
    path.write_text(head + "\n".join(lines), encoding="utf-8")


if __name__ == "__main__":
    sys.exit(main())
