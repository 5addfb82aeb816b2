"""Benchmark: every tuning of the study judged on the robust merit, on the paper's rig.

Noise-free, on the batched simulator (``twotank.batch``, which tests/twotank/test_batch.py ties
to ``hmi-client evaluate --condition`` over Modbus to 1e-4). For each tuning: the evaluation's
IAE (% OS) nominally, with the outflow valve at 50 % and with the flow loop's Gain halved; the
load step's IAE (valve 100 -> 70 -> 100 % at 63 cm, ``batch.LOAD_HOLD_S`` each); its integral
time against the step test's time constant; Ms on the FOPDT and the second-lag model; and its
robust merit (``loopmath.robust``) over the robust best's, which it is measured against in the
same run. The robust best is ``twotank.best.robust_oracles`` with its defaults; a second, wider
search (4x the spread starts, 8 compass searches) says how good that reference is.

Usage: python -m bench.robust_rig [--json out/robust-rig.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from hc900 import Tuning
from loopmath.sensitivity import max_sensitivity
from loopmath.tuning_rules import amigo_pid
from twotank import batch, best
from twotank.tank import Tank

# the study's tunings as the issue measured them (tanklab reproduce, defaults)
STUDY = {
    "relay slow": Tuning(kp=3.548, ki=0.01774, kd=0.0),
    "BO (15 evaluations)": Tuning(kp=4.79, ki=0.01515, kd=0.007),
    "meta-RL (pretrained), kp = 2": Tuning(kp=7.451, ki=0.01435, kd=35.6),
    "meta-RL (pretrained), kp = 4": Tuning(kp=7.16, ki=0.0184, kd=35.1),
    "best PID (study's oracle)": Tuning(kp=6.906, ki=0.01731, kd=26.0),
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.robust_rig", description=__doc__)
    ap.add_argument("--json", type=Path, help="write the table here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rig = best.quiet(Tank())
    models = batch.step_test([rig])
    m = models[0]
    simc = best.reference_gains(models, [20.0])[0]
    ts = time.perf_counter()
    search = best.robust_oracles([rig], models, reference_tc_s=[20.0])
    (robust,), (limit,) = search.oracles, search.load_limits
    t_robust = time.perf_counter() - ts
    (wide,), *_ = best.robust_oracles(
        [rig], models, 4 * best.ROBUST_BUDGET, reference_tc_s=[20.0],
        screen=4 * best.ROBUST_SCREEN, restarts=7,
    )  # fmt: skip
    (nominal,) = best.oracles([rig], models, 80)
    a = amigo_pid(m.fopdt.k_pct, m.fopdt.tau, m.fopdt.theta)
    tunings = {
        "robust best (oracle --robust)": robust.best.gains,
        "nominal best (oracle)": nominal.best.gains,
        "SIMC Tc = 20": simc,
        "AMIGO (FOPDT of the step test)": a,
        **STUDY,
    }
    jobs = [(0, g) for g in tunings.values()]
    scores = search.scores(jobs, [rig])
    ref = scores[0].merit
    rows = []
    print(f"the rig's step test: FOPDT K {m.fopdt.k_pct:.3f} %/%, tau {m.fopdt.tau:.1f} s, theta "
          f"{m.fopdt.theta:.2f} s; second lag K {m.sopdt.k_pct:.3f}, tau {m.sopdt.tau:.1f} s, tau2 "
          f"{m.sopdt.tau2:.2f} s, theta {m.sopdt.theta:.2f} s")  # fmt: skip
    print(f"robust best: {len(robust.trials)} evaluations, {t_robust:.1f} s; the wider search "
          f"({len(wide.trials)} evaluations) found {wide.best.iae:.3f} against its "
          f"{robust.best.iae:.3f} ({wide.best.iae / robust.best.iae:.4f}x)")  # fmt: skip
    head = (f"{'tuning':<31} {'kp':>6} {'ki':>8} {'kd':>6} | {'nominal':>13} {'valve 50 %':>13} "
            f"{'flow Gain/2':>13} | {'load':>6} | {'Ti/tau':>6} | {'Ms F/2':>9} | "
            f"{'merit':>6} {'/best':>5} ok")  # fmt: skip
    print(head)
    for (name, g), sc in zip(tunings.items(), scores, strict=True):
        o = sc.outcomes
        ms1 = max_sensitivity(kp=g.kp, ki=g.ki, kd=g.kd, k=m.fopdt.k_pct, tau=m.fopdt.tau,
                              theta=m.fopdt.theta)  # fmt: skip
        ms2 = max_sensitivity(kp=g.kp, ki=g.ki, kd=g.kd, k=m.sopdt.k_pct, tau=m.sopdt.tau,
                              theta=m.sopdt.theta, tau2=m.sopdt.tau2)  # fmt: skip
        ti = g.kp / g.ki if g.ki > 0 else float("inf")
        cells = " ".join(f"{o[c].iae:6.2f} ({o[c].os_pct:4.1f})" for c in o)
        print(f"{name:<31} {g.kp:6.3f} {g.ki:8.5f} {g.kd:6.2f} | {cells} | {sc.load_iae:6.0f} | "
              f"{ti / m.fopdt.tau:6.2f} | {ms1:4.2f}/{ms2:4.2f} | {sc.merit:6.2f} "
              f"{sc.merit / ref:5.2f} {'yes' if sc.feasible else 'no'}")  # fmt: skip
        rows.append({"tuning": name, **g.model_dump(), **sc.as_dict(), "ti_over_tau": ti /
                     m.fopdt.tau, "ms_fopdt": ms1, "ms_second_lag": ms2, "feasible": sc.feasible})  # fmt: skip
    r, n = scores[0], scores[1]
    print(f"what robustness costs: the robust best's nominal IAE over the nominal best's: "
          f"{r.outcomes['nominal'].iae / n.outcomes['nominal'].iae:.2f}x; its robust merit is "
          f"{n.merit / r.merit:.2f}x better")  # fmt: skip
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"load_limit": limit, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
