"""Experiments: setpoint schedules with the paper's safe-gain supervisor, and open-loop steps.

An experiment is a list of phases; each phase steps the level setpoint through ``setpoints``
(one episode per step, ``cycles`` times) or, open loop, steps loop 1's output by
``output_steps`` from where it was. Perturbations (outflow valve, flow-loop gain factor, noise,
an output constraint) apply for a phase and are undone after it. Every level-loop sample is
recorded (``hmi_client.data``) with its episode id; ``events.jsonl`` marks episode starts and
ends, fallbacks and waits.

The supervisor is the paper's: an episode whose tracking is too poor at the end of its timer
(|e| above ``band_cm``), or whose level leaves ``level_lo_cm .. level_hi_cm`` at any time,
switches the level loop to its safe gains (the PLC's ``lab.fallback`` coil) and holds the
setpoint until the level has settled, so that the next episode starts from steady state.

Against the emulator the runner steps the plant in lockstep (``lab.hold_at_scan``): the PLC
advances one level-loop sample at a time and waits, so runs are identical at any speed and no
sample is lost. Against a PLC without that register it follows the plant as it runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import structlog
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from hc900 import PidGains
from hmi_client import data, episodes
from hmi_client.analysis.fopdt import Fopdt, fit, steps_from_rows
from hmi_client.analysis.gain_search import GainSearch, Trial, search
from hmi_client.config import PlcConnection
from hmi_client.errors import HmiError, PlcError
from hmi_client.recorder import SAMPLE_TAGS, SampleLog, plc_pace
from hmi_client.tags import TagClient

log = structlog.get_logger("hmi_client")


class Perturbation(BaseModel):
    """Changes to the rig for one phase (undone after it); None leaves a setting alone."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    valve_pct: float | None = Field(
        default=None, ge=0, le=100, description="outflow valve opening, %"
    )
    flow_gain_factor: float | None = Field(
        default=None, gt=0, le=10, description="multiplies the flow loop's Gain"
    )
    noise_cm: float | None = Field(
        default=None, ge=0, le=5, description="level measurement noise std, cm"
    )
    level_out_hi: float | None = Field(
        default=None, ge=0, le=100, description="level loop output high limit, %"
    )


class Supervisor(BaseModel):
    """When to fall back to the safe gains, and what 'settled' means afterwards."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(default=True, description="supervise episodes at all")
    band_cm: float = Field(
        default=1.0, gt=0, description="|e| allowed at the end of an episode, cm"
    )
    level_lo_cm: float = Field(
        default=5.0, ge=0, description="fall back at once below this level, cm"
    )
    level_hi_cm: float = Field(
        default=95.0, gt=0, description="fall back at once above this level, cm"
    )
    settle_band_cm: float = Field(default=0.25, gt=0, description="|e| that counts as settled, cm")
    settle_hold_s: float = Field(
        default=30.0, ge=0, description="plant s within the band to be settled"
    )
    settle_timeout_s: float = Field(
        default=900.0, gt=0, description="longest settling wait, plant s"
    )


class Phase(BaseModel):
    """A block of episodes under one set of conditions."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(default="phase", description="label in the events and the progress display")
    setpoints: list[float] = Field(
        default_factory=list, description="level setpoints, one episode each, cm"
    )
    output_steps: list[float] = Field(
        default_factory=list,
        description="open loop: loop 1 output offsets from its start, % (loop 1 in manual)",
    )
    hold_s: float = Field(default=240.0, gt=0, description="timer per episode, plant s")
    cycles: int = Field(default=1, ge=1, le=10_000, description="passes over the setpoints")
    training: bool = Field(default=True, description="episodes are training data for the agent")
    perturb: Perturbation = Field(
        default_factory=Perturbation, description="conditions for this phase"
    )
    settle_s: float = Field(
        default=0.0,
        ge=0,
        description="plant s under this phase's conditions, at the setpoint in force, before "
        "its first episode (a changed plant reaches its new steady state first)",
    )

    @model_validator(mode="after")
    def _one_kind(self) -> Phase:
        if bool(self.setpoints) == bool(self.output_steps):
            raise ValueError("a phase has either setpoints or output_steps")
        if any(not 0 <= sp <= 100 for sp in self.setpoints):
            raise ValueError("setpoints must lie in 0..100 cm")
        return self


