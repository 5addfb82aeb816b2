"""Sweep throughput: runs per hour on a local Ray with 1 and 2 workers, against the same runs
one after another in this process (the baseline, no Ray).

    python -m bench.sweep [--runs 4] [--episodes 3] [--hold-s 120]

Each run is a ``tanklab.sweep.run_one`` (its own soft-PLC, training, a nominal evaluation), the
same specs in all three; the numbers of each run must agree between the three (checked).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from tanklab.sweep import SweepConfig, run_one, run_sweep


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--hold-s", type=float, default=120.0)
    a = ap.parse_args(argv)
    cfg = SweepConfig(init_kp=(4.0,), seeds=a.runs, episodes=a.episodes, hold_s=a.hold_s,
                      eval_hold_s=a.hold_s, settle_s=60.0, condition=("nominal",))  # fmt: skip
    runs = cfg.runs()
    with tempfile.TemporaryDirectory() as tmp:
        t = time.monotonic()
        serial = [run_one(r, str(Path(tmp) / "serial")) for r in runs]
        wall = {"one after another": time.monotonic() - t}
        results = {}
        for w in (1, 2):
            t = time.monotonic()
            results[w] = run_sweep(runs, Path(tmp) / f"ray{w}", workers=w, say=lambda s: None)
            wall[f"Ray, {w} worker{'s' if w > 1 else ''}"] = time.monotonic() - t
    for w, entries in results.items():
        for e, s in zip(entries, serial, strict=True):
            if json.dumps([e["metrics"], e["gains"]]) != json.dumps([s["metrics"], s["gains"]]):
                raise SystemExit(f"{e['key']} differs on Ray with {w} workers from the serial run")
    base = wall["one after another"]
    print(f"bench sweep: {len(runs)} runs ({a.episodes} episodes of {a.hold_s:g} s, a nominal "
          "evaluation each); every run's numbers equal in all three")  # fmt: skip
    for name, w in wall.items():
        print(f"  {name:<18} {w:7.1f} s  {3600 * len(runs) / w:7.1f} runs/h  "
              f"x{base / w:.2f} against one after another")  # fmt: skip
    print(f"  wall time 2 workers / 1 worker: {wall['Ray, 2 workers'] / wall['Ray, 1 worker']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
