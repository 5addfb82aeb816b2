"""``hmi-client``: the operator station from the command line.

    hmi-client read TAG... [--json]
    hmi-client write TAG=VALUE...           (loop1.kp=, loop1.ki=, loop1.kd= convert to Gain/Reset/Rate)
    hmi-client record --out DIR [--rate-hz 20]
    hmi-client run EXPERIMENT.toml|PRESET [--out DIR]   (operations --hours 8 --seed 0 [--retunes 2])
    hmi-client dashboard [--http-port 8080]
    hmi-client step-test --out DIR | tune simc --tc 20 --model K,tau,theta | tune relay --mode slow
    hmi-client tune best|bo --out DIR [--budget N] [--max-os 8] [--start kp,ki,kd] [--apply]
    hmi-client evaluate [--gains kp,ki,kd] [--condition nominal|valve50|flowkp50] | metrics FILE

Common flags (before or after the command): --host --port --unit --float-format --map FILE
--config lab.toml --timeout --read-only --real-hc900 --tls-cert --tls-key --tls-ca. Exit codes: 0 done, 1 PLC error or a
procedure (step or relay test) that ran but gave no result, 2 bad flag, tag or value (nothing
was sent).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import signal
import sys
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import structlog

from hc900 import FloatFormat, LoopTags, MapError, Tuning
from hmi_client import cli_study
from hmi_client.config import PlcConnection
from hmi_client.errors import HmiError, OutputInUse, PlcError, ProcedureError, TagError
from hmi_client.experiments import (
    PRESETS,
    Experiment,
    ExperimentError,
    ExperimentRunner,
    load_experiment,
    preset,
)
from hmi_client.tags import TagClient, register_map
from labcore import config as labconfig
from labcore import logs

log = structlog.get_logger("hmi_client")
Command = Callable[[argparse.Namespace, PlcConnection], Coroutine[Any, Any, int]]
_COMMANDS: dict[str, Command] = {}
GAIN_PSEUDO = ("kp", "ki", "kd")


def command(name: str) -> Callable[[Command], Command]:
    def register(fn: Command) -> Command:
        _COMMANDS[name] = fn
        return fn

    return register


def config_help(*sections: str) -> str:
    """--config's help, the same words in every command."""
    names = " and ".join(f"[{x}]" for x in sections)
    env = ", ".join(f"TANKLAB_{x.upper()}_*" for x in sections)
    return (
        f"lab.toml; its {names} section{'s' if len(sections) > 1 else ''} (env {env} overrides it)"
    )