class Experiment(BaseModel):
    """What ``hmi-client run`` runs."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str = Field(default="experiment", description="label")
    initial_sp: float = Field(
        default=60.0, ge=0, le=100, description="setpoint to settle at first, cm"
    )
    settle_s: float = Field(
        default=120.0, ge=0, description="plant s at the initial setpoint first"
    )
    phases: list[Phase] = Field(min_length=1, description="what to run, in order")
    supervisor: Supervisor = Field(default_factory=Supervisor, description="the safe-gain fallback")
    gains: PidGains | None = Field(
        default=None, description="level loop gains to start with (kp, ki, kd)"
    )
    safe_gains: PidGains | None = Field(
        default=None, description="safe gains to give the PLC (kp, ki, kd)"
    )
    wait_for_gains: bool = Field(
        default=False, description="after each training episode, wait for the agent's gains"
    )
    gains_timeout_s: float = Field(
        default=600.0, gt=0, description="longest wait for the agent, wall s"
    )
    lockstep: bool | None = Field(
        default=None, description="step the PLC sample by sample (None: when it can)"
    )
    release: bool = Field(
        default=True,
        description="in lockstep, let the plant run on freely after the run (False: it stays "
        "held where the run ended, so that a following run starts from exactly that state)",
    )


class ExperimentError(HmiError):
    """An experiment file that does not validate, or a run that cannot go on."""


class _Stopped(Exception):
    """The operator stopped the run (Ctrl-C / SIGTERM)."""


def load_experiment(path: Path) -> Experiment:
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ExperimentError(f"cannot read {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{path} is not valid TOML: {exc}") from exc
    try:
        return Experiment.model_validate(raw)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(p) for p in err["loc"]) or "experiment"
        raise ExperimentError(f"{path.name}: {where}: {err['msg']}") from exc


# ----- presets (the paper's schedules) ----------------------------------------------------
EVALUATION = [60.0, 65.0, 60.0, 63.0]


def preset(name: str, **kw: Any) -> Experiment:
    """The paper's schedules by name (see PRESETS); keywords override Experiment fields."""
    try:
        return PRESETS[name](**kw)
    except KeyError:
        raise ExperimentError(f"no preset {name!r}; presets: {', '.join(PRESETS)}") from None


