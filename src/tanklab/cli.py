"""``tanklab``: the whole lab on one machine.

    tanklab lab [--speed 50] [--episodes 12] [--out DIR] [--overwrite] [--http-port 8080]
                [--config lab.toml]
    tanklab reproduce --out DIR [--overwrite] [--speed max] [--seeds N] [--episodes 15]
                [--config lab.toml]

Exit codes: 0 done, 1 a part failed (the lab says which and why), 2 bad flag or configuration,
130 stopped by Ctrl-C or SIGTERM (every part stopped, data left readable).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TypeVar

from pydantic import BaseModel

from hmi_client.errors import HmiError, OutputInUse
from labcore import config as labconfig
from labcore import logs
from tanklab import outdir
from tanklab.lab import LabConfig, run_lab

M = TypeVar("M", bound=BaseModel)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tanklab", description="the virtual two-tank lab")
    sub = p.add_subparsers(dest="command", required=True)
    lab = sub.add_parser(
        "lab", help="PLC, HMI, dashboard and agent on 127.0.0.1; then an evaluation"
    )
    lab.add_argument("--speed", type=float, help="plant seconds per wall second (default 50)")
    lab.add_argument("--episodes", type=int, help="training episodes (default 12)")
    lab.add_argument("--out", type=Path, help="output directory (default out/lab)")
    lab.add_argument("--overwrite", action="store_true", default=None,
                     help="replace a previous lab run in --out (refused otherwise)")  # fmt: skip
    lab.add_argument("--http-port", type=int, help="dashboard port (default 8080; 0 = any free)")
    lab.add_argument("--plc-port", type=int, help="emulator's Modbus port (default any free)")
    lab.add_argument("--init-kp", type=float, help="agent's initial kp (default 4.0)")
    lab.add_argument("--hold-s", type=float, help="plant seconds per episode (default 240)")
    lab.add_argument(
        "--eval-hold-s", type=float, help="plant seconds per evaluation step (default 240)"
    )
    lab.add_argument("--seed", type=int, help="seed (default 0)")
    lab.add_argument(
        "--no-evaluate",
        dest="evaluate",
        action="store_false",
        default=None,
        help="skip the final evaluation",
    )
    lab.add_argument(
        "--config", type=Path, help="lab.toml: [lab], and [plc]/[hmi]/[agent] for the parts"
    )
    rep = sub.add_parser(
        "reproduce", help="the paper's study through Modbus: RL, SIMC, relay, robustness; a report"
    )
    rep.add_argument("--out", type=Path, help="report directory (default out/reproduce)")
    rep.add_argument("--overwrite", action="store_true", default=None,
                     help="replace a previous study in --out (refused otherwise)")  # fmt: skip
    rep.add_argument("--speed", help="emulator speed: max (default) or plant s per wall s")
    rep.add_argument("--seeds", type=int, help="runs of each RL experiment (default 1)")
    rep.add_argument("--seed", type=int, help="first seed (default 0)")
    rep.add_argument("--episodes", type=int, help="training episodes per RL run (default 15)")
    rep.add_argument("--hold-s", type=float, help="plant s per training episode (default 240)")
    rep.add_argument("--eval-hold-s", type=float, help="plant s per evaluation step (default 240)")
    rep.add_argument("--settle-s", type=float, help="plant s of settling before runs (default 300)")
    rep.add_argument("--perturbed-settle-s", type=float,
                     help="plant s settling under a robustness condition (default 900)")  # fmt: skip
    rep.add_argument("--step-hold-s", type=float, help="plant s per step-test step (default 1200)")
    rep.add_argument("--tc", type=float, action="append", dest="tcs",
                     help="SIMC Tc, s (repeatable; default 9.21 15 20 25 30)")  # fmt: skip
    rep.add_argument(
        "--noise-cm",
        type=float,
        help="level measurement noise std, cm (default 0.0075; 0 = noise-free)",
    )
    rep.add_argument(
        "--best-budget", type=int, help="evaluations of the best-PID search (default 40; 0 = none)"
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
    rep.add_argument("--config", type=Path, help="lab.toml: its [reproduce] section")
    return p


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
    from tanklab import report
    from tanklab.study import Study, StudyConfig

    cfg = _config(StudyConfig, "reproduce", args)
    if cfg is None or not _claim(cfg.out, outdir.STUDY, overwrite=cfg.overwrite):
        return 2
    logs.configure(level="error", json=False)
    try:
        results = Study(cfg).run()
        full = report.write(results, cfg.out)
    except KeyboardInterrupt:
        print(
            "tanklab: stopped (signal); the emulator is stopped, data so far kept", file=sys.stderr
        )
        return 130
    except (RuntimeError, OSError, HmiError) as exc:
        print(f"tanklab: reproduce failed: {exc}", file=sys.stderr)
        return 1
    v = full["verdict"]
    print(f"tanklab reproduce: done in {full['wall_s'] / 60:.1f} min; the paper's ordering "
          f"{'reproduced' if v['reproduced'] else 'NOT reproduced'}:")  # fmt: skip
    for c in v["checks"]:
        print(f"  {'ok ' if c['holds'] else 'NO '} {c['check']}: {c['detail']}")
    print(f"  report {full['files']['report']}; numbers {cfg.out / 'results.json'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.command == "reproduce":
        return reproduce(args)
    lab = _config(LabConfig, "lab", args)
    if lab is None or not _claim(lab.out, outdir.LAB, overwrite=lab.overwrite):
        return 2
    return run_lab(lab, config_file=args.config)


if __name__ == "__main__":
    sys.exit(main())
