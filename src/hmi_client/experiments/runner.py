"""The experiment runner: one session on the PLC that runs a schedule and records every sample.

``async with ExperimentRunner(...) as runner`` is the session: entering connects, starts the
sample clock (lockstep against the emulator) and marks the start in ``events.jsonl``; leaving
restores what the run changed (``lab.episode`` 0, the plant released unless ``release`` is off),
closes the files and the connection, whatever happened in between. :meth:`run` is that session
around the schedule. Every level-loop sample is recorded (``hmi_client.data``) with its episode
id; ``events.jsonl`` marks episode starts and ends, fallbacks and waits.

Phases are of three kinds: setpoint steps (closed loop, under the supervisor), open-loop
output steps, and a relay test. The last two put loop 1 in manual and restore its output and
automatic after them, the same way. A schedule that waits for an agent's gains follows the
episode protocol (``hmi_client.episodes``), and with ``resume`` continues after a restart.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import structlog

from hc900 import LoopTags
from hc900.errors import ValueOutOfRange
from hc900.sample import LevelSample
from hmi_client import data, episodes
from hmi_client.clock import ClockError, SampleClock
from hmi_client.errors import OutputInUse, PlcError, ProcedureError, TagError
from hmi_client.experiments.schema import Experiment, ExperimentError, Perturbation, Phase
from hmi_client.experiments.supervisor import EpisodeWatch, Settling
from hmi_client.recorder import SampleLog
from hmi_client.tags import TagClient
from loopmath.oracle import feasible_gains
from loopmath.relay import LimitCycle, RelayError, limit_cycle

log = structlog.get_logger("hmi_client")


class _Stopped(Exception):
    """The operator stopped the run (Ctrl-C / SIGTERM)."""


class SineAborted(ProcedureError):
    """A sensitivity test's sine stopped: the PV left its band or the output met a limit."""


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
    relay: LimitCycle | None = None  # what a relay phase found


@dataclass
class Progress:
    """What the progress display shows."""

    episode: int
    total: int
    phase: str
    setpoint: float | None
    plant_s_left: float
    iae: float


