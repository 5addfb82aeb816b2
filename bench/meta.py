"""Benchmark: tuning held-out tanks of the family, against each tank's best PID.

The suite is the held-out split (``twotank.family.heldout``: the paper's rig first) and two
starts per tank, the paper's kp = 2 and kp = 4 (ki = kp/60, kd = 0.01 kp), scaled by 3.44 / K
of the tank's step test (K in % of the level span per % of output). For each tank:

- its step test, its best PID (the oracle, ``loopmath.oracle``, 80 evaluations) and SIMC
  Tc = 20 from the step test, noise-free on the batched simulator (``twotank.batch``, tied to
  the soft-PLC by tests/twotank/test_batch.py);
- today's TD3 from scratch, for each start and seed: 15 training episodes through the real path
  (a soft-PLC serving the tank's member file at speed max, the HMI's schedule with the tank's
  setpoints and its map's spans, the trainer over Modbus; the agent's stability check on the
  tank's own second-lag model), the gains after episodes 1, 3, 10 and 15 then judged on the
  tank's evaluation on the batch, noise-free, as the oracle was.

The pretrained agent's columns join these when it exists (issue 31's pretraining). Prints the
table and its medians and worst cases as ratios to each tank's best; ``--json`` keeps it.

Usage: python -m bench.meta [--tanks 20] [--only 0 3] [--seeds 1] [--jobs 2] [--json FILE]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from bench.common import free_port, pin, process, soft_plc, wait_port
from hc900 import PidGains
from hmi_client.config import PlcConnection
from labcore import logs
from loopmath.tuning_rules import simc_pi
from plc_emulator.config import EmulatorConfig
from plc_emulator.scan import load_map
from rl_agent.config import AgentConfig, PlantModel
from rl_agent.history import EpisodeLog
from rl_agent.session import train_in_lab
from tanklab.envs.family import scaled_start
from twotank import batch, family
from twotank.best import oracles
from twotank.tank import Tank

AT = (1, 3, 10, 15)


def td3_run(job: dict[str, Any]) -> dict[str, Any]:
    """One TD3 run from scratch on one tank, through a soft-PLC serving its member file."""
    logs.configure(level="error", json=False)
    pin(job["cpu"])
    tank = Tank(**job["tank"])
    start = PidGains(**job["start"])
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        plant = tmp / "tank.toml"
        plant.write_text(tank.as_toml(), encoding="utf-8")
        regmap = load_map(EmulatorConfig(plant=tank))
        (tmp / "map.json").write_text(
            json.dumps(regmap.overlay_on(load_map(EmulatorConfig()))), encoding="utf-8"
        )
        port = free_port()
        args = soft_plc(port, "max", "--start-held", "--seed", str(job["seed"]), "--plant", str(plant))
        with process(args, cpu=job["cpu"] + 1):
            wait_port(port)
            conn = PlcConnection(port=port, map_file=tmp / "map.json")
            cfg = AgentConfig(seed=job["seed"], init_kp=start.kp, init_ki=start.ki,
                              init_kd=start.kd, model=PlantModel(**job["model"]))  # fmt: skip
            hist: list[EpisodeLog] = []
            t0 = time.perf_counter()
            asyncio.run(train_in_lab(conn, cfg, tmp / "train", episodes=max(AT), on_episode=hist.append,
                                     release=False, setpoints=tank.training_setpoints))  # fmt: skip
            wall = time.perf_counter() - t0
    gains = {h.episode: PidGains(kp=h.kp, ki=h.ki, kd=h.kd) for h in hist if h.episode in AT}
    quiet = tank.model_copy(update={"noise_cm": 0.0})
    ev = batch.evaluate([quiet] * len(gains), list(gains.values()))
    return {**job, "iae": {ep: e.iae for ep, e in zip(gains, ev, strict=True)},
            "os": {ep: e.os_pct for ep, e in zip(gains, ev, strict=True)},
            "gains": {ep: g.model_dump() for ep, g in gains.items()}, "wall_s": wall,
            "compute_s": max(h.compute_s for h in hist)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.meta", description=__doc__.split("\n")[0])
    ap.add_argument("--tanks", type=int, default=20, help="held-out tanks (default 20: all)")
    ap.add_argument("--only", type=int, nargs="+", help="these held-out tanks only (indices)")
    ap.add_argument("--seeds", type=int, default=1, help="TD3 seeds per tank and start (default 1)")
    ap.add_argument("--jobs", type=int, default=2, help="TD3 runs side by side (default 2)")
    ap.add_argument("--json", type=Path, help="write the table here")
    a = ap.parse_args(argv)
    picked = a.only if a.only else list(range(a.tanks))
    held = family.heldout()
    tanks = [held[j] for j in picked]
    quiet = [t.model_copy(update={"noise_cm": 0.0}) for t in tanks]
    t0 = time.perf_counter()
    models = batch.step_test(quiet)
    best = [o.best for o in oracles(quiet, models, 80)]
    simc = [simc_pi(m.k_pct, m.fopdt.tau, m.fopdt.theta, 20.0).gains for m in models]
    simc_iae = [e.iae for e in batch.evaluate(quiet, simc)]
    jobs = []
    for j, t, m in zip(picked, tanks, models, strict=True):
        s = m.sopdt
        model = {"k": m.k2_pct, "tau_s": s.tau, "theta_s": s.theta, "tau2_s": s.tau2}
        for kp0 in (2.0, 4.0):
            for seed in range(a.seeds):
                jobs.append({"tank_index": j, "tank": t.model_dump(), "kp0": kp0, "seed": seed,
                             "start": scaled_start(kp0, m.k_pct).model_dump(), "model": model,
                             "cpu": 2 * (len(jobs) % max(a.jobs, 1))})  # fmt: skip
    starts = batch.evaluate([quiet[picked.index(jb["tank_index"])] for jb in jobs],
                            [PidGains(**jb["start"]) for jb in jobs])  # fmt: skip
    # spawned, not forked: a fork of a process that has run numba's compiled code can die
    with ProcessPoolExecutor(max_workers=a.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        runs = list(pool.map(td3_run, jobs))
    wall = time.perf_counter() - t0
    rows: list[dict[str, Any]] = []
    print(f"{'tank':<11}{'start':>6}{'best':>8}{'SIMC20':>8}{'kp0':>5}{'start':>8}"
          + "".join(f"{f'TD3@{ep}':>9}" for ep in AT) + "  (IAE; ratio to best at 15)")  # fmt: skip
    for r, st in zip(runs, starts, strict=True):
        k = picked.index(r["tank_index"])
        b = best[k].iae
        row = {"tank": r["tank_index"], "kp0": r["kp0"], "seed": r["seed"], "best": b,
               "best_gains": best[k].gains.model_dump(), "simc20": simc_iae[k], "start": st.iae,
               "td3": r["iae"], "td3_gains": r["gains"], "wall_s": r["wall_s"],
               "compute_s": r["compute_s"]}  # fmt: skip
        rows.append(row)
        print(f"heldout-{r['tank_index']:02d}{r['seed']:>6}{b:8.2f}{simc_iae[k]:8.2f}{r['kp0']:5g}"
              f"{st.iae:8.2f}" + "".join(f"{r['iae'][ep]:9.2f}" for ep in AT)
              + f"  {r['iae'][15] / b:.3f}")  # fmt: skip
    for ep in AT:
        ratios = [row["td3"][ep] / row["best"] for row in rows]
        worse = sum(row["td3"][ep] > row["start"] for row in rows)
        print(f"TD3 from scratch after {ep:2d} episodes: median {statistics.median(ratios):.3f} x best, "
              f"worst {max(ratios):.3f}; {worse}/{len(rows)} runs worse than their start")  # fmt: skip
    sr = [s / b.iae for s, b in zip(simc_iae, best, strict=True)]
    print(f"SIMC Tc = 20: median {statistics.median(sr):.3f} x best; wall {wall:.0f} s; "
          f"compute per episode at most {max(r['compute_s'] for r in rows):.2f} s")  # fmt: skip
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"rows": rows}, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