def common_flags(*, suppress: bool = False, sections: str = "hmi") -> argparse.ArgumentParser:
    """The connection flags; ``suppress`` for sub-commands, so that a flag given before the
    command is not reset by the sub-command's default; ``sections`` those --config is read for
    (``"hmi agent"`` for the agent)."""
    p = argparse.ArgumentParser(
        add_help=False, argument_default=argparse.SUPPRESS if suppress else None
    )
    g = p.add_argument_group("connection")
    g.add_argument("--config", type=Path, help=config_help(*sections.split()))
    g.add_argument("--host", help="PLC host or IP (default 127.0.0.1)")
    g.add_argument(
        "--port", type=int, help="Modbus/TCP port (default 5020, 802 with TLS; a real HC900: 502)"
    )
    g.add_argument("--unit", type=int, help="Modbus unit id (default 1)")
    g.add_argument(
        "--float-format",
        choices=[f.value for f in FloatFormat],
        help="32-bit word order (default FP_B)",
    )
    g.add_argument("--map", type=Path, dest="map_file", help="custom register map (TOML or JSON)")
    g.add_argument(
        "--timeout", type=float, dest="timeout_s", help="seconds per request (default 2)"
    )
    flag_default = argparse.SUPPRESS if suppress else None
    g.add_argument(
        "--read-only",
        action="store_true",
        default=flag_default,
        help="refuse every write (dry run)",
    )
    g.add_argument(
        "--real-hc900",
        action="store_true",
        default=flag_default,
        help="target is a real HC900: round Rate below 0.1 min to 0, with a warning",
    )
    g.add_argument(
        "--tls-cert", type=Path, help="Modbus/TCP Security: this client's certificate (PEM)"
    )
    g.add_argument("--tls-key", type=Path, help="its private key (PEM)")
    g.add_argument(
        "--tls-ca", type=Path, help="CA of the PLC's certificate (PEM); TLS port default 802"
    )
    g.add_argument(
        "--log-level",
        default=argparse.SUPPRESS if suppress else "warning",
        choices=["debug", "info", "warning", "error"],
        help="log level (default warning)",
    )
    return p


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hmi-client", description="HMI for the two-tank lab's PLC", parents=[common_flags()]
    )
    common = common_flags(suppress=True)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("read", parents=[common], help="read tags")
    r.add_argument("tags", nargs="+", metavar="TAG")
    r.add_argument("--json", action="store_true", help="one JSON object")
    w = sub.add_parser(
        "write", parents=[common], help="write tags: TAG=VALUE ..., or an offline proposal",
        description="Write tags (TAG=VALUE ...), or apply rl-agent offline's proposal "
        "(--from proposal.json): it shows the change and asks before it writes (--yes: it does "
        "not ask). Refused under --read-only.",
    )  # fmt: skip
    w.add_argument("assignments", nargs="*", metavar="TAG=VALUE")
    w.add_argument("--from", type=Path, dest="from_file", metavar="PROPOSAL.json",
                   help="apply the level loop gains of an offline proposal")  # fmt: skip
    w.add_argument("--yes", action="store_true", help="--from: write without asking")
    rec = sub.add_parser("record", parents=[common], help="record process data until Ctrl-C")
    rec.add_argument("--out", type=Path, required=True, help="data directory")
    rec.add_argument(
        "--rate-hz", type=_positive, help="poll rate (default: twice the PLC's sample rate)"
    )
    rec.add_argument("--seconds", type=_positive, help="stop after this many wall seconds")
    run = sub.add_parser("run", parents=[common], help="run an experiment file or a preset")
    run.add_argument("experiment", help="EXPERIMENT.toml, or a preset: " + ", ".join(PRESETS))
    run.add_argument("--out", type=Path, required=True, help="data directory")
    run.add_argument("--cycles", type=int, help="preset: passes over its setpoints")
    run.add_argument(
        "--episodes", type=int, help="train presets: exactly this many episodes (not --cycles)"
    )
    run.add_argument("--hold-s", type=_positive, help="preset: plant seconds per episode")
    run.add_argument("--hours", type=_positive, help="operations: plant hours to run (default 8)")
    run.add_argument("--seed", type=int, help="operations: seed of its moves (default 0)")
    run.add_argument(
        "--retunes", type=int, help="operations: retunes by hand within the run (default 0)"
    )
    run.add_argument(
        "--disturbances", type=int,
        help="operations: valve disturbances within the run (default one per 3 plant hours)",
    )  # fmt: skip
    run.add_argument(
        "--band", type=pair, metavar="LO,HI",
        help="operations: the operator's setpoint band, PV units (default 55,65)",
    )  # fmt: skip
    run.add_argument(
        "--gains", type=gains_arg, metavar="KP,KI,KD",
        help="level loop gains to start with (kp %%/%%, ki 1/s, kd s)",
    )  # fmt: skip
    run.add_argument(
        "--wait-for-gains",
        action="store_true",
        help="wait for the agent after each training episode",
    )
    run.add_argument(
        "--no-lockstep", action="store_true", help="follow the plant instead of stepping it"
    )
    run.add_argument(
        "--resume",
        action="store_true",
        help="continue the schedule from OUT/events.jsonl (a restarted HMI; a fresh OUT starts)",
    )
    run.add_argument("--json", action="store_true", help="print the summary as JSON")
    cli_study.add_parsers(sub, common)
    dash = sub.add_parser(
        "dashboard",
        parents=[common],
        help="serve the live web HMI",
        description="Serve the live web HMI. It prints the URL to open, with a token that "
        "writes need (a random one per run unless [dashboard] token or "
        "TANKLAB_DASHBOARD_TOKEN sets it). --read-only refuses every write.",
    )
    dash.add_argument("--http-host", help="address for the web page (default 127.0.0.1)")
    dash.add_argument("--http-port", type=int, help="port for the web page (default 8080; 0 = any)")
    dash.add_argument("--poll-hz", type=_positive, help="PLC poll rate (default 5)")
    dash.add_argument(
        "--audit-log",
        type=Path,
        help="JSON lines of every write request (default ./dashboard-audit.jsonl)",
    )
    dash.add_argument(
        "--private-reads",
        action="store_true",
        default=None,
        help="reads need the token on loopback too (a machine other users log in to)",
    )
    dash.add_argument(
        "--allow-origin", action="append", dest="allowed_origins", metavar="ORIGIN",
        help="another origin that may write, e.g. a proxy's https://hmi.plant (repeatable)",
    )  # fmt: skip
    return p


