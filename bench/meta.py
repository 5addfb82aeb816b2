"""Benchmark: tuning held-out tanks of the family, against each tank's best PID.

The suite is the held-out split (``twotank.family.heldout``: the paper's rig first) and two
starts per tank, the paper's kp = 2 and kp = 4 (ki = kp/60, kd = 0.01 kp), scaled by 3.44 / K
of the tank's step test (K in % of the level span per % of output); and the paper's rig from
both starts with ``--rig-seeds`` seeds each (default 10). For each tank:

- its step test, its best PID (the oracle, ``twotank.best``, 80 evaluations) and SIMC Tc = 20
  from the step test, noise-free on the batched simulator (``twotank.batch``, tied to the
  soft-PLC by tests/twotank/test_batch.py);
- the pretrained agent (``rl-agent train --pretrained``: the shipped model, or ``--model
  FILE``) for 10 episodes, and with ``--agents td3`` today's TD3 from scratch for 15, each through the
  real path: a soft-PLC serving the tank's member file at speed max (its noise on, seeded),
  the HMI's schedule with the tank's setpoints and its map's spans and, as its supervisor's
  safe gains, SIMC Tc = 2 theta from the step test; the trainer over Modbus;
  the Ms check on the tank's own step-test model (second lag). The gains after episodes
  1, 3, 10 (and 15) are then judged on the tank's evaluation on the batch, noise-free, as the
  oracle was.

Prints the table, its medians and worst cases as ratios to each tank's best, and the runs
that ended worse than their start; ``--json`` keeps it.

Usage: python -m bench.meta [--only 0 3] [--rig-seeds 10] [--agents meta td3] [--jobs 2]
                           [--json FILE]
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

from bench.common import free_port, member_files, pin, process, soft_plc, wait_port
from hc900 import Tuning
from hmi_client.config import PlcConnection
from labcore import logs
from loopmath.model import LoopModel
from loopmath.robust import settling_pi
from loopmath.tuning_rules import simc_pi
from rl_agent import meta
from rl_agent.config import AgentConfig
from rl_agent.history import EpisodeLog
from rl_agent.session import train_in_lab
from tanklab.envs.family import scaled_start
from twotank import batch, family
from twotank import best as best_mod
from twotank.best import oracles
from twotank.tank import Tank

TD3_AT = (1, 3, 10, 15)
META_AT = (1, 3, 10)


def agent_run(job: dict[str, Any]) -> dict[str, Any]:
    """One run on one tank, through a soft-PLC serving its member file: the pretrained agent
    (``job["model"]``: its file, "shipped" for the package's) or TD3 from scratch."""
    logs.configure(level="error", json=False)
    pin(job["cpu"])
    tank = Tank(**job["tank"])
    start = Tuning(**job["start"])
    at = META_AT if job["kind"] == "meta" else TD3_AT
    tuner = None
    if job["kind"] == "meta":
        tuner, _ = meta.load(None if job["model"] == "shipped" else Path(job["model"]))
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        plant, regmap_file = member_files(tank, tmp)
        port = free_port()
        args = soft_plc(port, "max", "--start-held", "--seed", str(job["seed"]), "--plant", str(plant))
        with process(args, cpu=job["cpu"] + 1):
            wait_port(port)
            conn = PlcConnection(port=port, map_file=regmap_file)
            cfg = AgentConfig(seed=job["seed"], init_kp=start.kp, init_ki=start.ki,
                              init_kd=start.kd, model=LoopModel(**job["model_fit"]),
                              pretrained_model_episodes=job.get("model_episodes", 0))  # fmt: skip
            hist: list[EpisodeLog] = []
            t0 = time.perf_counter()
            asyncio.run(train_in_lab(conn, cfg, tmp / "train", episodes=max(at), on_episode=hist.append,
                                     release=False, setpoints=tank.training_setpoints, tuner=tuner,
                                     safe_gains=Tuning(**job["safe"])))  # fmt: skip
            wall = time.perf_counter() - t0
    gains = {h.episode: Tuning(kp=h.kp, ki=h.ki, kd=h.kd) for h in hist if h.episode in at}
    quiet = best_mod.quiet(tank)
    ev = batch.evaluate([quiet] * len(gains), list(gains.values()))
    return {**job, "iae": {ep: e.iae for ep, e in zip(gains, ev, strict=True)},
            "os": {ep: e.os_pct for ep, e in zip(gains, ev, strict=True)},
            "gains": {ep: g.model_dump() for ep, g in gains.items()}, "wall_s": wall,
            "compute_s": max(h.compute_s for h in hist),
            "refused": sum(h.refused > 0 for h in hist)}  # fmt: skip


def _ratios(rows: list[dict[str, Any]], kind: str, ep: int) -> list[float]:
    return [r[kind][ep] / r["best"] for r in rows if kind in r]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.meta", description=__doc__.split("\n")[0])
    ap.add_argument("--only", type=int, nargs="+", help="these held-out tanks only (indices)")
    ap.add_argument("--rig-seeds", type=int, default=10,
                    help="seeds per start on the paper's rig (default 10; 0: none)")  # fmt: skip
    ap.add_argument("--model", default="shipped", help="the pretrained model (default: shipped)")
    ap.add_argument("--agents", nargs="+", choices=("meta", "td3"), default=["meta"],
                    help="meta: the pretrained agent (10 episodes); td3: today's TD3 from scratch "
                    "(15 episodes, the suite only); default meta")  # fmt: skip
    ap.add_argument("--jobs", type=int, default=2, help="runs side by side (default 2)")
    ap.add_argument("--json", type=Path, help="write the table here")
    ap.add_argument("--card", type=Path,
                    help="write the pretrained agent's summary into this model card (its section "
                    "'Held-out results through the real path')")  # fmt: skip
    a = ap.parse_args(argv)
    picked = a.only if a.only else list(range(family.HELDOUT_SIZE))
    held = family.heldout()
    quiet = [best_mod.quiet(held[j]) for j in range(len(held))]
    t0 = time.perf_counter()
    models = batch.step_test(quiet)
    bests = [o.best for o in oracles(quiet, models, 80)]
    simc = [simc_pi(m.fopdt.k_pct, m.fopdt.tau, m.fopdt.theta, 20.0).gains for m in models]
    simc_iae = [e.iae for e in batch.evaluate(quiet, simc)]
    # the supervisor's safe gains, as the engineer with a step test would set them: SIMC with
    # Tc = 2 theta (robust: the PLC's own, the paper's kp = 4 start, is unstable on a tank with
    # a long sample line, and a fallback to it wrecks the runs that follow)
    safe = [settling_pi(m.fopdt) for m in models]
    cases = [(j, kp0, 0, "suite") for j in picked for kp0 in (2.0, 4.0)]
    cases += [(0, kp0, s, "rig") for kp0 in (2.0, 4.0) for s in range(a.rig_seeds)]
    jobs = []
    kinds = list(a.agents)
    a.td3 = "td3" in kinds
    for j, kp0, seed, group in cases:
        m = models[j]
        fit = {"k": m.sopdt.k_pct, "tau_s": m.sopdt.tau, "theta_s": m.sopdt.theta, "tau2_s": m.sopdt.tau2}
        for kind in kinds:
            if kind == "td3" and group == "rig":
                continue  # the paper's rig from scratch: bench.agent's ten-seed tables
            jobs.append({"kind": kind, "group": group, "tank_index": j, "tank": held[j].model_dump(),
                         "kp0": kp0, "seed": seed, "start": scaled_start(kp0, m.fopdt.k_pct).model_dump(),
                         "model_fit": fit, "model": a.model, "safe": safe[j].model_dump(),
                         "cpu": 2 * (len(jobs) % max(a.jobs, 1))})  # fmt: skip
    starts = {(j, kp0): e.iae for (j, kp0), e in zip(
        [(j, kp0) for j in range(len(held)) for kp0 in (2.0, 4.0)],
        batch.evaluate([quiet[j] for j in range(len(held)) for _ in (2.0, 4.0)],
                       [scaled_start(kp0, models[j].fopdt.k_pct) for j in range(len(held)) for kp0 in (2.0, 4.0)]),
        strict=True)}  # fmt: skip
    # spawned, not forked: a fork of a process that has run numba's compiled code can die
    with ProcessPoolExecutor(max_workers=a.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        runs = list(pool.map(agent_run, jobs))
    wall = time.perf_counter() - t0
    rows: dict[tuple[str, int, float, int], dict[str, Any]] = {}
    for r in runs:
        key = (r["group"], r["tank_index"], r["kp0"], r["seed"])
        k = r["tank_index"]
        row = rows.setdefault(key, {"group": r["group"], "tank": k, "kp0": r["kp0"], "seed": r["seed"],
                                    "best": bests[k].iae, "best_gains": bests[k].gains.model_dump(),
                                    "simc20": simc_iae[k], "start": starts[(k, r["kp0"])]})  # fmt: skip
        row[r["kind"]] = r["iae"]
        row[f"{r['kind']}_gains"] = r["gains"]
        row[f"{r['kind']}_wall_s"] = r["wall_s"]
        row[f"{r['kind']}_compute_s"] = r["compute_s"]
        row[f"{r['kind']}_refused"] = r["refused"]
    table = list(rows.values())
    head = (f"{'tank':<11}{'kp0':>4}{'seed':>5}{'best':>8}{'SIMC20':>8}{'start':>8}"
            + (f"{'TD3@15':>8}" if a.td3 else "") + "".join(f"{f'meta@{ep}':>9}" for ep in META_AT)
            + "  (IAE; meta@3 / best)")  # fmt: skip
    print(head)
    for row in table:
        print(f"heldout-{row['tank']:02d}{row['kp0']:4g}{row['seed']:5d}{row['best']:8.2f}{row['simc20']:8.2f}"
              f"{row['start']:8.2f}" + (f"{row['td3'][15]:8.2f}" if "td3" in row else ("" if not a.td3 else f"{'':8}"))
              + "".join(f"{row['meta'][ep]:9.2f}" if "meta" in row else f"{'':9}" for ep in META_AT)
              + (f"  {row['meta'][3] / row['best']:.3f}" if "meta" in row else ""))  # fmt: skip
    for group, label in (("suite", "held-out suite"), ("rig", "paper's rig, seeds")):
        part = [r for r in table if r["group"] == group]
        if not part:
            continue
        if "meta" in kinds:
            for ep in META_AT:
                rs = _ratios(part, "meta", ep)
                print(f"{label}: meta after {ep:2d} episodes: median {statistics.median(rs):.3f} x "
                      f"best, worst {max(rs):.3f} ({len(rs)} runs)")  # fmt: skip
            worse = sum(r["meta"][ep] > r["start"] for r in part for ep in META_AT)
            print(f"{label}: {worse} of {len(part) * len(META_AT)} meta tunings (after 1, 3 and "
                  "10 episodes) worse than their start")  # fmt: skip
        if group == "suite" and a.td3:
            for ep in TD3_AT:
                rs = _ratios(part, "td3", ep)
                print(f"{label}: TD3 from scratch after {ep:2d} episodes: median "
                      f"{statistics.median(rs):.3f} x best, worst {max(rs):.3f}")  # fmt: skip
    sr = [s / b.iae for s, b in zip([simc_iae[j] for j in picked], [bests[j] for j in picked], strict=True)]
    comp = {k: max(r["compute_s"] for r in runs if r["kind"] == k) for k in kinds}
    print(f"SIMC Tc = 20: median {statistics.median(sr):.3f} x best, worst {max(sr):.3f}; wall {wall:.0f} s "
          f"with {a.jobs} jobs; compute per episode at most {comp} s")  # fmt: skip
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"rows": table, "wall_s": wall}, indent=1), encoding="utf-8")
    if a.card and "meta" in kinds:
        write_card(a.card, table, wall, comp["meta"])
    return 0


