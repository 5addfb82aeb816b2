"""``rl-agent train``: tune the level loop's PID with TD3 from the HMI's process data.

    rl-agent train --host 127.0.0.1 --port 5020 --data DIR [--episodes 15] [--init-kp 4.0]
                   [--reward abs_du2] [--constrained] [--resume] [--seed 0] [--pretrained [FILE]]
    rl-agent pretrain --out FILE [--workers 2] [--address ADDR] [--family FILE] [--resume]
    rl-agent offline --data DIR|FILE.csv --out proposal.json [--method model|context|simc]
                     [--objective robust|nominal]

It writes its starting gains, then for every training episode the HMI finishes it learns
from the episode's data, writes the new gains and acknowledges the episode (start the HMI
with ``hmi-client run train --wait-for-gains`` so that it waits for them). Exit codes: 0 done,
1 PLC error, 2 bad flag or configuration.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import sys
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from pydantic import ValidationError
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from hmi_client import cli as hmi_cli
from hmi_client import historian, proposal
from hmi_client.analysis.model_file import read_models
from hmi_client.config import PlcConnection
from hmi_client.errors import OutputInUse, PlcError
from hmi_client.tags import TagClient
from labcore import cluster, logs
from labcore import config as labconfig
from loopmath.model import LoopModel
from rl_agent import meta, offline
from rl_agent.config import AgentConfig
from rl_agent.history import EpisodeLog
from rl_agent.pretrain import PretrainConfig, Pretraining
from rl_agent.rewards import COSTS, DU2_WEIGHT, PAPER_DU2_WEIGHT
from rl_agent.trainer import Trainer, outside_family, summary
from twotank import family


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rl-agent", description="TD3 with the PID as actor, through the lab"
    )
    sub = p.add_subparsers(dest="command", required=True)
    # The PLC connection flags are the HMI's own: the agent reaches the PLC through its tag client.
    t = sub.add_parser(
        "train",
        parents=[hmi_cli.common_flags(sections="hmi agent")],
        help="train from process data, writing gains to the PLC",
    )
    d = AgentConfig()  # the defaults the help states are the configuration's own
    t.add_argument("--data", type=Path, required=True, help="the HMI's data directory")
    t.add_argument("--checkpoint", type=Path, help="checkpoint directory (default DATA/agent)")
    t.add_argument(
        "--episodes", type=int, default=15, help="training episodes to learn from (default 15)"
    )
    t.add_argument(
        "--init-kp",
        type=float,
        help=f"initial kp (default {d.init_kp:g}; ki = kp/60, kd = 0.01 kp)",
    )
    t.add_argument(
        "--reward", choices=sorted(COSTS), help=f"cost (default {d.reward}: |e| + w du^2)"
    )
    t.add_argument(
        "--du2-weight",
        type=float,
        help=f"the move penalty's weight w, du in %% (default {DU2_WEIGHT}; the paper's {PAPER_DU2_WEIGHT})",
    )
    t.add_argument(
        "--constrained",
        action="store_true",
        default=None,
        help="inverting gradients at the output limits",
    )
    t.add_argument(
        "--updates",
        type=int,
        dest="updates_per_episode",
        help=f"TD3 updates per episode (default {d.updates_per_episode})",
    )
    t.add_argument(
        "--model",
        type=Path,
        dest="model_json",  # not agent.model's flag: a file, read below
        help="the stability check's model: a model.json from hmi-client step-test (its second-lag "
        "model; K, tau, theta without one) instead of the configuration's [agent.model]",
    )
    t.add_argument(
        "--pretrained",
        nargs="?",
        const="shipped",
        metavar="FILE",
        help="start from a pretrained context tuner (rl-agent pretrain's file; without FILE, the "
        "one that ships with tanklab): it proposes the first pretrained_episodes' gains, then "
        "TD3 goes on",
    )
    t.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    t.add_argument("--seed", type=int, help=f"seed of the agent (default {d.seed})")
    t.add_argument("--json", action="store_true", help="print the summary as JSON")
    pc = PretrainConfig()
    pt = sub.add_parser(
        "pretrain",
        help="pretrain the context tuner over the family of tanks (on Ray)",
        description="Pretrain the context tuner over simulated tanks of the family, against "
        "each training tank's best PID (the oracle), on a local Ray or a cluster.",
    )
    pt.add_argument("--out", type=Path, required=True, help="the model file to write")
    pt.add_argument(
        "--workers", type=int, default=2,
        help="CPUs of the local Ray (default 2; 0: in this process, without Ray)",
    )  # fmt: skip
    pt.add_argument("--address", help="a Ray cluster's address (ray start --head prints it)")
    pt.add_argument(
        "--family", type=Path,
        help="another family: a TOML file with a [family] table of field = [lo, hi]",
    )  # fmt: skip
    pt.add_argument("--resume", action="store_true", help="continue OUT.work after a stop")
    for name, field in PretrainConfig.model_fields.items():
        kind = int if field.annotation is int else float if field.annotation is float else None
        desc = (field.description or "").replace("%", "%%")  # argparse formats its help
        if kind is not None:
            pt.add_argument(
                f"--{name.replace('_', '-')}", type=kind, dest=f"pre_{name}", metavar="N",
                help=f"{desc} (default {getattr(pc, name)})",
            )  # fmt: skip
        elif get_origin(field.annotation) is Literal:
            pt.add_argument(
                f"--{name.replace('_', '-')}", choices=get_args(field.annotation),
                dest=f"pre_{name}", help=f"{desc} (default {getattr(pc, name)})",
            )  # fmt: skip
    pt.add_argument("--log-level", default="warning", help="log level (default warning)")
    add_offline_parser(sub)
    return p


def add_offline_parser(sub: Any) -> None:
    o = sub.add_parser(
        "offline",
        help="propose gains from recorded plant data alone (writes nothing to any PLC)",
        description="Propose kp, ki, kd from a plant's history: the HMI's recording (a "
        "directory), a historian's CSV export (a file, with --columns and --sample-s) or a "
        "Minari dataset (--minari). It identifies the loop's model from the same data, checks "
        "the proposal against the bounds and the Ms limit, and writes proposal.json; "
        "hmi-client write --from proposal.json applies it. Exit codes: 0 a proposal, 1 none "
        "(the reason is in the file), 2 data refused or a bad flag (nothing written).",
    )
    src = o.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="an HMI data directory, or a historian's CSV file")
    src.add_argument("--minari", metavar="NAME", help="a Minari dataset (tanklab dataset export)")
    o.add_argument("--out", type=Path, required=True, help="the proposal to write (JSON)")
    o.add_argument("--method", choices=offline.METHODS, default="model",
                   help="model: the identified model's optimum (default); context: the "
                        "pretrained agent reading the history; simc: SIMC on the model")  # fmt: skip
    o.add_argument("--objective", choices=offline.OBJECTIVES, default="robust",
                   help="robust: the mean IAE over nominal, valve at 50 %% and flow Gain halved, "
                        "with the overshoot limits and a load step no worse than SIMC's, on the "
                        "identified model and its bootstrap (default); nominal: the nominal "
                        "evaluation's IAE alone")  # fmt: skip
    o.add_argument("--columns", help="CSV: KEY=COLUMN,... for time, pv, sp, out (required), "
                                     "mode, and kp,ki,kd or gain,reset,rate")  # fmt: skip
    o.add_argument("--sample-s", type=float, help="CSV: the sample time its rows were taken at, s")
    o.add_argument("--time-unit", default="iso", choices=("iso", "s", "ms", "min"),
                   help="CSV: how the time column reads (default iso: ISO 8601)")  # fmt: skip
    o.add_argument("--pv-range", type=hmi_cli.pair, metavar="LO,HI",
                   help="the PV's range, its units (default: as the HMI logged it; CSV 0,100)")  # fmt: skip
    o.add_argument("--out-range", type=hmi_cli.pair, metavar="LO,HI", default=(0.0, 100.0),
                   help="CSV: the output column's range (default 0,100: %%)")  # fmt: skip
    o.add_argument("--in-force", type=hmi_cli.gains_arg, metavar="KP,KI,KD",
                   help="the tuning in force, where the data carry no gains")  # fmt: skip
    o.add_argument("--pretrained", default="shipped", metavar="FILE",
                   help="--method context: the pretrained model (default: the shipped one)")  # fmt: skip
    o.add_argument("--bootstrap", type=int, default=offline.BOOTSTRAP,
                   help=f"bootstrap refits of the model (default {offline.BOOTSTRAP})")  # fmt: skip
    o.add_argument("--seed", type=int, default=0, help="seed of the bootstrap (default 0)")
    o.add_argument("--json", action="store_true", help="print the proposal document")


def load_model(path: Path) -> LoopModel:
    """The stability check's model from ``hmi-client step-test``'s model.json: its second-lag
    model if it has one, else its FOPDT model (ConfigInvalid naming the file if neither).
    A bad value (say tau <= 0) is refused as the configuration's would be."""
    try:
        fopdt, sopdt = read_models(path)
        return (fopdt if sopdt is None else sopdt).model
    except ValueError as exc:  # ModelFileError, or the model's own validation
        raise labconfig.ConfigInvalid(f"--model {path}", str(exc)) from exc


