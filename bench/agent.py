"""Benchmark 5: the agent through the lab, and its learning curve.

1. Compute per episode (updates + data handling) with the paper's settings, on one core,
   against the 2 s target; baseline in the same run: data handling alone.
2. Learning: for each seed, 15 training episodes from kp = 4 (and from kp = 2), the HMI's
   training schedule in lockstep against a soft-PLC at max speed; after every episode the
   gains are evaluated on the paper's sequence (60, 65, 60, 63 cm) and compared with SIMC Tc=20.
   Prints the learning curves (normalised IAE of the evaluation per episode) and the episodes
   needed to beat SIMC (on IAE alone, and on IAE with %OS no worse), median over the seeds.
Usage: python -m bench.agent [--seeds 5] [--episodes 15] [--init-kp 4 2] [--noise-cm 0]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.common import free_port, pin, process, soft_plc, wait_port
from hc900 import PidGains
from hmi_client.config import PlcConnection
from hmi_client.experiment import evaluate
from labcore import logs
from rl_agent.config import AgentConfig
from rl_agent.session import train_in_lab
from rl_agent.trainer import EpisodeLog
from tanklab.paper import SIMC_TC20


async def learning_run(
    port: int, cfg: AgentConfig, episodes: int, tmp: Path
) -> tuple[list[dict[str, Any]], list[float]]:
    conn = PlcConnection(port=port)
    logs_: list[EpisodeLog] = []
    await train_in_lab(conn, cfg, tmp / "train", episodes=episodes, on_episode=logs_.append)
    curve = []
    for h in logs_:
        m = await evaluate(conn, PidGains(kp=h.kp, ki=h.ki, kd=h.kd), tmp / f"eval-{h.episode}")
        curve.append({"episode": h.episode, "kp": h.kp, "ki": h.ki, "kd": h.kd, **m["average"]})
    return curve, [h.compute_s for h in logs_]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=15)
    ap.add_argument("--init-kp", type=float, nargs="+", default=[4.0, 2.0])
    ap.add_argument("--noise-cm", type=float, default=0.0, help="level measurement noise, cm")
    a = ap.parse_args(argv)
    logs.configure(level="error", json=False)
    pin(1)
    port = free_port()
    with (
        process(soft_plc(port, "max", "--noise-cm", str(a.noise_cm), "--seed", "1"), cpu=0),
        tempfile.TemporaryDirectory() as tmpdir,
    ):
        wait_port(port)
        tmp = Path(tmpdir)
        conn = PlcConnection(port=port)
        simc = asyncio.run(evaluate(conn, SIMC_TC20, tmp / "simc"))["average"]
        print("bench 5: the agent through the lab (lockstep, soft-PLC at max speed)")
        print(
            f"  SIMC Tc=20 on the evaluation: IAE {simc['iae']:.2f}, ISE {simc['ise']:.2f}, %OS {simc['os_pct']:.2f}, "
            f"TV {simc['tv']:.2f}, TV_u {simc['tv_u']:.2f}, ST {simc['st_s']:.1f} s"
        )
        ok = True
        for kp in a.init_kp:
            start = asyncio.run(
                evaluate(conn, PidGains(kp=kp, ki=kp / 60, kd=0.01 * kp), tmp / f"start-{kp}")
            )["average"]
            print(f"  start kp={kp:g}: IAE {start['iae']:.2f}, %OS {start['os_pct']:.2f}")
            beat_iae, beat_both, computes = [], [], []
            for seed in range(a.seeds):
                t0 = time.perf_counter()
                curve, compute = asyncio.run(
                    learning_run(
                        port,
                        AgentConfig(seed=seed, init_kp=kp),
                        a.episodes,
                        tmp / f"kp{kp}-s{seed}",
                    )
                )
                computes += compute
                first_iae = next((c["episode"] for c in curve if c["iae"] < simc["iae"]), None)
                first_both = next(
                    (
                        c["episode"]
                        for c in curve
                        if c["iae"] < simc["iae"] and c["os_pct"] <= simc["os_pct"]
                    ),
                    None,
                )
                beat_iae.append(first_iae if first_iae is not None else float("inf"))
                beat_both.append(first_both if first_both is not None else float("inf"))
                last = curve[-1]
                print(
                    f"  kp0={kp:g} seed {seed}: IAE per episode "
                    + " ".join(f"{c['iae']:.1f}" for c in curve)
                    + f" | final kp {last['kp']:.3f} ki {last['ki']:.4f} kd {last['kd']:.3f}: IAE {last['iae']:.2f} "
                    f"ISE {last['ise']:.2f} %OS {last['os_pct']:.2f} TV {last['tv']:.2f} TV_u {last['tv_u']:.2f} "
                    f"({time.perf_counter() - t0:.0f} s)"
                )
            med = statistics.median(computes)
            print(
                f"  kp0={kp:g}: agent compute per episode median {med:.2f} s (max {max(computes):.2f}), "
                f"{med / 2.0:.2f} of the 2 s target"
            )
            print(
                f"  kp0={kp:g}: episodes to beat SIMC on IAE, median over {a.seeds} seeds: {statistics.median(beat_iae)}; "
                f"on IAE with %OS no worse: {statistics.median(beat_both)} (target <= 10)"
            )
            ok = ok and statistics.median(beat_both) <= 10 and med <= 2.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
