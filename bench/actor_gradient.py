"""Benchmark: what the actor's gradient is made of, episode by episode, in one training run.

The actor step ascends the mean over states of Q1(s, mu(s)). The law is linear in its gains, so
each gain's share of that gradient is the mean over states of dQ1/du times the gain's feature
(kp: de, ki: dt*e, kd: -d2yf). This splits each share into the setpoint kicks (the samples
whose |de| is over ``--kick-pct`` % of the PV span: the first of each step) and the rest of the
response, and prints them after each episode's updates, with the gains, from the checkpoint
the trainer writes (the networks as the next episode's actor step sees them), over every state
in replay (what ``actor_states = "replay"`` ascends). Each share is per relative change of its
gain (gain * dJ/dgain), so the three compare.

One run, through the same path as ``bench.agent`` (a held soft-PLC at max speed, its seeded
default noise, the HMI's schedule and the trainer over Modbus/TCP). The run is the one
bench.agent makes for that seed and start: the checkpoint is only read.

Usage: python -m bench.actor_gradient [--seed 0] [--init-kp 2] [--episodes 15] [--kick-pct 1]
       [--set FIELD=VALUE ...]
"""

from __future__ import annotations

import argparse
import asyncio
import random
import sys
import tempfile
from pathlib import Path
from typing import NamedTuple

import torch

from bench.agent import parse_value, plc_args
from bench.common import free_port, process, wait_port
from hmi_client.config import PlcConnection
from hmi_client.tags import TagClient
from labcore import logs
from rl_agent.config import AgentConfig
from rl_agent.history import EpisodeLog
from rl_agent.session import train_in_lab
from rl_agent.trainer import Trainer

GAINS = ("kp", "ki", "kd")
FEATURE = {"kp": 0, "ki": 1, "kd": 2}  # the column of hc900.pid_law.Features each multiplies


class Share(NamedTuple):
    kick: float  # from the setpoint kicks' states
    rest: float  # from every other state

    @property
    def total(self) -> float:
        return self.kick + self.rest


def kicks(states: torch.Tensor, kick_pct: float) -> torch.Tensor:
    """The states whose last sample is a setpoint kick: |de| over ``kick_pct`` % of the span."""
    return states[:, -1, 0].abs() > kick_pct


def gradient_shares(
    dq: torch.Tensor, states: torch.Tensor, gains: dict[str, float], kick: torch.Tensor
) -> dict[str, Share]:
    """d mean_s Q / d ln(gain) for each gain, split into the ``kick`` states and the rest:
    ``dq`` (B, 1) is dQ/du at the actor's output in each of ``states`` (B, H, 5)."""
    last = states[:, -1, :]
    n = len(states)
    out = {}
    for g in GAINS:
        per_state = dq[:, 0] * last[:, FEATURE[g]] * gains[g] / n
        out[g] = Share(float(per_state[kick].sum()), float(per_state[~kick].sum()))
    return out


def report(trainer: Trainer, entry: EpisodeLog, kick_pct: float) -> str:
    """One episode's line, from ``trainer`` loaded from the checkpoint after ``entry``: dQ1/du
    as the actor step takes it (``TD3.dq_du``). With ``constrained`` it is inverted at the
    config's output limits (``u_lo``, ``u_hi``), not the lower high limit the constrained
    schedule writes to the PLC, which the trainer reads each episode and a checkpoint does not
    keep."""
    s = trainer.replay.states()
    with torch.no_grad():
        u = trainer.actor(s)
    _, dq = trainer.td3.dq_du(trainer.critic.q1, s, u.requires_grad_(True))
    kp, ki, kd, _ = trainer.actor.as_tuple()
    kick = kicks(s, kick_pct)
    shares = gradient_shares(dq, s, {"kp": kp, "ki": ki, "kd": kd}, kick)
    parts = " | ".join(
        f"{g} {shares[g].total:+.4f} (kicks {shares[g].kick:+.4f}, rest {shares[g].rest:+.4f})"
        for g in GAINS
    )
    return (
        f"  episode {entry.episode:2d}: kp {kp:.3f} ki {ki:.4f} kd {kd:6.3f}, {len(s)} states, "
        f"{int(kick.sum())} kicks | {parts}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init-kp", type=float, default=2.0)
    ap.add_argument("--episodes", type=int, default=15)
    ap.add_argument("--kick-pct", type=float, default=1.0, help="|de| of a kick, % of the PV span")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="an [agent] setting (JSON value), repeatable")  # fmt: skip
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.kick_pct <= 0:
        ap.error("--episodes must be at least 1 and --kick-pct above 0")
    overrides = {k: parse_value(v) for k, v in (s.split("=", 1) for s in a.set)}
    cfg = AgentConfig(seed=a.seed, init_kp=a.init_kp, **overrides)  # a bad setting fails here
    logs.configure(level="error", json=False)
    print(
        f"bench: the actor's gradient by state, seed {a.seed} from kp = {a.init_kp:g}, {overrides}"
    )
    port = free_port()
    with process(plc_args(port, None, a.seed)), tempfile.TemporaryDirectory() as d:
        wait_port(port)
        conn = PlcConnection(port=port)
        data_dir = Path(d) / "train"

        def on_episode(entry: EpisodeLog) -> None:
            # written just before: the networks and replay as they are after this episode;
            # read with the global random states put back, so the run goes on as it would
            state = random.getstate()
            with torch.random.fork_rng():
                seen = Trainer(cfg, TagClient(conn), data_dir, resume=True)
                seen.load()
            random.setstate(state)
            print(report(seen, entry, a.kick_pct), flush=True)

        asyncio.run(train_in_lab(conn, cfg, data_dir, episodes=a.episodes,
                                 on_episode=on_episode, release=False))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