def pair(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not LO,HI") from None
    return lo, hi


def gains_arg(text: str) -> Tuning:
    try:
        kp, ki, kd = (float(x) for x in text.split(","))
        return Tuning(kp=kp, ki=ki, kd=kd)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} is not KP,KI,KD with kp > 0, ki and kd >= 0") from exc


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value > 0:
        raise argparse.ArgumentTypeError("must be > 0")
    return value


def stop_on_signals(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)


@command("record")
async def _record(args: argparse.Namespace, conn: PlcConnection) -> int:
    from hmi_client.recorder import Recorder

    stop = asyncio.Event()
    stop_on_signals(stop)
    if args.seconds:
        asyncio.get_running_loop().call_later(args.seconds, stop.set)
    rec = Recorder(TagClient(conn), args.out, rate_hz=args.rate_hz)
    print(f"recording to {rec.path} (Ctrl-C stops)", file=sys.stderr)
    stats = await rec.run(stop)
    print(
        f"{stats.rows} rows, {stats.missed} samples missed, {stats.reconnects} reconnects: {rec.path}",
        file=sys.stderr,
    )
    return 0


def connection(args: argparse.Namespace) -> PlcConnection:
    overrides = labconfig.flags(PlcConnection, args)
    return labconfig.load(PlcConnection, section="hmi", path=args.config, overrides=overrides)


@command("read")
async def _read(args: argparse.Namespace, conn: PlcConnection) -> int:
    plc = TagClient(conn)
    for name in args.tags:
        plc.tag(name)  # unknown names fail before anything is sent
    async with plc:
        values = await plc.read(*args.tags)
    if args.json:
        print(json.dumps(values))
    else:
        width = max(len(n) for n in values)
        for name, value in values.items():
            tag = plc.tag(name)
            print(f"{name:<{width}}  {value:>12.6g} {tag.unit}".rstrip())
    return 0


