"""``tanklab``: the whole lab on one machine.

    tanklab lab [--speed 50] [--episodes 12] [--out DIR] [--overwrite] [--http-port 8080]
                [--pretrained [FILE]] [--config lab.toml]
    tanklab reproduce --out DIR [--overwrite] [--speed max] [--seeds N] [--episodes 15]
                [--config lab.toml]
    tanklab sweep [--init-kp 2 --init-kp 4] [--reward NAME ...] [--constrained] [--seeds N]
                [--condition C ...] [--episodes N] [--hold-s S] --out DIR [--address ADDR]

Exit codes: 0 done, 1 a part failed (the lab says which and why), 2 bad flag or configuration,
130 stopped by Ctrl-C or SIGTERM (every part stopped, data left readable).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel

from hmi_client.cli import config_help
from hmi_client.errors import HmiError, OutputInUse
from labcore import config as labconfig
from labcore import logs, speed
from labcore.cluster import ClusterError
from rl_agent.rewards import COSTS
from tanklab import outdir
from tanklab.lab import LabConfig, run_lab

M = TypeVar("M", bound=BaseModel)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tanklab", description="the virtual two-tank lab")
    sub = p.add_subparsers(dest="command", required=True)
    lab = sub.add_parser(
        "lab", help="PLC, HMI, dashboard and agent on 127.0.0.1; then an evaluation"
    )
    lab.add_argument(
        "--speed", type=speed.arg, help="plant s per wall s (1 = real time), or max (default 50)"
    )
    lab.add_argument("--episodes", type=int, help="training episodes (default 12)")
    lab.add_argument("--out", type=Path, help="output directory (default out/lab)")
    lab.add_argument("--overwrite", action="store_true", default=None,
                     help="replace a previous lab run in --out (refused otherwise)")  # fmt: skip
    lab.add_argument("--http-port", type=int, help="dashboard port (default 8080; 0 = any free)")
    lab.add_argument("--plc-port", type=int, help="emulator's Modbus port (default any free)")
    lab.add_argument("--init-kp", type=float, help="agent's initial kp (default 4.0)")
    lab.add_argument(
        "--pretrained", nargs="?", const="shipped", metavar="FILE",
        help="the agent starts from a pretrained context tuner (without FILE: the shipped one)",
    )  # fmt: skip
    lab.add_argument("--hold-s", type=float, help="plant seconds per episode (default 240)")
    lab.add_argument(
        "--eval-hold-s", type=float, help="plant seconds per evaluation step (default 240)"
    )
    lab.add_argument(
        "--seed", type=int, help="seed of the emulator's noise and the agent (default 0)"
    )
    lab.add_argument(
        "--no-evaluate",
        dest="evaluate",
        action="store_false",
        default=None,
        help="skip the final evaluation",
    )
    lab.add_argument(
        "--no-plc-core",
        dest="plc_core",
        action="store_false",
        default=None,
        help="let the soft-PLC share the CPUs with the other parts (default: one of its own)",
    )
    lab.add_argument(
        "--plc-realtime",
        type=int,
        metavar="PRIORITY",
        help="SCHED_FIFO priority of the soft-PLC's scan where the OS allows it (default 50; "
        "0 = the normal scheduler)",
    )
    lab.add_argument(
        "--config",
        type=Path,
        help=config_help("lab") + "; the parts read their [plc], [hmi] and [agent] sections",
    )
    rep = sub.add_parser(
        "reproduce", help="the paper's study through Modbus: RL, SIMC, relay, robustness; a report"
    )
    rep.add_argument("--out", type=Path, help="report directory (default out/reproduce)")
    rep.add_argument("--overwrite", action="store_true", default=None,
                     help="replace a previous study in --out (refused otherwise)")  # fmt: skip
    rep.add_argument(
        "--speed", type=speed.arg, help="plant s per wall s (1 = real time), or max (default max)"
    )
    rep.add_argument("--seeds", type=int, help="runs of each RL experiment (default 3)")
    rep.add_argument("--seed", type=int, help="first seed (default 0)")
    _timing_flags(rep)
    rep.add_argument("--step-hold-s", type=float, help="plant s per step-test step (default 1200)")
    rep.add_argument("--tc", type=float, action="append", dest="tcs",
                     help="SIMC Tc, s (repeatable; default 9.21 15 20 25 30)")  # fmt: skip
    rep.add_argument(
        "--best-budget", type=int, help="evaluations of the best-PID search (default 80; 0 = none)"
    )
    rep.add_argument(
        "--robust-budget", type=int,
        help="evaluations of the robust best-PID search, on the batched rig (default 600; "
        "0 = none)",
    )  # fmt: skip
    rep.add_argument(
        "--pretrained", metavar="FILE|shipped|none",
        help="the pretrained agent of the row 'meta-RL (pretrained)' (default shipped; none: "
        "leave the row out)",
    )  # fmt: skip
    rep.add_argument(
        "--meta-episodes", type=int, help="episodes of each pretrained run (default 3)"
    )
    rep.add_argument(
        "--bo-budget",
        type=int,
        help="evaluations of the Bayesian-optimisation peer (default 15; 0 = none)",
    )
    rep.add_argument("--max-os", type=float,
                     help="overshoot limit of both searches, %% (default 8)")  # fmt: skip
    rep.add_argument(
        "--no-curve",
        dest="curve",
        action="store_false",
        default=None,
        help="skip evaluating every episode's gains (the learning curve uses training IAE)",
    )
    rep.add_argument("--appendix", action="store_true", default=None,
                     help="the appendix's grid as Ray tasks: RL-1 to RL-10 (rewards, starts, "
                     "constraints), SIMC for each Tc and the relay; the table beside the paper's")  # fmt: skip
    rep.add_argument("--address", help="with --appendix: a Ray cluster (default: a local Ray)")
    rep.add_argument(
        "--workers", type=int, help="with --appendix: CPUs of the local Ray (default: all)"
    )
    rep.add_argument("--config", type=Path, help=config_help("reproduce"))
    sw = sub.add_parser(
        "sweep", help="RL runs over a grid of configurations on Ray, each with its own soft-PLC"
    )
    sw.add_argument("--init-kp", type=float, action="append",
                    help="agent's initial kp (repeatable; default 4)")  # fmt: skip
    sw.add_argument("--reward", action="append", choices=sorted(COSTS),
                    help="cost (repeatable; default abs_du2: |e| + w du^2, w = [agent] du2_weight)")  # fmt: skip
    sw.add_argument("--constrained", action="store_true", default=None,
                    help="the constrained training schedule (loop 1's output at most 50 %%)")  # fmt: skip
    sw.add_argument("--seeds", type=int, help="runs of each configuration (default 1)")
    sw.add_argument("--seed", type=int, help="first seed (default 0)")
    sw.add_argument("--condition", action="append",
                    help="evaluation condition (repeatable; default nominal valve50 flowkp50)")  # fmt: skip
    _timing_flags(sw)
    sw.add_argument(
        "--out", type=Path, help="directory for sweep.json, report.md (default out/sweep)"
    )
    sw.add_argument("--overwrite", action="store_true", default=None,
                    help="replace a previous sweep in --out (refused otherwise)")  # fmt: skip
    sw.add_argument("--address", help="a Ray cluster (ray start --head); default: a local Ray")
    sw.add_argument("--workers", type=int, help="CPUs of the local Ray (default: all)")
    sw.add_argument("--config", type=Path, help=config_help("sweep"))
    ds = sub.add_parser("dataset", help="share recorded data as a standard offline-RL dataset")
    dsub = ds.add_subparsers(dest="dataset_command", required=True)
    ex = dsub.add_parser(
        "export", help="write an HMI data directory's episodes as a Minari dataset",
        description="Write the episodes an HMI recorded in DIR (hmi-client record or run) as "
        "the Minari dataset NAME (namespace/name-v0), under MINARI_DATASETS_PATH or "
        "~/.minari/datasets: observations PV, SP, error, output before and mode; actions the "
        "gains in force and the output; rewards minus the paper's cost. minari.load_dataset(NAME) "
        "reads it; so does rl-agent offline --minari NAME.",
    )  # fmt: skip
    ex.add_argument("directory", type=Path, metavar="DIR", help="the HMI's data directory")
    ex.add_argument("--minari", required=True, metavar="NAME", help="the dataset's id")
    return p


def dataset_export(args: argparse.Namespace) -> int:
    from hmi_client.historian import HistoryError
    from rl_agent import dataset

    try:
        ds = dataset.export(args.directory, args.minari)
    except HistoryError as exc:
        print(f"tanklab: error: {exc}", file=sys.stderr)
        return 2
    print(f"tanklab dataset: {args.minari}: {ds.total_episodes} episodes, {ds.total_steps} steps "
          f"(minari.load_dataset({args.minari!r}))")  # fmt: skip
    return 0


def _timing_flags(p: argparse.ArgumentParser) -> None:
    """The flags of ``tanklab.sweep.RunTiming``'s fields, which a study and a sweep share."""
    p.add_argument("--episodes", type=int, help="training episodes per RL run (default 15)")
    p.add_argument("--hold-s", type=float, help="plant s per training episode (default 240)")
    p.add_argument("--eval-hold-s", type=float, help="plant s per evaluation step (default 240)")
    p.add_argument("--settle-s", type=float, help="plant s of settling before runs (default 300)")
    p.add_argument("--perturbed-settle-s", type=float,
                   help="plant s settling under a robustness condition (default 900)")  # fmt: skip
    p.add_argument("--noise-cm", type=float,
                   help="level measurement noise std, cm (default 0.0075; 0 = noise-free)")  # fmt: skip


