"""``tanklab``: the whole lab on one machine.

    tanklab lab [--speed 50] [--episodes 12] [--out DIR] [--http-port 8080] [--config lab.toml]

Exit codes: 0 done, 1 a part failed (the lab says which and why), 2 bad flag or configuration,
130 stopped by Ctrl-C or SIGTERM (every part stopped, data left readable).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from labcore import config as labconfig
from tanklab.lab import LabConfig, run_lab


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tanklab", description="the virtual two-tank lab")
    sub = p.add_subparsers(dest="command", required=True)
    lab = sub.add_parser(
        "lab", help="PLC, HMI, dashboard and agent on 127.0.0.1; then an evaluation"
    )
    lab.add_argument("--speed", type=float, help="plant seconds per wall second (default 50)")
    lab.add_argument("--episodes", type=int, help="training episodes (default 12)")
    lab.add_argument("--out", type=Path, help="output directory (default out/lab)")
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
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    keys = (
        "speed",
        "episodes",
        "out",
        "http_port",
        "plc_port",
        "init_kp",
        "hold_s",
        "seed",
        "evaluate",
    )
    try:
        cfg = labconfig.load(
            LabConfig,
            section="lab",
            path=args.config,
            overrides={k: getattr(args, k) for k in keys},
        )
    except labconfig.ConfigInvalid as exc:
        print(f"tanklab: error: {exc}", file=sys.stderr)
        return 2
    return run_lab(cfg, config_file=args.config)


if __name__ == "__main__":
    sys.exit(main())
