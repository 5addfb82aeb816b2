"""The training loop through the lab.

For each training episode the HMI finishes (``episode_end`` in ``events.jsonl``), the trainer
reads the new rows of process data, adds their transitions to replay, runs the TD3 updates,
writes the actor's gains to the level loop (Gain/Reset/Rate, ktau) through the HMI's tag client
and acknowledges the episode (``lab.agent_ack``), so that an HMI waiting for gains starts the
next one; it answers an HMI's hello with the gains it wants in force. The protocol, both halves,
is ``hmi_client.episodes``. After each episode a checkpoint (networks, optimisers, replay, data cursor, gains
history) is written atomically: ``--resume`` after a kill -9 loses no episode's data.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog
import torch

from hc900 import Tuning
from hmi_client import data
from hmi_client.clock import level_loop_law
from hmi_client.episodes import AgentLink
from hmi_client.errors import OutputInUse, PlcError
from hmi_client.tags import TagClient
from loopmath import identify
from loopmath.model import LoopModel
from rl_agent import context, episode_model, meta
from rl_agent.config import WIDE_BOUNDS, AgentConfig
from rl_agent.history import HISTORY_FILE, EpisodeLog, write_history
from rl_agent.networks import OBS_DIM, PidActor, TwinCritic
from rl_agent.replay import FILTER_WARMUP, ReplayBuffer, transitions
from rl_agent.safety import explore, in_bounds, safe_tuning
from rl_agent.td3 import TD3

log = structlog.get_logger("rl_agent")


@dataclass
class TrainState:
    episodes_done: int = 0
    last_episode: int = 0
    cursor: dict[str, int] = field(default_factory=dict)
    history: list[EpisodeLog] = field(default_factory=list)
    normalised: bool = False
    tail: list[data.Row] = field(default_factory=list)  # last rows read: the next one's lead
    in_force: Tuning | None = None  # the tuning last written to the PLC
    mean: Tuning | None = None  # the actor's gains when it was written (trust-region centre)
    last_z: tuple[float, float, float] | None = None  # the last draw's normals (for mirroring)
    contexts: list[list[float]] = field(default_factory=list)  # the pretrained tuner's, per episode
    # each episode's (output %, level % of span) from the sample before its step: the model's
    episodes: list[tuple[list[float], list[float]]] = field(default_factory=list)


def seed_everything(seed: int) -> np.random.Generator:
    """One place for every source of randomness the agent uses."""
    random.seed(seed)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


class Trainer:
    def __init__(
        self,
        cfg: AgentConfig,
        plc: TagClient,
        data_dir: Path,
        *,
        checkpoint_dir: Path | None = None,
        episodes: int = 15,
        resume: bool = False,
        threads: int = 1,
        on_episode: Callable[[EpisodeLog], None] | None = None,
        tuner: meta.ContextTuner | None = None,
    ) -> None:
        self.tuner = tuner
        if tuner is not None:
            cfg = for_pretrained(cfg)
        self.cfg = cfg
        self.plc = plc
        self.data_dir = data_dir
        self.ckpt_dir = checkpoint_dir or data_dir / "agent"
        if not resume and self.ckpt_path.exists():
            raise OutputInUse(
                f"{self.ckpt_path} is a previous run's checkpoint, whose episodes are in "
                f"{data_dir}: train elsewhere or remove it (rl-agent train --resume continues it)"
            )
        self.episodes = episodes
        self.on_episode = on_episode
        torch.set_num_threads(threads)
        self.rng = seed_everything(cfg.seed)
        kp0, ki0, kd0, ktau0 = cfg.initial_gains
        scale = (kp0, max(ki0, 1e-6), max(kd0, 1e-6)) if cfg.relative_gains else None
        self.actor = PidActor(
            kp0, ki0, kd0, ktau0, scale=scale, kd_unit=cfg.kd_unit_s, kd_floor=cfg.kd_floor_s
        )
        self.critic = TwinCritic(cfg.hidden)
        self.td3 = TD3(cfg, self.actor, self.critic)
        self.replay = ReplayBuffer(cfg.replay_size, cfg.history, cfg.gamma)
        self.state = TrainState()
        self.u_lo, self.u_hi = cfg.u_lo, cfg.u_hi
        self.tf = cfg.tf
        self.every, self.dt = 10, 1.0
        self.resume = resume
        self.link = AgentLink(plc, data_dir)

    # ----- checkpoints ------------------------------------------------------------------
    @property
    def ckpt_path(self) -> Path:
        return self.ckpt_dir / "checkpoint.pt"

    def save(self) -> None:
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        blob = {
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "actor_target": self.td3.actor_target.state_dict(), "critic_target": self.td3.critic_target.state_dict(),
            "actor_opt": self.td3.actor_opt.state_dict(), "critic_opt": self.td3.critic_opt.state_dict(),
            "updates": self.td3.updates, "replay": self.replay.state_dict(), "state": self.state,
            "rng": self.rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
            "gen": self.td3.generator.get_state(), "config": self.cfg.model_dump(),
        }  # fmt: skip
        tmp = self.ckpt_path.with_suffix(".tmp")
        torch.save(blob, tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self.ckpt_path)  # atomic: a reader sees the old or the new, never half

    def load(self) -> bool:
        if not self.ckpt_path.exists():
            return False
        blob = torch.load(self.ckpt_path, weights_only=False)
        self.actor.load_state_dict(blob["actor"])
        self.critic.load_state_dict(blob["critic"])
        self.td3.actor_target.load_state_dict(blob["actor_target"])
        self.td3.critic_target.load_state_dict(blob["critic_target"])
        self.td3.actor_opt.load_state_dict(blob["actor_opt"])
        self.td3.critic_opt.load_state_dict(blob["critic_opt"])
        self.td3.updates = blob["updates"]
        self.replay.load_state_dict(blob["replay"])
        self.state = blob["state"]
        # a checkpoint from before the trust region, or before mirrored draws
        for name in ("in_force", "mean", "last_z"):
            if not hasattr(self.state, name):
                setattr(self.state, name, None)
        if not hasattr(self.state, "contexts"):
            self.state.contexts = []
        if not hasattr(self.state, "episodes"):
            self.state.episodes = []
        self.rng.bit_generator.state = blob["rng"]
        torch.set_rng_state(blob["torch_rng"])
        self.td3.generator.set_state(blob["gen"])
        log.info(
            "resumed", episodes_done=self.state.episodes_done, last_episode=self.state.last_episode
        )
        return True

    def _write_history(self) -> None:
        write_history(self.ckpt_dir / HISTORY_FILE, self.state.history)

    # ----- one episode ------------------------------------------------------------------
    def _normalise(self, s: np.ndarray, u: np.ndarray) -> None:
        flat = s.reshape(-1, OBS_DIM)
        offset = torch.from_numpy(flat.mean(axis=0))
        scale = torch.from_numpy(np.maximum(flat.std(axis=0), 1e-3))
        u_off, u_sc = float(u.mean()), float(max(u.std(), 0.5))
        for net in (self.critic, self.td3.critic_target):
            for q in (net.q1, net.q2):
                q.obs_offset.copy_(offset)
                q.obs_scale.copy_(scale)
                q.u_norm.copy_(torch.tensor([u_off, u_sc], dtype=torch.float64))
        self.state.normalised = True

    def learn_episode(self, episode: int) -> EpisodeLog:
        """Data of ``episode`` into replay, the updates, the new gains (not yet written)."""
        t0 = time.process_time()
        new, cursor = data.read_new_rows(self.data_dir, data.Cursor(dict(self.state.cursor)))
        rows = self.state.tail + new
        tr = transitions(
            rows,
            {episode},
            every=self.every,
            dt=self.dt,
            tf=self.tf,
            history=self.cfg.history,
            reward_name=self.cfg.reward,
            pv_span=self.plc.map.pv_span("loop1"),
            reward_scale=self.cfg.reward_scale,
            n=self.cfg.n_step,
            gamma=self.cfg.gamma,
            du2_weight=self.cfg.du2_weight,
        )
        ep_rows = [r for r in new if r.episode == episode]
        iae = float(sum(abs(r.sp - r.pv) for r in ep_rows) * self.dt)
        if self.tuner is not None and ep_rows:
            lo, hi = self.plc.map.pv_span("loop1")
            ctx = context.of_rows(rows, episode, span=hi - lo)
            self.state.contexts.append([float(v) for v in ctx])
            idx = [i for i, r in enumerate(rows) if r.episode == episode]
            mine = rows[idx[0] - 1 : idx[-1] + 1]  # of_rows has checked the lead is there
            self.state.episodes.append(([float(r.out) for r in mine],
                                        [100.0 * (r.pv - lo) / (hi - lo) for r in mine]))  # fmt: skip
        if len(tr) and not self.state.normalised:
            self._normalise(tr.s, tr.u)
        self.replay.add(tr)
        self.td3.u_lo, self.td3.u_hi = self.u_lo, self.u_hi  # the limits in force this episode
        stats: dict[str, float] = {}
        if len(self.replay):
            actor_s = self.replay.states() if self.cfg.actor_states == "replay" else None
            actor = self.state.episodes_done >= self.cfg.critic_warmup
            for _ in range(self.cfg.updates_per_episode):
                batch = self.replay.sample(self.cfg.batch_size, self.rng)
                stats = self.td3.update(batch, actor_s, actor=actor)
        self.state.cursor = cursor.offsets
        self.state.tail = rows[-(FILTER_WARMUP + self.cfg.history) :]
        kp, ki, kd, ktau = self.actor.as_tuple()
        ret = float(tr.r1.sum() / self.cfg.reward_scale) if len(tr) else 0.0
        entry = EpisodeLog(episode, kp, ki, kd, ktau, ret, iae, False, time.process_time() - t0)
        log.info(
            "td3_updates",
            episode=episode,
            transitions=len(tr),
            replay=len(self.replay),
            updates=self.cfg.updates_per_episode,
            kp=kp,
            ki=ki,
            kd=kd,
            ktau=ktau,
            **stats,
        )
        return entry

    @property
    def pretrained_now(self) -> bool:
        """The pretrained tuner proposes the next gains (its episodes are not over)."""
        return self.tuner is not None and self.state.episodes_done < self.cfg.pretrained_episodes

    def propose_pretrained(self, entry: EpisodeLog, in_force: Tuning) -> None:
        """The pretrained tuner's gains after ``entry`` (filled into it): its proposal from the
        contexts of every episode so far, within a factor ``pretrained_factor`` of the gains in
        force (and the trust region's floors), the bounds and the Ms check, as any write. The
        actor is set to them, so TD3 goes on from there when the tuner's episodes end."""
        assert self.tuner is not None
        t0 = time.process_time()
        cfg = self.cfg
        g = self.tuner.propose([np.asarray(c, dtype=np.float32) for c in self.state.contexts])
        tuned = g
        which, from_model = "tuner", None
        eps = self.state.episodes
        if len(eps) <= cfg.pretrained_model_episodes and eps:
            fit = episode_model.identified(
                [(np.array(u), np.array(y)) for u, y in eps], self.dt
            )  # fmt: skip

            def lim(x: Tuning) -> Tuning:  # as the write's factor and bounds will take it
                return safe_tuning(x, in_force, cfg, dt=self.dt, tf=self.tf,
                                   factor=cfg.pretrained_factor).gains  # fmt: skip

            tuned, which, from_model = episode_model.choose(tuned, fit, float(eps[-1][0][0]), lim)
            log.info("episode_model", episode=entry.episode, identified=fit is not None,
                     **({} if fit is None else identify.model_doc(fit.model)),
                     **({} if from_model is None else {"model_kp": from_model.kp,
                        "model_ki": from_model.ki, "model_kd": from_model.kd}),
                     chosen=which)  # fmt: skip
        out = safe_tuning(tuned, in_force, cfg, dt=self.dt, tf=self.tf,
                          factor=cfg.pretrained_factor)  # fmt: skip
        self.actor.set_gains(*out.gains.pid, entry.ktau)
        entry.kp, entry.ki, entry.kd = out.gains.pid
        entry.written_kp, entry.written_ki, entry.written_kd = out.gains.pid
        entry.ms, entry.explored, entry.refused, entry.clipped = out.ms, False, out.refused, out.clipped
        self.state.mean = out.gains
        entry.compute_s += time.process_time() - t0
        log.info("pretrained_proposal", episode=entry.episode, proposed_kp=tuned.kp,
                 proposed_ki=tuned.ki, proposed_kd=tuned.kd, by=which, kp=entry.kp, ki=entry.ki,
                 kd=entry.kd, ms=out.ms,
                 refused=out.refused, clipped=out.clipped)  # fmt: skip

    def propose(
        self, entry: EpisodeLog, in_force: Tuning, *, last: bool, explore_next: bool = True
    ) -> None:
        """Decide what to write after ``entry``'s updates (filled into ``entry``).

        The actor's gains are first held to the trust region around the actor's previous ones and
        to the stability check; where they were changed, the actor is set to the result, so it
        learns on from what may run (a refused step is undone, not kept as a hidden state). Then,
        unless this is the last episode, an exploratory draw around them, checked the same way
        against the gains in force on the PLC."""
        cfg = self.cfg
        prev = self.state.mean or in_force
        mean = safe_tuning(entry.tuning, prev, cfg, dt=self.dt, tf=self.tf)
        if mean.clipped or mean.refused:
            self.actor.set_gains(*mean.gains.pid, entry.ktau)
            entry.kp, entry.ki, entry.kd = mean.gains.pid
            log.info("actor_projected", episode=entry.episode, refused=mean.refused, ms=mean.ms,
                     os_pct=mean.os_pct, kp=entry.kp, ki=entry.ki, kd=entry.kd)  # fmt: skip
        self.state.mean = mean.gains
        cand = mean.gains
        explored = cfg.explore_std > 0 and not last and explore_next
        if explored:
            st = self.state
            drawn = sum(h.explored for h in st.history)  # this entry joins history after
            if cfg.explore_mirrored and drawn % 2 == 1 and st.last_z is not None:
                z = -np.asarray(st.last_z)  # the pair's second: the first's mirror image
            else:
                z = self.rng.standard_normal(3)  # as explore() would draw it
            st.last_z = (float(z[0]), float(z[1]), float(z[2]))
            cand = explore(mean.gains, cfg.explore_std, None, cfg.explore_kd_s, z=z)
        out = safe_tuning(cand, in_force, cfg, dt=self.dt, tf=self.tf)
        entry.written_kp, entry.written_ki, entry.written_kd = out.gains.pid
        entry.ms, entry.explored = out.ms, explored
        entry.refused, entry.clipped = mean.refused + out.refused, mean.clipped or out.clipped
        if entry.refused:
            log.warning("tuning_refused", episode=entry.episode, refused=entry.refused,
                        max_ms=cfg.max_ms, written_ms=out.ms, max_os_pct=cfg.max_os_pct,
                        written_os_pct=out.os_pct)  # fmt: skip

    async def set_exploration(self, on: bool) -> None:
        """The PLC's exploration steps on u for the next episode (where the PLC has them; never
        in an episode whose gains the pretrained tuner proposed: it reads the plain response)."""
        on = on and not self.pretrained_now
        if self.cfg.explore_u > 0 and "lab.explore_pct" in self.plc.map:
            await self.plc.write({"lab.explore_pct": self.cfg.explore_u if on else 0.0})

    async def write_gains(self, entry: EpisodeLog) -> bool:
        g = entry.written_gains
        if not in_bounds(g, self.cfg.bounds):  # cannot happen after propose(); never write it
            log.warning("gains_out_of_bounds", episode=entry.episode, kp=g.kp, ki=g.ki, kd=g.kd)
            return False
        hc = await self.plc.write_tuning(g.replace(tf=self.tf))  # the loop's Tf, the agent's ktau
        self.state.in_force = g
        log.info(
            "gains_written",
            episode=entry.episode,
            kp=g.kp,
            ki=g.ki,
            kd=g.kd,
            ktau=entry.ktau,
            explored=entry.explored,
            ms=entry.ms,
            gain=hc.gain,
            reset=hc.reset,
            rate=hc.rate,
        )
        return True

    # ----- the loop ---------------------------------------------------------------------
    async def _answer_hello(self) -> None:
        """Answer an HMI's hello (``hmi_client.episodes``): the gains this agent wants in force
        (again: idempotent), exploration as the next episode needs it, then ready."""
        hello = await self.link.hello_to_answer()
        if hello is None:
            return
        if self.state.history:
            await self.write_gains(self.state.history[-1])
        else:
            await self.write_gains(self._start_entry())
        await self.set_exploration(self.state.episodes_done < self.episodes)
        await self.link.answer_hello(hello, self.state.last_episode)
        log.info("agent_ready", hello=hello, last_episode=self.state.last_episode)

    def _start_entry(self) -> EpisodeLog:
        """The actor's starting gains, as the tuning for episode 1."""
        kp, ki, kd, ktau = self.actor.as_tuple()
        return EpisodeLog(0, kp, ki, kd, ktau, 0.0, 0.0, False, 0.0, kp, ki, kd)

    async def run(self, stop: asyncio.Event | None = None) -> TrainState:
        stop = stop or asyncio.Event()
        if self.resume and self.load():
            # gains.csv as the checkpoint has it: a kill between the checkpoint and the
            # history's rewrite must neither lose an episode's gains nor list one twice
            self._write_history()
        await self.plc.connect()
        try:
            self.dt, self.every, self.tf = await level_loop_law(self.plc, self.cfg.tf)
            if self.state.episodes_done == 0:  # a fresh start (or a --resume with nothing saved)
                start = self._start_entry()
                await self.write_gains(start)
                await self.set_exploration(True)
                self.state.mean = start.written_gains
            elif self.state.last_episode:
                # killed between the checkpoint and the acknowledgement: answer again (idempotent)
                last = self.state.history[-1]
                await self.write_gains(last)
                await self.set_exploration(self.state.episodes_done < self.episodes)
                await self.link.ack(self.state.last_episode)
            while self.state.episodes_done < self.episodes and not stop.is_set():
                await self._answer_hello()
                pending = self.link.finished_after(self.state.last_episode)
                if not pending:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(stop.wait(), timeout=0.05)
                    continue
                ep, why = pending[0].episode, pending[0].fallback
                lim = await self.plc.read("loop1.out_lo", "loop1.out_hi")
                self.u_lo, self.u_hi = lim["loop1.out_lo"], lim["loop1.out_hi"]
                entry = self.learn_episode(ep)
                entry.fallback = why  # its samples are learned from all the same
                in_force = self.state.in_force or entry.tuning
                final = self.state.episodes_done + 1 >= self.episodes
                # with on_policy_last, the last episode runs the actor's own gains: the final
                # write is then a step from them, within the trust region, and is the actor's
                on_policy = (
                    self.cfg.on_policy_last and self.state.episodes_done + 2 >= self.episodes
                )
                if self.pretrained_now:
                    self.propose_pretrained(entry, in_force)
                else:
                    self.propose(entry, in_force, last=final, explore_next=not on_policy)
                entry.written = await self.write_gains(entry)
                self.state.history.append(entry)
                self.state.last_episode = ep
                self.state.episodes_done += 1
                await self.set_exploration(not final)
                self.save()
                self._write_history()
                await self.link.ack(ep)
                if self.on_episode is not None:
                    self.on_episode(entry)
        except PlcError:
            self.save()
            raise
        finally:
            with contextlib.suppress(PlcError):
                await self.set_exploration(False)
            await self.plc.close()
        return self.state


def for_pretrained(cfg: AgentConfig) -> AgentConfig:
    """The configuration a pretrained agent runs under: the Ms limit ``pretrained_max_ms`` and
    the bounds ``WIDE_BOUNDS`` (wide enough for every member's best PID), each unless the
    configuration sets it."""
    update: dict[str, Any] = {}
    if "max_ms" not in cfg.model_fields_set:
        update["max_ms"] = cfg.pretrained_max_ms
    if "bounds" not in cfg.model_fields_set:
        update["bounds"] = WIDE_BOUNDS
    return cfg.model_copy(update=update)


def outside_family(model: LoopModel, card: dict[str, Any]) -> list[str]:
    """What of the loop's step-test ``model`` lies outside the models of the tanks the tuner
    was pretrained on (the card's ``model_ranges``), as phrases for a warning."""
    out = []
    names = {"k": ("K", model.k_pct, "%/%"), "tau_s": ("tau", model.tau, "s"),
             "theta_s": ("theta", model.theta, "s"), "tau2_s": ("tau2", model.tau2, "s")}  # fmt: skip
    for key, (label, value, unit) in names.items():
        lo, hi = card.get("model_ranges", {}).get(key, (-math.inf, math.inf))
        if not lo <= value <= hi:
            out.append(f"{label} {value:.4g} {unit} (pretrained on {lo:.4g} .. {hi:.4g})")
    return out


def summary(state: TrainState) -> dict[str, Any]:
    return {"episodes": state.episodes_done, "gains": [h.__dict__ for h in state.history]}