CARD_SECTION = "## Held-out results through the real path"


def write_card(path: Path, table: list[dict[str, Any]], wall: float, compute: float) -> None:
    """The pretrained agent's bench figures as the model card's section (replaced if there)."""
    lines = [CARD_SECTION, "",
             "`python -m bench.meta`: each run through a soft-PLC over Modbus (its noise on), the "
             "HMI's schedule and supervisor (safe gains SIMC Tc = 2 theta), the Ms check (<= 2.0) "
             "on the tank's step-test model; the gains after 1, 3 and 10 episodes judged on the "
             "tank's noise-free evaluation against its best PID (the oracle, 80 evaluations).", "",
             "| runs | after | median | worst | worse than start |", "|---|---|---|---|---|"]  # fmt: skip
    for group, label in (("suite", "20 held-out tanks x kp0 2, 4"), ("rig", "paper's rig x kp0 2, 4 x 10 seeds")):
        part = [r for r in table if r["group"] == group and "meta" in r]
        for ep in META_AT:
            rs = _ratios(part, "meta", ep)
            worse = sum(r["meta"][ep] > r["start"] for r in part)
            lines.append(f"| {label} | {ep} | {statistics.median(rs):.3f} | {max(rs):.3f} | "
                         f"{worse} of {len(part)} |")  # fmt: skip
    lines += ["", f"Wall time {wall / 60:.0f} min on 2 cores (2 runs side by side); the agent's "
              f"compute per episode at most {compute:.2f} s.", ""]  # fmt: skip
    text = path.read_text(encoding="utf-8")
    head = text.split(CARD_SECTION)[0].rstrip() + "\n\n"
    path.write_text(head + "\n".join(lines), encoding="utf-8")


if __name__ == "__main__":
    sys.exit(main())
