"""A training session through the lab, in one call: the HMI's training schedule (waiting for
gains after each episode) and the trainer, side by side, each talking to the PLC over Modbus.

Used by ``tanklab`` and by the end-to-end tests and benchmarks; a deployment runs the two as
separate processes (``hmi-client run train --wait-for-gains`` and ``rl-agent train``).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Sequence
from pathlib import Path

from hc900 import Tuning
from hmi_client.config import PlcConnection
from hmi_client.experiments import Experiment, ExperimentRunner, preset
from hmi_client.tags import TagClient
from rl_agent.config import AgentConfig
from rl_agent.history import EpisodeLog
from rl_agent.meta import ContextTuner
from rl_agent.trainer import Trainer, TrainState


def training_schedule(
    episodes: int,
    *,
    constrained: bool = False,
    hold_s: float = 240.0,
    setpoints: Sequence[float] | None = None,
    safe_gains: Tuning | None = None,
) -> Experiment:
    """The paper's schedule, exactly ``episodes`` episodes long, waiting for gains after each
    (the same as ``hmi-client run train --episodes N --wait-for-gains``); ``setpoints`` for
    its steps: another tank's equivalents of 65 <-> 60 cm (``Tank.training_setpoints``), or the
    constrained one's (the paper's RL-9: 65, 60); ``safe_gains`` for the supervisor's fallback
    (written to the PLC's safe-gain registers first; default: the PLC's own)."""
    return preset(
        "train-constrained" if constrained else "train",
        episodes=episodes,
        hold_s=hold_s,
        wait_for_gains=True,
        gains_timeout_s=600.0,
        **({"setpoints": list(setpoints)} if setpoints is not None else {}),
        **({"safe_gains": safe_gains} if safe_gains is not None else {}),
    )


async def train_in_lab(
    conn: PlcConnection,
    cfg: AgentConfig,
    data_dir: Path,
    *,
    episodes: int,
    hold_s: float = 240.0,
    on_episode: Callable[[EpisodeLog], None] | None = None,
    release: bool = True,
    setpoints: Sequence[float] | None = None,
    tuner: ContextTuner | None = None,
    safe_gains: Tuning | None = None,
) -> TrainState:
    trainer = Trainer(
        cfg, TagClient(conn), data_dir, episodes=episodes, on_episode=on_episode, tuner=tuner
    )
    exp = training_schedule(
        episodes, constrained=cfg.constrained, hold_s=hold_s, setpoints=setpoints,
        safe_gains=safe_gains,
    )  # fmt: skip
    exp = exp.model_copy(update={"release": release})
    stop = asyncio.Event()
    # no start-up order: the schedule's handshake (hmi_client.episodes) waits for the agent
    train = asyncio.create_task(trainer.run())
    hmi = asyncio.create_task(ExperimentRunner(TagClient(conn), exp, data_dir).run(stop))
    try:
        await asyncio.wait({train, hmi}, return_when=asyncio.FIRST_COMPLETED)
        if hmi.done() and not train.done():
            hmi.result()  # the schedule failed (no agent, a PLC error): raise why
            raise RuntimeError(f"the schedule ended before the agent's {episodes} episodes")
        return await train
    finally:
        stop.set()  # the schedule may have an episode left over: stop it cleanly
        if not train.done():
            train.cancel()
        with contextlib.suppress(Exception, asyncio.CancelledError):
            await asyncio.wait_for(hmi, timeout=30)
        with contextlib.suppress(Exception, asyncio.CancelledError):
            await train
