"""Benchmark: the oracle against a careful direct search, on the paper's rig and the held-out
tanks of the family (noise-free evaluations on the batched simulator, which
tests/twotank/test_batch.py ties to the soft-PLC).

For each tank:
- **careful**: a 14 x 14 x 14 grid over kp, the integral time and the derivative time (each
  scaled by the tank's own step-test model: kp up to 2 tau / (K theta), Ti from theta/2 to
  3 tau, Td 0 and from theta/20 to 5 theta), then six rounds of a shrinking 7 x 7 x 7 grid in
  log-gains around the best three: about 9,000 evaluations;
- **oracle**: ``loopmath.oracle.Oracle`` with its starts from the same step test
  (``starts_from_models``: the model's optima, SIMC Tc = theta and 2 theta), ``--budget`` evaluations (default 80).

It prints each tank's best IAE both ways (% OS <= 8), their ratio, and how many evaluations
the oracle needed to come within 3 % of the careful search; the ratio is the oracle's target
(<= 1.03). ``--json FILE`` keeps the table (bench.meta reads the careful references from it).

Usage: python -m bench.oracle [--tanks 20] [--budget 80] [--json out/oracle.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hc900 import Tuning
from loopmath.fopdt import StepModels
from twotank import batch, family
from twotank.best import MAX_OS, evaluate_many, oracles, quiet
from twotank.tank import Tank


def _best(points: list[tuple[int, Tuning]], res: list[tuple[float, float]], n: int) -> list[list[tuple[float, Tuning]]]:
    per: list[list[tuple[float, Tuning]]] = [[] for _ in range(n)]
    for (j, g), (iae, os_) in zip(points, res, strict=True):
        if os_ <= MAX_OS and np.isfinite(iae):
            per[j].append((iae, g))
    for p in per:
        p.sort(key=lambda x: x[0])
    return per


def careful(tanks: Sequence[Tank], models: Sequence[StepModels]) -> list[tuple[float, Tuning, int]]:
    n = len(tanks)
    points: list[tuple[int, Tuning]] = []
    for j, m in enumerate(models):
        f = m.fopdt
        kmax = 2.0 * f.tau / (m.fopdt.k_pct * max(f.theta, 1.0))
        for kp, ti, td in itertools.product(
            np.geomspace(kmax / 40, kmax, 14),
            np.geomspace(f.theta / 2, 3 * f.tau, 14),
            np.concatenate([[0.0], np.geomspace(f.theta / 20, 5 * f.theta, 13)]),
        ):
            points.append((j, Tuning(kp=kp, ki=kp / ti, kd=kp * td)))
    res = evaluate_many(points, tanks)
    count = [len(points) // n] * n
    per = _best(points, res, n)
    best = [p[0] if p else (float("inf"), Tuning(kp=1, ki=0, kd=0)) for p in per]
    centres = [[g for _, g in p[:3]] for p in per]
    span = np.array([0.25, 0.5, 0.5])
    for _ in range(6):
        points = []
        for j in range(n):
            for c in centres[j]:
                lc = np.log([c.kp, c.ki, c.kd + 1.0])
                for d in itertools.product(np.linspace(-1, 1, 7), repeat=3):
                    x = np.exp(lc + span * np.array(d))
                    points.append((j, Tuning(kp=x[0], ki=x[1], kd=max(x[2] - 1.0, 0.0))))
                count[j] += 343
        res = evaluate_many(points, tanks)
        per = _best(points, res, n)
        for j, p in enumerate(per):
            if p and p[0][0] < best[j][0]:
                best[j] = p[0]
            if p:
                centres[j] = [g for _, g in p[:3]]
        span = span * 0.5
    return [(b[0], b[1], c) for b, c in zip(best, count, strict=True)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.oracle", description=__doc__.split("\n")[0])
    ap.add_argument("--tanks", type=int, default=20, help="held-out tanks (default 20: all)")
    ap.add_argument("--budget", type=int, default=80, help="the oracle's evaluations (default 80)")
    ap.add_argument("--only", type=int, nargs="+", help="these held-out tanks only (indices)")
    ap.add_argument(
        "--careful-from", type=Path, help="take the careful search's results from this --json file"
    )
    ap.add_argument("--json", type=Path, help="write the table here")
    a = ap.parse_args(argv)
    picked = a.only if a.only else list(range(a.tanks))
    tanks = [quiet(family.heldout()[j]) for j in picked]
    t0 = time.perf_counter()
    models = batch.step_test(tanks)
    if a.careful_from:
        old = {r["tank"]: r for r in json.loads(a.careful_from.read_text(encoding="utf-8"))["rows"]}
        ref = [(old[j]["careful_iae"], Tuning(**old[j]["careful"]), old[j]["careful_evals"])
               for j in picked]  # fmt: skip
    else:
        ref = careful(tanks, models)
    t_careful = time.perf_counter() - t0
    t0 = time.perf_counter()
    orc = oracles(tanks, models, a.budget)
    t_oracle = time.perf_counter() - t0
    rows: list[dict[str, Any]] = []
    print(f"{'tank':<12}{'careful':>9}{'oracle':>9}{'ratio':>8}{'to 3 %':>8}  oracle's tuning (kp, ki, kd)")
    for j, o, (iae, g, n_eval) in zip(picked, orc, ref, strict=True):
        b = o.best
        within = next((t.number for t in o.trials if t.feasible and t.iae <= 1.03 * iae), None)
        rows.append({"tank": j, "careful_iae": iae, "careful": g.model_dump(), "careful_evals": n_eval,
                     "oracle_iae": b.iae, "oracle": b.gains.model_dump(), "ratio": b.iae / iae,
                     "evals_to_3pct": within, "oracle_evals": len(o.trials)})  # fmt: skip
        print(f"heldout-{j:02d}  {iae:9.2f}{b.iae:9.2f}{b.iae / iae:8.3f}{within!s:>8}  "
              f"({b.gains.kp:.3g}, {b.gains.ki:.3g}, {b.gains.kd:.3g})")  # fmt: skip
    ratios = [r["ratio"] for r in rows]
    print(f"ratio: median {np.median(ratios):.3f}, worst {max(ratios):.3f}; within 3 %: "
          f"{sum(r <= 1.03 for r in ratios)}/{len(ratios)} tanks")  # fmt: skip
    print(f"wall: careful {t_careful:.0f} s ({sum(r['careful_evals'] for r in rows)} evaluations), "
          f"oracle {t_oracle:.0f} s ({sum(r['oracle_evals'] for r in rows)})")  # fmt: skip
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"rows": rows, "budget": a.budget}, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
