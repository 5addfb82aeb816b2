"""``rl-agent train``: tune the level loop's PID with TD3 from the HMI's process data.

    rl-agent train --host 127.0.0.1 --port 5020 --data DIR [--episodes 15] [--init-kp 4.0]
                   [--reward abs_du2] [--constrained] [--resume] [--seed 0]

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

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from hmi_client import cli as hmi_cli
from hmi_client.analysis.model_file import read_models
from hmi_client.config import PlcConnection
from hmi_client.errors import OutputInUse, PlcError
from hmi_client.tags import TagClient
from labcore import config as labconfig
from labcore import logs
from rl_agent.config import AgentConfig, PlantModel
from rl_agent.history import EpisodeLog
from rl_agent.rewards import COSTS, DU2_WEIGHT, PAPER_DU2_WEIGHT
from rl_agent.trainer import Trainer, summary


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
    t.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    t.add_argument("--seed", type=int, help=f"seed of the agent (default {d.seed})")
    t.add_argument("--json", action="store_true", help="print the summary as JSON")
    return p


def load_model(path: Path) -> PlantModel:
    """The stability check's model from ``hmi-client step-test``'s model.json: its second-lag
    model if it has one, else its FOPDT model (ConfigInvalid naming the file if neither).
    A bad value (say tau <= 0) is refused as the configuration's would be."""
    try:
        fopdt, sopdt = read_models(path)
        if sopdt is not None:
            return PlantModel(k=sopdt.k, tau_s=sopdt.tau, tau2_s=sopdt.tau2, theta_s=sopdt.theta)
        return PlantModel(k=fopdt.k, tau_s=fopdt.tau, tau2_s=0.0, theta_s=fopdt.theta)
    except ValueError as exc:  # ModelFileError, or the model's own validation
        raise labconfig.ConfigInvalid(f"--model {path}", str(exc)) from exc


def main(argv: list[str] | None = None) -> int:
    p = parser()
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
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