def exactly(phase: Phase, episodes: int) -> list[Phase]:
    """``phase`` as exactly ``episodes`` episodes: whole cycles over its setpoints, then the
    first few setpoints once more."""
    if episodes < 1:
        raise ExperimentError(f"episodes must be at least 1, not {episodes}")
    per_cycle = len(phase.setpoints)
    phases = []
    if episodes // per_cycle:
        phases.append(phase.model_copy(update={"cycles": episodes // per_cycle}))
    if episodes % per_cycle:
        rest = phase.setpoints[: episodes % per_cycle]
        phases.append(phase.model_copy(update={"cycles": 1, "setpoints": rest}))
    return phases


def _train(
    cycles: int = 8, hold_s: float = 240.0, episodes: int | None = None, **kw: Any
) -> Experiment:
    ph = Phase(name="60<->65", setpoints=[65.0, 60.0], cycles=cycles, hold_s=hold_s)
    return Experiment(
        name="train", phases=[ph] if episodes is None else exactly(ph, episodes), **kw
    )


def _train_constrained(
    cycles: int = 4,
    hold_s: float = 240.0,
    out_hi: float = 50.0,
    episodes: int | None = None,
    **kw: Any,
) -> Experiment:
    ph = Phase(
        name="60<->65, 60<->63 constrained",
        setpoints=[65.0, 60.0, 63.0, 60.0],
        cycles=cycles,
        hold_s=hold_s,
        perturb=Perturbation(level_out_hi=out_hi),
    )
    phases = [ph] if episodes is None else exactly(ph, episodes)
    return Experiment(name="train-constrained", phases=phases, **kw)


PERTURBED_SETTLE_S = 900.0  # a few integral times of the slowest tunings studied


def _evaluate(
    perturb: Perturbation | None = None, name: str = "evaluate", hold_s: float = 240.0, **kw: Any
) -> Experiment:
    # Settled at 63 cm first, so that each of the four setpoints is a step change (-3, +5, -5, +3).
    # A robustness condition is a changed plant, not a disturbance: it is applied, then the loop
    # settles under it (``perturbed_settle_s``) before the first step.
    perturbed_settle = kw.pop("perturbed_settle_s", PERTURBED_SETTLE_S) if perturb else 0.0
    ph = Phase(
        name=name,
        setpoints=EVALUATION,
        hold_s=hold_s,
        training=False,
        perturb=perturb or Perturbation(),
        settle_s=perturbed_settle,
    )
    kw.setdefault("supervisor", Supervisor(enabled=False))
    return Experiment(
        name=name, initial_sp=63.0, settle_s=kw.pop("settle_s", 300.0), phases=[ph], **kw
    )


def _step_test(du: float = 2.0, hold_s: float = 1200.0, **kw: Any) -> Experiment:
    ph = Phase(
        name="open-loop flow setpoint steps",
        output_steps=[du, 0.0, -du, 0.0],
        hold_s=hold_s,
        training=False,
    )
    kw.setdefault("supervisor", Supervisor(enabled=False))
    return Experiment(
        name="step-test", initial_sp=60.0, settle_s=kw.pop("settle_s", 300.0), phases=[ph], **kw
    )


PRESETS: dict[str, Callable[..., Experiment]] = {
    "train": _train,
    "train-constrained": _train_constrained,
    "evaluate": _evaluate,
    "robust-valve50": lambda **kw: _evaluate(
        Perturbation(valve_pct=50.0), name="robust-valve50", **kw
    ),
    "robust-flowkp50": lambda **kw: _evaluate(
        Perturbation(flow_gain_factor=0.5), name="robust-flowkp50", **kw
    ),
    "step-test": _step_test,
}


# ----- running ----------------------------------------------------------------------------
@dataclass
class EpisodeResult:
    episode: int
    phase: str
    setpoint: float | None  # cm, or None for an output step
    output: float | None  # %, for an output step
    start_scan: int
    end_scan: int
    iae: float  # cm*s, over the episode
    fallback: str | None  # why the supervisor fell back, if it did
    training: bool


@dataclass
class RunSummary:
    experiment: str
    data_file: Path
    episodes: list[EpisodeResult] = field(default_factory=list)
    fallbacks: int = 0
    lockstep: bool = False
    wall_s: float = 0.0


@dataclass
class Progress:
    """What the progress display shows."""

    episode: int
    total: int
    phase: str
    setpoint: float | None
    plant_s_left: float
    iae: float


class ExperimentRunner:
    """Runs an experiment through a TagClient, recording every level-loop sample."""

    def __init__(
        self,
        plc: TagClient,
        exp: Experiment,
        out_dir: Path,
        *,
        on_progress: Callable[[Progress], None] | None = None,
        first_episode: int = 1,
        resume: bool = False,
    ) -> None:
        self.plc = plc
        self.exp = exp
        self.out_dir = out_dir
        self.samples = SampleLog(out_dir)
        self.events = data.EventLog(out_dir)
        self.on_progress = on_progress
        self.episode = first_episode - 1
        self.resume = resume  # continue the schedule from the events in out_dir
        self.link = episodes.HmiLink(plc)
        self._skip = 0
        self.resumed_done = 0  # episodes of the schedule a resumed run found done
        self._resumed_after = 0
        self.total = sum(len(p.setpoints or p.output_steps) * p.cycles for p in exp.phases)
        self.lockstep = False
        self._dt = 1.0
        self._last: dict[str, float] = {}
        self._stop: asyncio.Event | None = None
        self._heartbeat = False
        self._last_beat = 0.0

    # ----- the sample clock ---------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Level-loop sample time, s (known once the clock has started)."""
        return self._dt

    async def start_clock(self) -> None:
        """Learn the PLC's pace and, against the emulator, hold it for lockstep stepping."""
        scan_s, every, _speed = await plc_pace(self.plc)
        self.samples.scan_s, self.samples.every = scan_s, every
        self._dt = scan_s * every
        can = "lab.hold_at_scan" in self.plc.map
        self.lockstep = can if self.exp.lockstep is None else self.exp.lockstep
        if self.lockstep and not can:
            raise ExperimentError("lockstep asked for, but the PLC's map has no lab.hold_at_scan")
        if self.lockstep:
            await self.plc.write({"lab.hold_at_scan": 1})  # hold wherever it is now
        if "lab.explore_pct" in self.plc.map and not any(p.training for p in self.exp.phases):
            # an agent's exploration steps are for its training episodes: whatever an agent
            # left on, an evaluation, a step test or a relay test runs the plain law
            await self.plc.write({"lab.explore_pct": 0.0})
        self._heartbeat = (
            "lab.watchdog_s" in self.plc.map
            and (await self.plc.read("lab.watchdog_s"))["lab.watchdog_s"] > 0
        )
        self._last = await self.plc.read(*SAMPLE_TAGS)

    async def next_sample(self) -> dict[str, float]:
        """The next level-loop sample (recorded before it is returned)."""
        every = self.samples.every
        last_scan = int(self._last["sample.scan"])
        if self.lockstep:
            target = last_scan + every
            await self.plc.write({"lab.hold_at_scan": target + 1})
        deadline = time.monotonic() + 30.0 + (0 if self.lockstep else 10 * self._dt)
        while True:
            v = await self.plc.read(*SAMPLE_TAGS)
            if int(v["sample.scan"]) != last_scan:
                break
            if time.monotonic() > deadline:
                raise ExperimentError("the PLC produced no new level-loop sample in 30 s")
            await asyncio.sleep(0 if self.lockstep else min(0.02, self._dt / 4))
        self.samples.add(v)
        self._last = v
        if self._heartbeat and time.monotonic() - self._last_beat > 0.5:
            await self.plc.write({"lab.heartbeat": float(self.samples.stats.rows % 1_000_000)})
            self._last_beat = time.monotonic()
        return v

    async def run_for(
        self, plant_s: float, on_sample: Callable[[dict[str, float]], Any] | None = None
    ) -> None:
        for _ in range(max(1, round(plant_s / self._dt))):
            self._check_stop()
            v = await self.next_sample()
            if on_sample is not None and on_sample(v):
                return

    def _check_stop(self) -> None:
        if self._stop is not None and self._stop.is_set():
            raise _Stopped

    # ----- the schedule -------------------------------------------------------------------
    async def run(self, stop: asyncio.Event | None = None) -> RunSummary:
        self._stop = stop
        t0 = time.monotonic()
        summary = RunSummary(self.exp.name, self.samples.path)
        exp = self.exp
        await self.plc.connect()
        try:
            await self.start_clock()
            summary.lockstep = self.lockstep
            if exp.wait_for_gains and (missing := self.link.missing()):
                raise ExperimentError(
                    f"the schedule waits for an agent, but the PLC's map has no {', '.join(missing)}"
                )
            start = episodes.resume_point(self.out_dir, exp.name) if self.resume else None
            if start is not None:
                self.episode = start.next_episode - 1
                self._skip = self.resumed_done = start.done
            self.events.emit(
                episodes.EXPERIMENT_START,
                name=exp.name,
                lockstep=self.lockstep,
                episodes=self.total,
                data_file=self.samples.path.name,
                resumed=start is not None,
                done=0 if start is None else start.done,
            )
            self._resumed_after = 0 if start is None else start.last_training
            if exp.safe_gains is not None:
                hc = self.plc.tuning_for(exp.safe_gains)
                await self.plc.write(
                    {
                        "loop1.safe_gain": hc.gain,
                        "loop1.safe_reset": hc.reset,
                        "loop1.safe_rate": hc.rate,
                    }
                )
            if exp.gains is not None:
                await self.plc.write_gains(exp.gains)
            if exp.wait_for_gains:
                await self._meet_agent()
            await self.plc.write({"lab.episode": 0, "loop1.auto": 1, "loop1.wsp": exp.initial_sp})
            if exp.settle_s > 0:
                await self.run_for(exp.settle_s)
            for phase in exp.phases:
                await self._run_phase(phase, summary)
        except _Stopped:
            self.events.emit("experiment_stopped", episode=self.episode)
            log.warning("experiment_stopped", episode=self.episode)
        finally:
            with contextlib.suppress(PlcError):
                await self.plc.write({"lab.episode": 0})
                if self.lockstep and exp.release:
                    await self.plc.write({"lab.hold_at_scan": 0})  # let the plant run freely again
            self.samples.close()
            summary.wall_s = time.monotonic() - t0
            self.events.emit(
                "experiment_end",
                name=exp.name,
                episodes=len(summary.episodes),
                fallbacks=summary.fallbacks,
                wall_s=summary.wall_s,
            )
            self.events.close()
            await self.plc.close()
        return summary

    async def _apply(self, p: Perturbation) -> dict[str, float]:
        """Apply a phase's perturbations; return what to restore."""
        want: dict[str, float] = {}
        if p.valve_pct is not None:
            want["plant.outflow_valve_pct"] = p.valve_pct
        if p.noise_cm is not None:
            want["plant.noise_cm"] = p.noise_cm
        if p.level_out_hi is not None:
            want["loop1.out_hi"] = p.level_out_hi
        if p.flow_gain_factor is not None:
            gain = (await self.plc.read("loop2.gain"))["loop2.gain"]
            want["loop2.gain"] = gain * p.flow_gain_factor
        if not want:
            return {}
        before = await self.plc.read(*want)
        await self.plc.write(want)
        self.events.emit("perturbation", **want)
        return before

    async def _run_phase(self, phase: Phase, summary: RunSummary) -> None:
        n = len(phase.setpoints or phase.output_steps) * phase.cycles
        if self._skip >= n:  # resumed past this phase
            self._skip -= n
            return
        restore = await self._apply(phase.perturb)
        self.events.emit("phase_start", phase=phase.name)
        try:
            if phase.settle_s > 0:
                await self.run_for(phase.settle_s)
            if phase.output_steps:
                await self._open_loop(phase, summary)
            else:
                for _ in range(phase.cycles):
                    for sp in phase.setpoints:
                        if self._skip_episode():
                            continue
                        summary.episodes.append(await self._episode(phase, sp, summary))
                        if phase.training and self.exp.wait_for_gains:
                            await self._wait_for_gains()
        finally:
            if restore:
                with contextlib.suppress(PlcError):
                    await self.plc.write(restore)
                    self.events.emit("perturbation_undone", **restore)

    def _progress(self, phase: str, sp: float | None, left_s: float, iae: float) -> None:
        if self.on_progress is not None:
            self.on_progress(Progress(self.episode, self.total, phase, sp, left_s, iae))

    async def _episode(self, phase: Phase, sp: float, summary: RunSummary) -> EpisodeResult:
        sup = self.exp.supervisor
        self.episode += 1
        ep = self.episode
        await self.plc.write({"lab.episode": ep, "loop1.wsp": sp})
        start_scan = int(self._last["sample.scan"]) + self.samples.every
        self.events.emit(
            "episode_start",
            episode=ep,
            phase=phase.name,
            setpoint=sp,
            scan=start_scan,
            training=phase.training,
        )
        n = max(1, round(phase.hold_s / self._dt))
        iae = 0.0
        reason: str | None = None
        for k in range(n):
            self._check_stop()
            v = await self.next_sample()
            iae += abs(v["sample.sp"] - v["sample.pv"]) * self._dt
            if sup.enabled and not sup.level_lo_cm <= v["sample.pv"] <= sup.level_hi_cm:
                reason = f"level {v['sample.pv']:.2f} cm outside {sup.level_lo_cm:g}..{sup.level_hi_cm:g}"
                break
            if k % 10 == 0 or k == n - 1:
                self._progress(phase.name, sp, (n - k - 1) * self._dt, iae)
        end_scan = int(self._last["sample.scan"])
        if reason is None and sup.enabled and abs(sp - self._last["sample.pv"]) > sup.band_cm:
            reason = f"|e| = {abs(sp - self._last['sample.pv']):.2f} cm > {sup.band_cm:g} cm at the end of the timer"
        if reason is not None:
            summary.fallbacks += 1
            await self._fall_back(ep, sp, reason)
        # Only now, after any fallback has settled the loop on the safe gains: an agent answers
        # this event with new gains, which must not override the safe ones mid-settle (and the
        # samples it learns from must not depend on how fast it answers).
        self.events.emit(
            episodes.EPISODE_END,
            episode=ep,
            scan=end_scan,
            iae=iae,
            fallback=reason,
            training=phase.training,
        )
        return EpisodeResult(
            ep, phase.name, sp, None, start_scan, end_scan, iae, reason, phase.training
        )

    async def _fall_back(self, ep: int, sp: float, reason: str) -> None:
        sup = self.exp.supervisor
        log.warning("supervisor_fallback", episode=ep, reason=reason)
        await self.plc.write({"lab.episode": 0, "lab.fallback": 1, "loop1.wsp": sp})
        self.events.emit("fallback", episode=ep, reason=reason)
        need = max(1, round(sup.settle_hold_s / self._dt))
        inside = 0

        def settled(v: dict[str, float]) -> bool:
            nonlocal inside
            inside = inside + 1 if abs(v["sample.sp"] - v["sample.pv"]) <= sup.settle_band_cm else 0
            return inside >= need

        await self.run_for(sup.settle_timeout_s, settled)
        self.events.emit(
            "settled", episode=ep, ok=inside >= need, scan=int(self._last["sample.scan"])
        )

    async def _open_loop(self, phase: Phase, summary: RunSummary) -> None:
        u0 = (await self.plc.read("loop1.out"))["loop1.out"]
        await self.plc.write({"loop1.auto": 0})
        try:
            for _ in range(phase.cycles):
                for du in phase.output_steps:
                    if self._skip_episode():
                        continue
                    self.episode += 1
                    ep = self.episode
                    out = min(100.0, max(0.0, u0 + du))
                    await self.plc.write({"lab.episode": ep, "loop1.out": out})
                    start = int(self._last["sample.scan"]) + self.samples.every
                    self.events.emit(
                        "episode_start",
                        episode=ep,
                        phase=phase.name,
                        output=out,
                        scan=start,
                        training=False,
                    )
                    await self.run_for(phase.hold_s)
                    self._progress(phase.name, None, 0.0, 0.0)
                    end = int(self._last["sample.scan"])
                    self.events.emit(
                        episodes.EPISODE_END,
                        episode=ep,
                        scan=end,
                        iae=0.0,
                        fallback=None,
                        training=False,
                    )
                    summary.episodes.append(
                        EpisodeResult(ep, phase.name, None, out, start, end, 0.0, None, False)
                    )
        finally:
            with contextlib.suppress(PlcError):
                await self.plc.write({"loop1.out": u0})
                await self.plc.write({"loop1.auto": 1})

    async def _meet_agent(self) -> None:
        """The protocol's handshake (``hmi_client.episodes``): an agent's gains are in force
        before the first sample of this schedule, whatever order the two started in."""
        self.events.emit("waiting_for_agent")
        if not await self.link.hello(self.exp.gains_timeout_s, self._stop):
            self._check_stop()
            raise ExperimentError(f"no agent answered within {self.exp.gains_timeout_s:g} s")
        self.events.emit("agent_ready")
        if self._resumed_after and self._skip < self.total:
            # the last episode before the restart may still be unanswered
            await self._wait_for_gains(self._resumed_after)

    async def _wait_for_gains(self, ep: int | None = None) -> None:
        """Hold (in lockstep the plant waits too) until the agent acknowledges this episode."""
        ep = self.episode if ep is None else ep
        await self.plc.write({"lab.episode": 0})
        self.events.emit(episodes.WAITING_FOR_GAINS, episode=ep)
        if await self.link.await_ack(ep, self.exp.gains_timeout_s, self._stop):
            self.events.emit(episodes.GAINS_RECEIVED, episode=ep)
            return
        self._check_stop()
        self.events.emit(episodes.GAINS_TIMEOUT, episode=ep)
        log.warning("agent_did_not_answer", episode=ep, waited_s=self.exp.gains_timeout_s)

    def _skip_episode(self) -> bool:
        """On a resumed schedule: whether the next episode of the schedule was done already."""
        if self._skip > 0:
            self._skip -= 1
            return True
        return False


CONDITIONS = {"nominal": "evaluate", "valve50": "robust-valve50", "flowkp50": "robust-flowkp50"}


async def evaluate(
    conn: PlcConnection,
    gains: PidGains | None,
    out_dir: Path,
    *,
    condition: str = "nominal",
    hold_s: float = 240.0,
    settle_s: float = 300.0,
    perturbed_settle_s: float = PERTURBED_SETTLE_S,
    release: bool = True,
) -> dict[str, Any]:
    """Run the paper's evaluation sequence (60, 65, 60, 63 cm) with ``gains`` under a condition
    (nominal, valve50, flowkp50: applied, then settled under for ``perturbed_settle_s``) and
    return per-step and averaged metrics."""
    from hmi_client.analysis.evaluation import episode_metrics
    from hmi_client.analysis.metrics import average

    if condition not in CONDITIONS:
        raise ExperimentError(
            f"unknown condition {condition!r}; choose from {', '.join(CONDITIONS)}"
        )
    kw = {"perturbed_settle_s": perturbed_settle_s} if condition != "nominal" else {}
    exp = preset(CONDITIONS[condition], hold_s=hold_s, settle_s=settle_s, release=release, **kw)
    if gains is not None:
        exp = exp.model_copy(update={"gains": gains})
    summary = await ExperimentRunner(TagClient(conn), exp, out_dir).run()
    # this run's file only: an earlier evaluation into the same directory is not this one
    rows = data.read_rows(summary.data_file)
    per_step = episode_metrics(rows)
    return {
        "condition": condition,
        "gains": None if gains is None else gains.model_dump(),
        "steps": {ep: m.as_dict() for ep, m in per_step.items()},
        "average": average(list(per_step.values())),
        "data_file": str(summary.data_file),
    }


async def search_gains(
    conn: PlcConnection,
    out_dir: Path,
    *,
    budget: int,
    max_os: float = 8.0,
    seed: int = 0,
    hold_s: float = 240.0,
    settle_s: float = 300.0,
    start: list[PidGains] | None = None,
    polish: int = 0,
    release: bool = True,
    on_trial: Callable[[Trial], None] | None = None,
) -> GainSearch:
    """Bayesian optimisation of the level loop's gains through the paper's evaluation sequence
    on the PLC (``hmi_client.analysis.gain_search``): ``budget`` evaluations, each recorded in
    ``out_dir/trial-NNN``, the history in ``out_dir/search.csv``; the objective is the
    evaluation's normalised IAE with %OS <= ``max_os``; the last ``polish`` evaluations are a
    compass search from the best found."""
    count = 0

    async def objective(g: PidGains) -> tuple[float, float]:
        nonlocal count
        count += 1
        r = await evaluate(
            conn, g, out_dir / f"trial-{count:03d}", hold_s=hold_s, settle_s=settle_s,
            release=release,
        )  # fmt: skip
        return float(r["average"]["iae"]), float(r["average"]["os_pct"])

    def record(t: Trial) -> None:
        row = t.as_dict()
        out_dir.mkdir(parents=True, exist_ok=True)
        with open(out_dir / "search.csv", "a" if t.number > 1 else "w", encoding="utf-8") as f:
            if t.number == 1:
                f.write(",".join(row) + "\n")
            f.write(",".join(str(v) for v in row.values()) + "\n")
        if on_trial is not None:
            on_trial(t)

    return await search(
        objective, budget, max_os=max_os, seed=seed, start=start or [], polish=polish,
        on_trial=record,
    )  # fmt: skip


async def run_step_test(
    conn: PlcConnection,
    out_dir: Path,
    *,
    du: float = 2.0,
    hold_s: float = 1200.0,
    release: bool = True,
) -> Fopdt:
    """Open-loop steps of loop 1's output (+du, back, -du, back) from rest at 60 cm, recorded
    in ``out_dir``; returns the FOPDT model fitted to them (raises FitError if it cannot)."""
    exp = preset("step-test", du=du, hold_s=hold_s, release=release)
    summary = await ExperimentRunner(TagClient(conn), exp, out_dir).run()
    return fit(steps_from_rows(data.read_rows(summary.data_file)))  # this run's file only


async def relay_test(
    conn: PlcConnection,
    out_dir: Path,
    *,
    sp: float = 60.0,
    d: float = 5.0,
    hysteresis: float = 0.1,
    settle_s: float = 300.0,
    max_s: float = 3600.0,
    min_cycles: int = 4,
    release: bool = True,
) -> Any:
    """Accutune-style relay test on the level loop: loop 1 in manual, its output switched
    between u0 + d and u0 - d as the level crosses ``sp`` (with ``hysteresis`` cm), until a
    steady limit cycle of ``min_cycles`` cycles forms (returns it) or ``max_s`` plant seconds
    pass (raises RelayError). The loop goes back to automatic at its old output either way."""
    from hmi_client.analysis.relay import LimitCycle, RelayError, limit_cycle

    exp = Experiment(
        name="relay",
        initial_sp=sp,
        settle_s=settle_s,
        supervisor=Supervisor(enabled=False),
        phases=[Phase(name="relay", setpoints=[sp], hold_s=1.0, training=False)],
    )
    runner = ExperimentRunner(TagClient(conn), exp, out_dir)
    plc = runner.plc
    await plc.connect()
    try:
        await runner.start_clock()
        await plc.write({"lab.episode": 0, "loop1.auto": 1, "loop1.wsp": sp})
        await runner.run_for(settle_s)
        u0 = (await plc.read("loop1.out"))["loop1.out"]
        await plc.write({"loop1.auto": 0, "lab.episode": 1})
        runner.events.emit("relay_start", setpoint=sp, d=d, hysteresis=hysteresis, u0=u0)
        ts: list[float] = []
        es: list[float] = []
        out = u0 + d
        await plc.write({"loop1.out": min(100.0, out)})
        cycle: LimitCycle | None = None
        for k in range(max(1, round(max_s / runner.dt))):
            v = await runner.next_sample()
            e = sp - v["sample.pv"]
            ts.append(k * runner.dt)
            es.append(e)
            want = u0 + d if e > hysteresis else u0 - d if e < -hysteresis else out
            if want != out:
                out = want
                await plc.write({"loop1.out": min(100.0, max(0.0, out))})
            if k % 20 == 0:
                try:
                    cycle = limit_cycle(ts, es, relay_d=d, min_cycles=min_cycles)
                    break
                except RelayError:
                    continue
        runner.events.emit("relay_end", ok=cycle is not None)
        if cycle is None:
            raise RelayError(f"no steady limit cycle within {max_s:g} s of plant time")
        return cycle
    finally:
        with contextlib.suppress(PlcError):
            await plc.write({"loop1.out": u0 if "u0" in locals() else 0.0})
            await plc.write({"loop1.auto": 1, "lab.episode": 0})
            if runner.lockstep and release:
                await plc.write({"lab.hold_at_scan": 0})
        runner.samples.close()
        runner.events.close()
        await plc.close()