def _config(model: type[M], section: str, args: argparse.Namespace) -> M | None:
    """The section's configuration: defaults < lab.toml < env < every flag given (each flag's
    dest is the field's name, so a new field with a flag needs nothing here). None after
    printing the field at fault."""
    try:
        return labconfig.load(
            model, section=section, path=args.config, overrides=labconfig.flags(model, args)
        )
    except labconfig.ConfigInvalid as exc:
        print(f"tanklab: error: {exc}", file=sys.stderr)
        return None


def _has_ray() -> bool:
    """Ray is an extra: say so before anything starts."""
    try:
        import ray  # noqa: F401
    except ImportError:
        print("tanklab: error: this needs Ray: pip install -e '.[ray]'", file=sys.stderr)
        return False
    return True


def _claim(out: Path, entries: tuple[str, ...], *, overwrite: bool) -> bool:
    """``out`` made ready for a new run (tanklab.outdir.claim); False after saying why not."""
    try:
        removed = outdir.claim(out, entries, overwrite=overwrite)
    except OutputInUse as exc:
        print(f"tanklab: error: {exc}", file=sys.stderr)
        return False
    if removed:
        print(
            f"tanklab: replaced the previous run in {out} ({', '.join(removed)})", file=sys.stderr
        )
    return True


def reproduce(args: argparse.Namespace) -> int:
    from rl_agent.meta import ModelFileError
    from tanklab import report
    from tanklab.study import Study, StudyConfig

    cfg = _config(StudyConfig, "reproduce", args)
    if cfg is None or (cfg.appendix and not _has_ray()):
        return 2
    try:
        study = Study(cfg)  # loads the pretrained agent: a bad file is refused before anything
    except ModelFileError as exc:
        print(f"tanklab: error: reproduce.pretrained: {exc}", file=sys.stderr)
        return 2
    if not _claim(cfg.out, outdir.STUDY, overwrite=cfg.overwrite):
        return 2
    logs.configure(level="error", json=False)
    try:
        results = study.run()
        full = report.write(results, cfg.out)
    except KeyboardInterrupt:
        print(
            "tanklab: stopped (signal); the emulator is stopped, data so far kept", file=sys.stderr
        )
        return 130
    except ClusterError as exc:
        print(f"tanklab reproduce: error: {exc}", file=sys.stderr)
        return 2
    except (RuntimeError, OSError, HmiError) as exc:
        print(f"tanklab: reproduce failed: {exc}", file=sys.stderr)
        return 1
    v = full["verdict"]
    print(f"tanklab reproduce: done in {full['wall_s'] / 60:.1f} min; the paper's ordering "
          f"{'reproduced' if v['reproduced'] else 'NOT reproduced'}:")  # fmt: skip
    for c in v["checks"]:
        print(f"  {'ok ' if c['holds'] else 'NO '} {c['check']}: {c['detail']}")
    if v.get("meta"):
        print(f"  and the pretrained agent: {v['meta']}")
    print(f"  report {full['files']['report']}; numbers {cfg.out / 'results.json'}")
    return 0