def main(argv: list[str] | None = None) -> int:
    p = parser()
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.command == "pretrain":
        return _pretrain(args)
    if args.command == "offline":
        return _offline(args)
    if args.episodes < 1:
        print("rl-agent: error: --episodes must be >= 1", file=sys.stderr)
        return 2
    logs.configure(level=args.log_level)
    try:
        conn = hmi_cli.connection(args)
        agent_over = labconfig.flags(AgentConfig, args)
        cfg = labconfig.load(AgentConfig, section="agent", path=args.config, overrides=agent_over)
        if args.model_json is not None:
            cfg = cfg.model_copy(update={"model": load_model(args.model_json)})
    except labconfig.ConfigInvalid as exc:
        print(f"rl-agent: error: {exc}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_train(args, conn, cfg))
    except labconfig.ConfigInvalid as exc:  # a TLS file that does not load
        print(f"rl-agent: error: hmi.{exc}", file=sys.stderr)
        return 2


def _pretrain(args: argparse.Namespace) -> int:
    logs.configure(level=args.log_level)
    given = {k[4:]: v for k, v in vars(args).items() if k.startswith("pre_") and v is not None}
    try:
        cfg = PretrainConfig(**given)
    except ValidationError as exc:
        err = exc.errors()[0]
        name = str(err["loc"][0]).replace("_", "-")
        print(f"rl-agent: error: --{name}: {err['msg']}", file=sys.stderr)
        return 2
    if args.workers < 0:
        print("rl-agent: error: --workers must be >= 0", file=sys.stderr)
        return 2
    try:
        ranges = family.load_ranges(args.family) if args.family else family.RANGES
        job = Pretraining(
            cfg, args.out, ranges=ranges, family_file=str(args.family) if args.family else None,
            workers=args.workers, address=args.address, resume=args.resume,
            say=lambda s: print(s, file=sys.stderr, flush=True),
        )  # fmt: skip
    except (ValueError, FileExistsError) as exc:
        print(f"rl-agent: error: {exc}", file=sys.stderr)
        return 2
    try:
        card = job.run()
    except cluster.ClusterError as exc:
        print(f"rl-agent: error: {exc}", file=sys.stderr)
        return 2
    h = card["heldout"]
    print(
        f"wrote {args.out} and {args.out.with_suffix('.md')}: held-out (in process) median "
        f"{h['median1']:.3f} / {h['median3']:.3f} / {h['median10']:.3f} x best after 1 / 3 / 10 "
        f"episodes, worst {h['worst1']:.3f} / {h['worst3']:.3f} / {h['worst10']:.3f}; "
        f"wall s {card['wall_s']}"
    )
    return 0


def read_history(args: argparse.Namespace) -> historian.History:
    """The history ``rl-agent offline`` was pointed at (HistoryError naming what is wrong)."""
    if args.minari is not None:
        from rl_agent import dataset

        return dataset.load_history(args.minari)
    path: Path = args.data
    if path.is_dir():
        return historian.read_recorded(path, span=args.pv_range)
    if not path.exists():
        raise historian.HistoryError(f"--data {path}: no such file or directory")
    if args.columns is None or args.sample_s is None:
        raise historian.HistoryError(
            f"--data {path}: a CSV export needs --columns (time=...,pv=...,sp=...,out=...) and "
            "--sample-s"
        )
    return historian.read_export(
        path, historian.parse_columns(args.columns), sample_s=args.sample_s,
        span=args.pv_range or (0.0, 100.0), time_unit=args.time_unit, out_span=args.out_range,
    )  # fmt: skip


def _offline(args: argparse.Namespace) -> int:
    logs.configure(level="warning")
    if args.bootstrap < 0 or args.bootstrap > 100:
        print("rl-agent: error: --bootstrap must be 0 .. 100", file=sys.stderr)
        return 2
    tuner = None if args.pretrained == "shipped" else Path(args.pretrained)
    try:
        if args.method == "context":
            load_tuner(args.pretrained)  # a bad model file is refused before the data are read
        h = read_history(args)
        g = args.in_force
        doc = offline.propose(
            h, method=args.method, bootstrap=args.bootstrap, seed=args.seed, tuner_path=tuner,
            in_force=g, objective=args.objective,
        )  # fmt: skip
    except historian.HistoryRefused as exc:
        print("rl-agent: the data were refused:\n" + "\n".join(f"  - {r}" for r in exc.reasons),
              file=sys.stderr)  # fmt: skip
        return 2
    except (historian.HistoryError, offline.ProposalError, labconfig.ConfigInvalid) as exc:
        print(f"rl-agent: error: {exc}", file=sys.stderr)
        return 2
    proposal.write(doc, args.out)
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(offline.describe(doc))
        print(f"wrote {args.out}")
    return 0 if doc["proposed"] is not None else 1


def load_tuner(spec: str) -> tuple[meta.ContextTuner, dict[str, Any]]:
    """The tuner ``--pretrained`` names (``shipped``: the package's); ConfigInvalid if unusable."""
    try:
        return meta.load(None if spec == "shipped" else Path(spec))
    except meta.ModelFileError as exc:
        raise labconfig.ConfigInvalid("--pretrained", str(exc)) from exc


async def _train(args: argparse.Namespace, conn: PlcConnection, cfg: AgentConfig) -> int:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    progress = Progress(
        TextColumn("[bold]TD3"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[detail]}"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=args.json or not sys.stderr.isatty(),
    )
    task = progress.add_task("train", total=args.episodes, detail="waiting for the first episode")
    tuner = None
    if args.pretrained is not None:
        try:
            tuner, card = load_tuner(args.pretrained)
        except labconfig.ConfigInvalid as exc:
            print(f"rl-agent: error: {exc}", file=sys.stderr)  # before anything is written
            return 2
        far = outside_family(cfg.model, card)
        if far:
            print("rl-agent: warning: this loop's step-test model lies outside the family the "
                  f"tuner was pretrained on: {'; '.join(far)}", file=sys.stderr)  # fmt: skip

    def show(e: EpisodeLog) -> None:
        progress.update(
            task,
            advance=1,
            detail=f"episode {e.episode}: kp {e.kp:.3f} ki {e.ki:.4f} kd {e.kd:.3f} "
            f"return {e.ret:.0f} training IAE {e.iae:.0f} cm*s",
        )

    try:
        trainer = Trainer(
            cfg,
            TagClient(conn),
            args.data,
            checkpoint_dir=args.checkpoint,
            episodes=args.episodes,
            resume=args.resume,
            on_episode=show,
            tuner=tuner,
        )
    except OutputInUse as exc:
        print(f"rl-agent: error: {exc}", file=sys.stderr)
        return 2
    try:
        with progress:
            state = await trainer.run(stop)
    except PlcError as exc:
        print(f"rl-agent: PLC error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary(state)))
    elif state.history:
        h = state.history[-1]
        print(
            f"{state.episodes_done} episodes; gains now kp {h.kp:.4f}, ki {h.ki:.5f} 1/s, kd {h.kd:.4f} s, "
            f"ktau {h.ktau:.3f}; history in {trainer.ckpt_dir / 'gains.csv'}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
