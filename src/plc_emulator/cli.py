"""``plc-emulator``: serve the soft-PLC over Modbus/TCP, or print its register map.

    plc-emulator serve [--host 127.0.0.1] [--port 5020] [--unit 1] [--scan-ms 100]
                       [--speed 1|N|max] [--seed N] [--float-format FP_B] [--config lab.toml]
                       [--plant TANK.toml]
    plc-emulator registers [--json | --markdown | --overlay] [--plant TANK.toml]
    plc-emulator family --describe | --sample N --seed S --out DIR | --heldout --out DIR

Exit codes: 0 after a clean stop (SIGINT/SIGTERM), 2 for a bad flag or configuration,
1 if the server could not start or the scan task failed.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from pathlib import Path

import structlog

from hc900 import FloatFormat, MapError, builtin_map
from hc900.docs import render_markdown
from labcore import config as labconfig
from labcore import logs, speed
from plc_emulator import family_cli
from plc_emulator.config import EmulatorConfig
from plc_emulator.plc import RealtimeRefused, SoftPlc, enter_realtime
from plc_emulator.scan import load_map
from twotank.tank import Tank, TankInvalid

log = structlog.get_logger("plc_emulator")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="plc-emulator", description="HC900 soft-PLC for the two-tank lab"
    )
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("serve", help="run the plant and both loops and serve Modbus/TCP")
    s.add_argument(
        "--config", type=Path, help="lab.toml; its [plc] section (env TANKLAB_PLC_* overrides it)"
    )
    s.add_argument("--host", help="address to listen on (default 127.0.0.1)")
    s.add_argument(
        "--port", type=int, help="TCP port (default 5020, 802 with TLS; 0 = any free port)"
    )
    s.add_argument("--unit", type=int, help="Modbus unit id answered, besides 0 (default 1)")
    s.add_argument("--scan-ms", type=float, help="scan period in ms of plant time (default 100)")
    s.add_argument(
        "--speed", type=speed.arg, help="plant s per wall s (1 = real time), or max (default 1)"
    )
    s.add_argument("--seed", type=int, help="seed for measurement noise (default: fresh, logged)")
    s.add_argument(
        "--float-format",
        choices=[f.value for f in FloatFormat],
        help="32-bit word order (default FP_B)",
    )
    s.add_argument("--map", type=Path, dest="map_file", help="custom register map (TOML or JSON)")
    s.add_argument(
        "--plant",
        type=Path,
        metavar="TANK.toml",
        help="serve this tank (a member file: plc-emulator family --sample writes them; "
        "default: [plc.plant] of --config, else the paper's rig)",
    )
    s.add_argument(
        "--noise-cm",
        type=float,
        help="level measurement noise std, cm (default 0.0075; 0 = noise-free)",
    )
    s.add_argument(
        "--watchdog-s", type=float, help="heartbeat timeout in plant s, 0 = off (default 0)"
    )
    s.add_argument(
        "--realtime",
        type=int,
        metavar="PRIORITY",
        help="scan under SCHED_FIFO at PRIORITY 1-99 (Linux; root or CAP_SYS_NICE; default 0: "
        "the normal scheduler)",
    )
    s.add_argument(
        "--trace-marker",
        type=Path,
        metavar="FILE",
        help="write a line to FILE at each overrun (Linux: /sys/kernel/tracing/trace_marker, "
        "to see in the kernel's trace what held the scan back)",
    )
    s.add_argument(
        "--start-held",
        action="store_true",
        default=None,
        help="hold after the first scan until a client writes lab.hold_at_scan",
    )
    tls = s.add_argument_group(
        "Modbus/TCP Security",
        "TLS 1.2+ with a client certificate signed by --tls-ca required; the client's role "
        "(viewer, operator, engineer) comes from its certificate's extension "
        "1.3.6.1.4.1.50316.802.1",
    )
    tls.add_argument("--tls-cert", type=Path, help="the PLC's certificate (PEM)")
    tls.add_argument("--tls-key", type=Path, help="its private key (PEM)")
    tls.add_argument("--tls-ca", type=Path, help="the CA of the clients' certificates (PEM)")
    s.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"],
                   help="log level (default info)")  # fmt: skip
    s.add_argument(
        "--log-json", action="store_true", default=None, help="JSON logs even on a terminal"
    )
    r = sub.add_parser("registers", help="print the register map")
    fmt = r.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="a JSON list of tags")
    fmt.add_argument("--markdown", action="store_true", help="the docs/reference/registers.md page")
    fmt.add_argument(
        "--overlay",
        action="store_true",
        help="a map file (JSON) of the tags the tank or map changes, for hmi-client --map",
    )
    r.add_argument("--config", type=Path, help="lab.toml (for a custom map_file)")
    r.add_argument("--map", type=Path, dest="map_file", help="custom register map (TOML or JSON)")
    r.add_argument(
        "--plant", type=Path, metavar="TANK.toml", help="the map as this tank's spans make it"
    )
    f = sub.add_parser("family", help="the family of tanks: its ranges, members, held-out split")
    what = f.add_mutually_exclusive_group(required=True)
    what.add_argument(
        "--describe",
        action="store_true",
        help="the ranges, and the FOPDT models (K, tau, theta) the family spans",
    )
    what.add_argument("--sample", type=int, metavar="N", help="write N training members")
    what.add_argument(
        "--heldout", action="store_true", help="write the held-out split (the paper's rig first)"
    )
    f.add_argument("--seed", type=int, default=0, help="the sampler's seed (default 0)")
    f.add_argument("--out", type=Path, help="directory for the member files (tank-NNN.toml)")
    f.add_argument(
        "--models",
        type=int,
        default=40,
        metavar="N",
        help="--describe: members whose step tests give the FOPDT spans (default 40)",
    )
    f.add_argument("--json", action="store_true", help="--describe as one JSON object")
    return p


def _config(args: argparse.Namespace) -> EmulatorConfig:
    overrides = labconfig.flags(EmulatorConfig, args)
    if args.plant is not None:
        overrides["plant"] = Tank.from_file(args.plant).model_dump()
    return labconfig.load(EmulatorConfig, section="plc", path=args.config, overrides=overrides)


async def _serve(cfg: EmulatorConfig) -> int:
    loop = asyncio.get_running_loop()
    try:
        plc = SoftPlc(cfg)
    except labconfig.ConfigInvalid as exc:  # a TLS file that is not what it should be
        print(f"plc-emulator: error: plc.{exc}", file=sys.stderr)
        return 2
    try:
        await plc.start()
    except (OSError, RuntimeError) as exc:
        print(f"plc-emulator: cannot listen on {cfg.host}:{cfg.port}: {exc}", file=sys.stderr)
        return 1
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, plc.stop)
    try:
        await plc.wait()
    except Exception as exc:  # the scan task died: say so, stop serving
        log.error("scan_failed", error=repr(exc))
        return 1
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        await plc.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = parser()
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:  # argparse has printed the message naming the flag
        return int(exc.code or 0)
    if args.command == "family":
        return family_cli.run(args)
    try:
        cfg = _config(args)  # `registers` has only --config, --map and --plant of them
        regmap = load_map(cfg)
    except (labconfig.ConfigInvalid, MapError, TankInvalid) as exc:
        print(f"plc-emulator: error: {exc}", file=sys.stderr)
        return 2
    if args.command == "registers":
        if args.overlay:
            print(json.dumps(regmap.overlay_on(builtin_map()), indent=2))
        elif args.json:
            print(json.dumps(regmap.as_json(), indent=2))
        else:
            print(render_markdown(regmap), end="")
        return 0
    logs.configure(level=args.log_level, json=args.log_json)
    if cfg.realtime:
        try:
            enter_realtime(cfg.realtime)
        except RealtimeRefused as exc:
            print(f"plc-emulator: error: plc.{exc}", file=sys.stderr)
            return 2
        log.info("realtime", policy="SCHED_FIFO", priority=cfg.realtime)
    return asyncio.run(_serve(cfg))


if __name__ == "__main__":
    sys.exit(main())