def sweep(args: argparse.Namespace) -> int:
    from tanklab.sweep import SweepConfig, run_sweep, write

    cfg = _config(SweepConfig, "sweep", args)
    if cfg is None:
        return 2
    if not _has_ray() or not _claim(cfg.out, outdir.SWEEP, overwrite=cfg.overwrite):
        return 2
    logs.configure(level="error", json=False)
    runs = cfg.runs()
    where = f"the Ray cluster at {cfg.address}" if cfg.address else "a local Ray"
    print(f"tanklab sweep: {len(runs)} runs on {where}", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    try:
        entries = run_sweep(runs, cfg.out, address=cfg.address, workers=cfg.workers)
    except KeyboardInterrupt:
        print("tanklab: stopped (signal); finished runs are in --out/runs", file=sys.stderr)
        return 130
    except ClusterError as exc:
        print(f"tanklab sweep: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a run failed: ray.exceptions.RayTaskError names it
        print(f"tanklab: sweep failed: {exc}", file=sys.stderr)
        return 1
    wall_s = round(time.monotonic() - t0, 1)
    files = write(cfg.out, entries, about={"config": cfg.model_dump(mode="json"), "wall_s": wall_s})
    print(f"tanklab sweep: {len(entries)} runs in {wall_s / 60:.1f} min; "
          f"report {files['report']}; runs {files['json']}")  # fmt: skip
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.command == "reproduce":
        return reproduce(args)
    if args.command == "sweep":
        return sweep(args)
    if args.command == "dataset":
        return dataset_export(args)
    lab = _config(LabConfig, "lab", args)
    if lab is None or not _claim(lab.out, outdir.LAB, overwrite=lab.overwrite):
        return 2
    return run_lab(lab, config_file=args.config)


if __name__ == "__main__":
    sys.exit(main())
