"""Benchmark 5: the agent through the lab, and its learning curve.

1. Compute per episode (updates + data handling) with the default settings, against the 2 s
   target (run with ``--jobs 1`` for this figure: parallel runs share the two cores).
2. Learning: for each start and seed, the training episodes (15) in lockstep against a soft-PLC
   at max speed with its default sensor noise, through the same path as ``tanklab lab`` and
   ``tanklab reproduce`` (``rl_agent.session.train_in_lab``: the HMI's schedule and the trainer
   over Modbus/TCP). The gains after the episodes named by ``--eval-at`` (all by default) are
   evaluated on the paper's sequence (60, 65, 60, 63 cm) against SIMC Tc = 20 and, with
   ``--best``, the best PID found by ``hmi-client tune best``.
Prints the learning curves, a variant table row per start (IAE after episodes 5, 10 and 15,
final %OS, compute per episode) and the medians over the seeds.

Usage: python -m bench.agent [--seeds 5] [--first-seed 0] [--episodes 15] [--init-kp 4 2] [--noise-cm CM]
       [--set explore_std=0.1 --set trust_step=0.25 ...] [--eval-at 5 10 15] [--jobs 2]
       [--best KP,KI,KD] [--plc-seed-offset K]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from bench.common import free_port, pin, process, soft_plc, wait_port
from hc900 import Tuning, paper_start
from hmi_client.config import PlcConnection
from hmi_client.experiments import evaluate
from labcore import logs
from rl_agent.config import AgentConfig
from rl_agent.history import EpisodeLog
from rl_agent.session import train_in_lab
from tanklab.paper import SIMC_TC20


def plc_args(port: int, noise_cm: float | None, seed: int) -> list[str]:
    """A soft-PLC held from its first scan (so its seeded noise is the same every run)."""
    extra = ["--seed", str(seed), "--start-held"]
    if noise_cm is not None:
        extra += ["--noise-cm", str(noise_cm)]
    return soft_plc(port, "max", *extra)


def one_run(job: dict[str, Any]) -> dict[str, Any]:
    """One seed from one start, with its own soft-PLC (the plant's noise seeded by the seed)."""
    logs.configure(level="error", json=False)
    cpu = job["cpu"]
    pin(cpu)  # the agent (and the HMI's schedule) on one core, its PLC on the other
    port = free_port()
    cfg = AgentConfig(seed=job["seed"], init_kp=job["init_kp"], **job["overrides"])
    plc_seed = job["seed"] + job["plc_seed_offset"]
    with (
        process(plc_args(port, job["noise_cm"], plc_seed), cpu=cpu + 1),
        tempfile.TemporaryDirectory() as d,
    ):
        wait_port(port)
        tmp = Path(d)
        conn = PlcConnection(port=port)
        hist: list[EpisodeLog] = []
        t0 = time.perf_counter()
        asyncio.run(
            train_in_lab(conn, cfg, tmp / "train", episodes=job["episodes"],
                         on_episode=hist.append, release=False)
        )  # fmt: skip
        train_s = time.perf_counter() - t0
        curve = []
        at = set(job["eval_at"] or range(1, job["episodes"] + 1)) | {job["episodes"]}
        for h in hist:
            if h.episode not in at:
                continue
            g = Tuning(kp=h.kp, ki=h.ki, kd=h.kd)
            # the plant stays held between runs: each evaluation starts where the last ended,
            # the same every time (released, it ran on freely for as long as the wall clock let)
            ev = evaluate(conn, g, tmp / f"eval-{h.episode}", release=False)
            m = asyncio.run(ev).average.as_dict()
            curve.append({"episode": h.episode, "kp": h.kp, "ki": h.ki, "kd": h.kd, **m})
    return {
        **job,
        "curve": curve,
        "compute": [h.compute_s for h in hist],
        "explored": sum(h.explored for h in hist),
        "refused": sum(h.refused for h in hist),
        "fallbacks": sum(bool(h.fallback) for h in hist),
        "train_s": train_s,
    }


def reference(noise_cm: float | None, gains: dict[str, Tuning]) -> dict[str, dict[str, float]]:
    logs.configure(level="error", json=False)
    port = free_port()
    out = {}
    with process(plc_args(port, noise_cm, 1)), tempfile.TemporaryDirectory() as d:
        wait_port(port)
        conn = PlcConnection(port=port)
        for name, g in gains.items():
            ev = evaluate(conn, g, Path(d) / name, release=False)
            out[name] = asyncio.run(ev).average.as_dict()
    return out


def parse_value(v: str) -> Any:
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--first-seed", type=int, default=0, help="seeds first-seed .. +seeds-1")
    ap.add_argument("--episodes", type=int, default=15)
    ap.add_argument("--init-kp", type=float, nargs="+", default=[4.0, 2.0])
    ap.add_argument("--noise-cm", type=float, help="level noise std, cm (default: the PLC's)")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="an [agent] setting for this variant (JSON value), repeatable",
    )
    ap.add_argument(
        "--eval-at",
        type=int,
        nargs="*",
        default=None,
        help="episodes whose gains are evaluated (default every one)",
    )
    ap.add_argument("--jobs", type=int, default=1, help="runs side by side (each with its own PLC)")
    ap.add_argument("--best", help="kp,ki,kd of the best PID, for the ratio column")
    ap.add_argument("--name", default="default", help="the variant's name in the table")
    ap.add_argument(
        "--plc-seed-offset",
        type=int,
        default=0,
        help="each run's PLC (its sensor noise and u exploration) is seeded with the agent's "
        "seed plus this, so the plant's draws can change while the agent's stay (default 0)",
    )
    a = ap.parse_args(argv)
    overrides = {k: parse_value(v) for k, v in (s.split("=", 1) for s in a.set)}
    AgentConfig(**overrides)  # a bad setting fails here, before anything runs
    refs: dict[str, Tuning] = {"simc": SIMC_TC20}
    if a.best:
        kp, ki, kd = (float(x) for x in a.best.split(","))
        refs["best"] = Tuning(kp=kp, ki=ki, kd=kd)
    for kp in a.init_kp:
        refs[f"start{kp:g}"] = paper_start(kp)
    ref = reference(a.noise_cm, refs)
    simc = ref["simc"]
    print(
        f"bench 5: the agent through the lab (lockstep, soft-PLC at max speed), variant {a.name}: {overrides}"
    )
    for name, m in ref.items():
        print(
            f"  {name}: IAE {m['iae']:.2f}, ISE {m['ise']:.2f}, %OS {m['os_pct']:.2f}, "
            f"TV {m['tv']:.2f}, TV_u {m['tv_u']:.2f}, ST {m['st_s']:.1f} s"
        )
    jobs = [
        {"seed": seed, "init_kp": kp, "overrides": overrides, "noise_cm": a.noise_cm,
         "episodes": a.episodes, "eval_at": a.eval_at, "cpu": i % 2,
         "plc_seed_offset": a.plc_seed_offset}
        for i, (kp, seed) in enumerate((kp, s) for kp in a.init_kp for s in range(a.first_seed, a.first_seed + a.seeds))
    ]  # fmt: skip
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        results = list(pool.map(one_run, jobs))
    ok = True
    for kp in a.init_kp:
        runs = [r for r in results if r["init_kp"] == kp]
        for r in runs:
            c, last = r["curve"], r["curve"][-1]
            print(
                f"  kp0={kp:g} seed {r['seed']}: IAE at episodes "
                + " ".join(f"{p['episode']}:{p['iae']:.1f}" for p in c)
                + f" | final kp {last['kp']:.3f} ki {last['ki']:.4f} kd {last['kd']:.3f}: IAE {last['iae']:.2f} "
                f"ISE {last['ise']:.2f} %OS {last['os_pct']:.2f} TV {last['tv']:.2f} TV_u {last['tv_u']:.2f}"
                f" | explored {r['explored']} refused {r['refused']} fallbacks {r['fallbacks']} ({r['train_s']:.0f} s)"
            )

        def med_at(ep: int, key: str = "iae", rs: list[dict[str, Any]] = runs) -> float:
            vals = [p[key] for r in rs for p in r["curve"] if p["episode"] == ep]
            return statistics.median(vals) if vals else float("nan")

        computes = [c for r in runs for c in r["compute"]]
        med = statistics.median(computes)
        e = a.episodes
        fin = {k: med_at(e, k) for k in ("iae", "ise", "os_pct")}
        beats = (
            fin["iae"] < simc["iae"]
            and fin["ise"] < simc["ise"]
            and fin["os_pct"] <= simc["os_pct"]
        )
        ratio = f", {fin['iae'] / ref['best']['iae']:.3f} x best" if "best" in ref else ""
        print(
            f"  | {a.name} | kp0={kp:g} | {a.seeds} | {med_at(5):.1f} | {med_at(10):.1f} | {fin['iae']:.1f} "
            f"| {fin['ise']:.1f} | {fin['os_pct']:.1f} | {med:.2f} s |  (medians; final beats SIMC on IAE, ISE "
            f"and %OS: {'yes' if beats else 'no'}{ratio}; compute max {max(computes):.2f} s)"
        )
        ok = ok and beats and med <= 2.0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