def parse_assignments(items: list[str]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, eq, text = item.partition("=")
        if not eq or not name:
            raise TagError(f"{item!r} is not TAG=VALUE")
        try:
            out[name.strip()] = float(text)
        except ValueError:
            raise TagError(f"{name}: {text!r} is not a number") from None
    return out


async def resolve_gain_pseudo_tags(plc: TagClient, values: dict[str, float]) -> dict[str, float]:
    """Turn loopN.kp/ki/kd into loopN.gain/reset/rate (missing ones taken from the PLC)."""
    out = dict(values)
    for loop in sorted({k.split(".")[0] for k in values if k.split(".")[-1] in GAIN_PSEUDO}):
        given = {g: out.pop(f"{loop}.{g}") for g in GAIN_PSEUDO if f"{loop}.{g}" in out}
        for g, v in given.items():
            if v < 0 or (g == "kp" and v <= 0):
                raise TagError(f"{loop}.{g}: {v:g} must be {'> 0' if g == 'kp' else '>= 0'}")
        tags = LoopTags.named(loop)
        cur = await plc.read_tuning(loop=tags.n)
        gains = cur.replace(**given)
        out.update(tags.tuning_values(plc.tuning_for(gains)))
    return out


@command("write")
async def _write(args: argparse.Namespace, conn: PlcConnection) -> int:
    if args.from_file is not None:
        if args.assignments:
            raise TagError("--from and TAG=VALUE: give one of them")
        return await _write_proposal(args, conn)
    if not args.assignments:
        raise TagError("nothing to write: give TAG=VALUE ... or --from proposal.json")
    values = parse_assignments(args.assignments)
    plc = TagClient(conn)
    plain = {k: v for k, v in values.items() if k.split(".")[-1] not in GAIN_PSEUDO}
    plc.check_write(plain)  # refuse bad names and values before anything is sent
    for name in values:
        loop, _, field = name.rpartition(".")
        if field in GAIN_PSEUDO:
            plc.tag(LoopTags.named(loop).gain)
    async with plc:
        resolved = await resolve_gain_pseudo_tags(plc, values)
        plc.check_write(resolved)
        await plc.write(resolved)
    for name, value in resolved.items():
        print(f"{name} = {value:.6g}")
    return 0


async def _write_proposal(args: argparse.Namespace, conn: PlcConnection) -> int:
    """Apply an offline proposal's gains to loop 1, after showing the change and asking."""
    from hmi_client import proposal

    if conn.read_only:
        raise TagError("--read-only: a proposal is not written")
    try:
        doc = proposal.read(args.from_file)
    except proposal.ProposalFileError as exc:
        raise TagError(str(exc)) from None
    new = proposal.proposed_gains(doc)
    if new is None:
        raise TagError(f"{args.from_file} holds no proposal: {doc.get('reason')}")
    hand = proposal.edited(doc)
    broken = proposal.violations(doc)
    if broken:
        how = "edited since rl-agent offline wrote it, and " if hand else ""
        raise TagError(f"{args.from_file}: {how}refused: " + "; ".join(broken))
    plc = TagClient(conn)
    tags = LoopTags.named("loop1")
    async with plc:
        now = await plc.read_tuning(loop=tags.n)
        values, hc = plc.tuning_values(new, loop=tags.n)
        if not isinstance(doc["proposed"].get("ktau"), (int, float)):
            values.pop(tags["ktau"], None)  # the data had none: the loop's stays
        plc.check_write(values)
        made = doc.get("in_force", {})
        print(f"loop1 tuning, from {args.from_file} ({doc.get('method')}, {doc.get('created')}):")
        if hand:
            print("  note: the file was changed after rl-agent offline wrote it (its digest is "
                  "not its content's); its tuning is within the rules it carries")  # fmt: skip
        for k in ("kp", "ki", "kd"):
            print(f"  {k}: {getattr(now, k):10.5g} -> {getattr(new, k):10.5g}")
        change = doc.get("predicted_change_pct") or {}
        if change:
            what = ("robust merit (nominal, valve at 50 %, flow Gain halved)"
                    if doc.get("objective") == "robust" else "evaluation's IAE")  # fmt: skip
            print(f"  predicted change in the {what} {change['nominal']:+.1f} % "
                  f"(bootstrap {change['p10']:+.1f} .. {change['p90']:+.1f} %), Ms "
                  f"{doc['proposed'].get('ms', float('nan')):.2f} on the identified model")  # fmt: skip
        differs = [k for k in ("kp", "ki", "kd") if k in made and not math.isclose(
            getattr(now, k), float(made[k]), rel_tol=0.01, abs_tol=1e-6)]  # fmt: skip
        if differs:
            print(f"  note: the tuning in force is not the one the proposal was made for "
                  f"({', '.join(f'{k} {float(made[k]):.5g}' for k in differs)} then)")  # fmt: skip
        if not args.yes:
            if not sys.stdin.isatty():
                raise TagError("no confirmation (standard input is not a terminal): give --yes")
            answer = await asyncio.to_thread(input, "write these gains to loop1? [y/N] ")
            answer = answer.strip().lower()
            if answer not in ("y", "yes"):
                print("not written")
                return 1
        await plc.write(values)
    print(f"written: kp {new.kp:.5g}, ki {new.ki:.5g}, kd {new.kd:.5g} "
          f"(Gain {hc.gain:.5g}, Reset {hc.reset:.5g}, Rate {hc.rate:.5g})")  # fmt: skip
    return 0


def experiment_from_args(args: argparse.Namespace) -> Experiment:
    path = Path(args.experiment)
    if path.suffix == ".toml" or path.exists():
        exp = load_experiment(path)
    else:
        kw: dict[str, Any] = {}
        if args.cycles is not None and args.episodes is not None:
            raise ExperimentError("--cycles and --episodes: give one of them")
        if args.cycles is not None:
            kw["cycles"] = args.cycles
        if args.episodes is not None:
            kw["episodes"] = args.episodes
        if args.hold_s is not None:
            kw["hold_s"] = args.hold_s
        for name in ("hours", "seed", "retunes", "band", "disturbances"):
            if getattr(args, name) is not None:
                kw[name] = getattr(args, name)
        try:
            exp = preset(args.experiment, **kw)
        except TypeError as exc:
            raise ExperimentError(f"preset {args.experiment}: {exc}") from None
    updates: dict[str, Any] = {}
    if args.wait_for_gains:
        updates["wait_for_gains"] = True
    if args.no_lockstep:
        updates["lockstep"] = False
    if args.gains is not None:
        updates["gains"] = args.gains
    return exp.model_copy(update=updates)


@command("run")
async def _run(args: argparse.Namespace, conn: PlcConnection) -> int:
    from hmi_client.progress import ProgressDisplay

    exp = experiment_from_args(args)
    stop = asyncio.Event()
    stop_on_signals(stop)
    with ProgressDisplay(exp.name, enabled=not args.json) as show:
        runner = ExperimentRunner(
            TagClient(conn), exp, args.out, on_progress=show.update, resume=args.resume
        )
        summary = await runner.run(stop)
    result = {
        "experiment": summary.experiment, "data_file": str(summary.data_file), "lockstep": summary.lockstep,
        "episodes": len(summary.episodes), "fallbacks": summary.fallbacks, "wall_s": round(summary.wall_s, 3),
        "per_episode": [{"episode": e.episode, "setpoint": e.setpoint, "output": e.output, "iae": e.iae,
                         "fallback": e.fallback} for e in summary.episodes],
    }  # fmt: skip
    if args.json:
        print(json.dumps(result))
    else:
        print(
            f"{exp.name}: {len(summary.episodes)} episodes, {summary.fallbacks} fallbacks, "
            f"{summary.wall_s:.1f} s; data in {summary.data_file}"
        )
    return 0 if runner.resumed_done + len(summary.episodes) == runner.total else 1


_COMMANDS.update(
    {
        "step-test": cli_study.step_test,
        "tune": cli_study.tune,
        "evaluate": cli_study.run_evaluate,
        "test": cli_study.test,
        "metrics": cli_study.metrics,
    }
)


@command("dashboard")
async def _dashboard(args: argparse.Namespace, conn: PlcConnection) -> int:
    from hmi_client.config import DashboardConfig
    from hmi_client.dashboard.server import Dashboard

    cfg = labconfig.load(
        DashboardConfig,
        section="dashboard",
        path=args.config,
        overrides=labconfig.flags(DashboardConfig, args),
    )
    stop = asyncio.Event()
    stop_on_signals(stop)
    async with Dashboard(
        TagClient(conn),
        host=cfg.http_host,
        port=cfg.http_port,
        poll_hz=cfg.poll_hz,
        token=cfg.token,
        audit_log=cfg.audit_log,
        allowed_origins=cfg.allowed_origins,
        private_reads=cfg.private_reads,
    ) as d:
        mode = "read-only" if d.access.read_only else "writes need the token"
        print(
            f"dashboard: open {d.url}\n  (PLC {conn.host}:{conn.port}; {mode}; "
            f"audit log {cfg.audit_log}; Ctrl-C stops)",
            file=sys.stderr,
            flush=True,
        )
        await stop.wait()
    return 0


def main(argv: list[str] | None = None) -> int:
    p = parser()
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    logs.configure(level=args.log_level)
    try:
        conn = connection(args)
        if conn.map_file is not None:
            register_map(conn)  # a bad site map is refused before anything runs
    except (labconfig.ConfigInvalid, MapError) as exc:
        print(f"hmi-client: error: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_COMMANDS[args.command](args, conn))
    except (ExperimentError, labconfig.ConfigInvalid) as exc:
        print(f"hmi-client: error: {exc}", file=sys.stderr)
        return 2
    except (TagError, OutputInUse) as exc:
        print(f"hmi-client: error: {exc} (nothing was sent)", file=sys.stderr)
        return 2
    except PlcError as exc:
        print(f"hmi-client: PLC error: {exc}", file=sys.stderr)
        return 1
    except ProcedureError as exc:  # it ran on the plant: something was sent
        print(f"hmi-client: error: {exc}", file=sys.stderr)
        return 1
    except HmiError as exc:
        print(f"hmi-client: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