def _episodes_in(phase: Phase) -> int:
    return len(phase.setpoints or phase.output_steps) * phase.cycles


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
        if not resume and (previous := data.run_files(out_dir)):
            names = ", ".join(p.name for p in previous[:3]) + (", ..." if len(previous) > 3 else "")
            raise OutputInUse(
                f"{out_dir} holds a previous run ({names}), which a new run there would be read "
                "with: record elsewhere or remove it (hmi-client run --resume continues it)"
            )
        self.plc = plc
        self.exp = exp
        self.supervisor = exp.supervisor  # its limits in cm once the run starts (_begin)
        self.out_dir = out_dir
        self.samples = SampleLog(out_dir)
        self.events = data.EventLog(out_dir)
        self.clock = SampleClock(plc, self.samples)
        self.on_progress = on_progress
        self.episode = first_episode - 1
        self.resume = resume  # continue the schedule from the events in out_dir
        self.link = episodes.HmiLink(plc, guard=self.clock.same_plc)
        self._skip = 0
        self.resumed_done = 0  # episodes of the schedule a resumed run found done
        self._resumed_after = 0
        self.total = sum(_episodes_in(p) for p in exp.phases)
        self.summary = RunSummary(exp.name, self.samples.path)
        self._stop: asyncio.Event | None = None
        self._t0 = 0.0

    # ----- the sample clock ---------------------------------------------------------------
    @property
    def dt(self) -> float:
        """Level-loop sample time, s (known once the session has started)."""
        return self.clock.dt

    @property
    def lockstep(self) -> bool:
        return self.clock.lockstep

    async def next_sample(self) -> LevelSample:
        """The next level-loop sample (recorded before it is returned)."""
        return await self.clock.next_sample()

    async def run_for(
        self, plant_s: float, on_sample: Callable[[LevelSample], bool] | None = None
    ) -> None:
        """Samples for ``plant_s`` plant seconds, or until ``on_sample`` returns True."""
        for _ in range(max(1, round(plant_s / self.dt))):
            self._check_stop()
            s = await self.next_sample()
            if on_sample is not None and on_sample(s):
                return

    def _check_stop(self) -> None:
        if self._stop is not None and self._stop.is_set():
            raise _Stopped

    # ----- the session --------------------------------------------------------------------
    async def __aenter__(self) -> ExperimentRunner:
        self._t0 = time.monotonic()
        await self.plc.connect()
        try:
            await self._begin()
        except BaseException:
            await self._end()
            raise
        return self

    async def __aexit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self._end()

    async def _begin(self) -> None:
        exp = self.exp
        # the supervisor's limits left out are fractions of the level span, from the map
        self.supervisor = exp.supervisor.for_span(self.plc.map.pv_span("loop1"))
        # every setpoint within the map's range before anything is sent (TagError naming it)
        wsp = self.plc.tag("loop1.wsp")
        for sp in sorted({exp.initial_sp, *(x for ph in exp.phases for x in ph.setpoints)}):
            try:
                wsp.check(sp)
            except ValueOutOfRange as e:
                raise TagError(f"setpoint {sp:g}: {e}") from e
        try:
            await self.clock.start(exp.lockstep)
        except ClockError as e:
            raise ExperimentError(str(e)) from e
        self.summary.lockstep = self.lockstep
        if "lab.explore_pct" in self.plc.map and not any(p.training for p in exp.phases):
            # an agent's exploration steps are for its training episodes: whatever an agent
            # left on, an evaluation, a step test or a relay test runs the plain law
            await self.plc.write({"lab.explore_pct": 0.0})
        if exp.wait_for_gains and (missing := self.link.missing()):
            raise ExperimentError(
                f"the schedule waits for an agent, but the PLC's map has no {', '.join(missing)}"
            )
        start = episodes.resume_point(self.out_dir, exp.name) if self.resume else None
        if start is not None:
            self.episode = start.next_episode - 1
            self._skip = self.resumed_done = start.done
            self._resumed_after = start.last_training
        self.events.emit(
            episodes.EXPERIMENT_START,
            name=exp.name,
            lockstep=self.lockstep,
            episodes=self.total,
            data_file=self.samples.path.name,
            pv_span=list(self.plc.map.pv_span("loop1")),
            resumed=start is not None,
            done=0 if start is None else start.done,
        )
        for ep in start.cut if start is not None else ():
            self.events.emit(episodes.EPISODE_DISCARDED, episode=ep, reason="cut by a restart")
            log.warning("episode_discarded", episode=ep, reason="cut by a restart")

    async def _end(self) -> None:
        with contextlib.suppress(PlcError):
            await self.plc.write({"lab.episode": 0})
            if self.exp.release:
                await self.clock.release()  # let the plant run freely again
        self.samples.close()
        self.summary.wall_s = time.monotonic() - self._t0
        self.events.emit(
            "experiment_end",
            name=self.exp.name,
            episodes=len(self.summary.episodes),
            fallbacks=self.summary.fallbacks,
            wall_s=self.summary.wall_s,
        )
        self.events.close()
        await self.plc.close()

    # ----- the schedule -------------------------------------------------------------------
    async def run(self, stop: asyncio.Event | None = None) -> RunSummary:
        """The session around the whole schedule; its summary (also when stopped)."""
        self._stop = stop
        async with self:
            try:
                await self._schedule()
            except _Stopped:
                self.events.emit("experiment_stopped", episode=self.episode)
                log.warning("experiment_stopped", episode=self.episode)
            except PlcError as exc:  # a resumed run discards the episode this cut
                self.events.emit("experiment_failed", episode=self.episode, error=str(exc))
                raise
        return self.summary

    async def _schedule(self) -> None:
        exp = self.exp
        if self.resumed_done and self._skip >= self.total:
            last = self._resumed_after
            if not (exp.wait_for_gains and last and not await self.link.answered(last)):
                # killed after its last episode (and, if it waits for one, the agent's answer):
                # nothing to run, and no agent to meet (compose's has exited by now)
                self.events.emit("schedule_done", done=self.resumed_done)
                log.info("schedule_done", done=self.resumed_done)
                return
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
            await self.plc.write_tuning(exp.gains)
        if exp.wait_for_gains:
            await self._meet_agent()
        await self.plc.write({"lab.episode": 0, "loop1.auto": 1, "loop1.wsp": exp.initial_sp})
        if exp.settle_s > 0:
            await self.run_for(exp.settle_s)
        for phase in exp.phases:
            await self._run_phase(phase)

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
        if p.valve_factor is not None:
            valve = (await self.plc.read("plant.outflow_valve_pct"))["plant.outflow_valve_pct"]
            want["plant.outflow_valve_pct"] = min(100.0, valve * p.valve_factor)
        if not want:
            return {}
        before = await self.plc.read(*want)
        await self.plc.write(want)
        self.events.emit("perturbation", **want)
        return before

    async def _run_phase(self, phase: Phase) -> None:
        n = _episodes_in(phase)
        if self._skip >= n:  # resumed past this phase
            self._skip -= n
            return
        restore = await self._apply(phase.perturb)
        if phase.retune is not None:
            await self._retune(phase.retune)
        self.events.emit("phase_start", phase=phase.name)
        try:
            if phase.settle_s > 0:
                await self.run_for(phase.settle_s)
            if phase.output_steps or phase.relay is not None:
                await self._manual(phase)
            elif phase.sine is not None:
                if not self._skip_episode():
                    await self._sine(phase)
            else:
                for _ in range(phase.cycles):
                    for sp in phase.setpoints:
                        if self._skip_episode():
                            continue
                        self.summary.episodes.append(await self._episode(phase, sp))
                        if phase.training and self.exp.wait_for_gains:
                            await self._wait_for_gains()
        finally:
            if restore:
                with contextlib.suppress(PlcError):
                    await self.plc.write(restore)
                    self.events.emit("perturbation_undone", **restore)

    async def _retune(self, factors: tuple[float, float, float]) -> None:
        """An operator's retune: the gains in force times ``factors``, as the HC900 holds them."""
        tags = LoopTags.named("loop1")
        now = await self.plc.read_tuning(loop=tags.n)
        kp, ki, kd = (g * f for g, f in zip((now.kp, now.ki, now.kd), factors, strict=True))
        new = feasible_gains(kp, ki, kd)
        await self.plc.write_tuning(new)
        self.events.emit("retune", **{f"{k}_before": v for k, v in now.model_dump().items()},
                         **new.model_dump())  # fmt: skip

    def _progress(self, phase: str, sp: float | None, left_s: float, iae: float) -> None:
        if self.on_progress is not None:
            self.on_progress(Progress(self.episode, self.total, phase, sp, left_s, iae))

    async def _start_episode(
        self, phase: Phase, writes: dict[str, float], **what: float
    ) -> tuple[int, int]:
        """A new episode: its id written to the PLC with ``writes``, marked in the events; its id
        and first scan."""
        self.episode += 1
        await self.plc.write({"lab.episode": self.episode, **writes})
        start = self.clock.scan + self.clock.every
        self.events.emit(
            episodes.EPISODE_START,
            episode=self.episode,
            phase=phase.name,
            scan=start,
            training=phase.training,
            **what,
        )
        return self.episode, start

    async def _episode(self, phase: Phase, sp: float) -> EpisodeResult:
        ep, start_scan = await self._start_episode(phase, {"loop1.wsp": sp}, setpoint=sp)
        watch = EpisodeWatch(self.supervisor, sp)
        n = max(1, round(phase.hold_s / self.dt))
        iae = 0.0
        reason: str | None = None
        for k in range(n):
            self._check_stop()
            s = await self.next_sample()
            iae += abs(s.sp - s.pv) * self.dt
            if (reason := watch.observe(s)) is not None:
                break
            if k % 10 == 0 or k == n - 1:
                self._progress(phase.name, sp, (n - k - 1) * self.dt, iae)
        end_scan = self.clock.scan
        if reason is None and self.clock.last is not None:
            reason = watch.at_end(self.clock.last)
        if reason is not None:
            self.summary.fallbacks += 1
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
        log.warning("supervisor_fallback", episode=ep, reason=reason)
        await self.plc.write({"lab.episode": 0, "lab.fallback": 1, "loop1.wsp": sp})
        self.events.emit("fallback", episode=ep, reason=reason)
        settling = Settling(self.supervisor, self.dt)
        await self.run_for(self.supervisor.settle_timeout_s, settling.observe)
        self.events.emit("settled", episode=ep, ok=settling.settled, scan=self.clock.scan)

    # ----- loop 1 in manual: open-loop steps, the relay test ------------------------------
    async def _manual(self, phase: Phase) -> None:
        u0 = (await self.plc.read("loop1.out"))["loop1.out"]
        await self.plc.write({"loop1.auto": 0})
        try:
            if phase.relay is not None:
                await self._relay(phase, u0)
            else:
                await self._output_steps(phase, u0)
        finally:
            with contextlib.suppress(PlcError):
                await self.plc.write({"loop1.out": u0})
                await self.plc.write({"loop1.auto": 1})

    async def _output_steps(self, phase: Phase, u0: float) -> None:
        for _ in range(phase.cycles):
            for du in phase.output_steps:
                if self._skip_episode():
                    continue
                out = min(100.0, max(0.0, u0 + du))
                ep, start = await self._start_episode(phase, {"loop1.out": out}, output=out)
                await self.run_for(phase.hold_s)
                self._progress(phase.name, None, 0.0, 0.0)
                end = self.clock.scan
                self.events.emit(
                    episodes.EPISODE_END, episode=ep, scan=end, iae=0.0, fallback=None,
                    training=False,
                )  # fmt: skip
                self.summary.episodes.append(
                    EpisodeResult(ep, phase.name, None, out, start, end, 0.0, None, False)
                )

    async def _relay(self, phase: Phase, u0: float) -> None:
        """Switch the output about u0 as the level crosses the setpoint, until a steady limit
        cycle forms (``summary.relay``) or the test's time runs out (RelayError)."""
        r = phase.relay
        assert r is not None
        sp = phase.setpoints[0]
        ep, start = await self._start_episode(phase, {}, setpoint=sp)
        self.events.emit("relay_start", setpoint=sp, d=r.d, hysteresis=r.hysteresis, u0=u0)
        ts: list[float] = []
        es: list[float] = []
        out = u0 + r.d
        await self.plc.write({"loop1.out": min(100.0, out)})
        cycle: LimitCycle | None = None
        for k in range(max(1, round(r.max_s / self.dt))):
            self._check_stop()
            s = await self.next_sample()
            e = sp - s.pv
            ts.append(k * self.dt)
            es.append(e)
            want = u0 + r.d if e > r.hysteresis else u0 - r.d if e < -r.hysteresis else out
            if want != out:
                out = want
                await self.plc.write({"loop1.out": min(100.0, max(0.0, out))})
            if k % 20 == 0:
                try:
                    cycle = limit_cycle(ts, es, relay_d=r.d, min_cycles=r.min_cycles)
                    break
                except RelayError:
                    continue
        self.events.emit("relay_end", ok=cycle is not None)
        end = self.clock.scan
        self.events.emit(
            episodes.EPISODE_END, episode=ep, scan=end, iae=0.0, fallback=None, training=False
        )
        if cycle is None:
            raise RelayError(f"no steady limit cycle within {r.max_s:g} s of plant time")
        self.summary.relay = cycle
        self.summary.episodes.append(
            EpisodeResult(ep, phase.name, sp, None, start, end, 0.0, None, False)
        )

    # ----- loop 1 in automatic, its setpoint a sine ----------------------------------------
    async def _sine(self, phase: Phase) -> None:
        """The setpoint a sine about the phase's setpoint, written before each sample, for
        whole periods; stopped (SineAborted, the setpoint restored) if the PV leaves the band or
        the output meets a limit."""
        sn = phase.sine
        assert sn is not None
        sp = phase.setpoints[0]
        wsp = self.plc.tag("loop1.wsp")
        for x in (sp - sn.amplitude, sp + sn.amplitude):
            try:
                wsp.check(x)
            except ValueOutOfRange as e:
                raise TagError(f"the sine about {sp:g} reaches {x:g}: {e}") from e
        limits = [t for t in ("loop1.out_lo", "loop1.out_hi") if t in self.plc.map]
        got = await self.plc.read(*limits) if limits else {}
        out_lo, out_hi = got.get("loop1.out_lo", 0.0), got.get("loop1.out_hi", 100.0)
        per = max(4, round(2 * math.pi / (sn.w * self.dt)))
        ep, start = await self._start_episode(phase, {"loop1.wsp": sp}, setpoint=sp)
        self.events.emit("sine_start", episode=ep, w=sn.w, amplitude=sn.amplitude,
                         band=sn.band, samples_per_period=per)  # fmt: skip
        reason = None
        try:
            for k in range(per * (sn.settle_periods + sn.periods)):
                self._check_stop()
                await self.plc.write({"loop1.wsp": sp + sn.amplitude * math.sin(sn.w * k * self.dt)})
                s = await self.next_sample()
                if abs(s.pv - sp) > sn.band:
                    reason = f"the PV left the band: |{s.pv:.3f} - {sp:g}| > {sn.band:g}"
                elif s.out <= out_lo or s.out >= out_hi:
                    reason = f"the output reached its limit ({s.out:.2f} %)"
                if reason is not None:
                    break
                if k % 20 == 0:
                    self._progress(phase.name, sp, 0.0, 0.0)
        finally:
            with contextlib.suppress(PlcError):
                await self.plc.write({"loop1.wsp": sp})
        end = self.clock.scan
        self.events.emit("sine_end", episode=ep, ok=reason is None, reason=reason)
        self.events.emit(
            episodes.EPISODE_END, episode=ep, scan=end, iae=0.0, fallback=None, training=False
        )
        if reason is not None:
            raise SineAborted(f"sensitivity test stopped at {sn.w:.4g} rad/s: {reason}; the "
                              f"setpoint is back at {sp:g}")  # fmt: skip
        self.summary.episodes.append(
            EpisodeResult(ep, phase.name, sp, None, start, end, 0.0, None, False)
        )

    # ----- the episode protocol -----------------------------------------------------------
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
