"""``tanklab reproduce``: the paper's study, unattended, through the Modbus path.

A soft-PLC runs as its own process; everything else talks to it over Modbus/TCP exactly as it
would to a real HC900: the HMI's step test (a FOPDT model, and one with a second lag that the
agent's stability check uses), SIMC for each Tc from the FOPDT model, the relay test (slow and
fast rules), the three RL experiments of the paper (kp = 4 and kp = 2 unconstrained, kp = 4
constrained; reward |e| + w du^2; ``seeds`` runs of each), each episode's gains evaluated for
the learning curve, then every final tuning evaluated nominally and under both robustness
conditions. The numbers go to ``results.json``; ``tanklab.report`` turns them into tables,
figures and ``report.md``.
"""

from __future__ import annotations

import asyncio
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pydantic import Field, field_validator

from hc900 import Tuning
from hmi_client.analysis.evaluation import Evaluation
from hmi_client.clock import HOLD, LoopTiming, level_loop_law
from hmi_client.config import PlcConnection
from hmi_client.experiments import (
    CONDITIONS,
    evaluate,
    relay_test,
    run_step_test,
    search_gains,
    trial_history,
)
from hmi_client.tags import TagClient
from labcore import speed
from labcore.speed import Speed
from loopmath.fopdt import StepFit
from loopmath.gain_search import GainSearch
from loopmath.model import LoopModel
from loopmath.oracle import Evaluated, Oracle, feasible_gains, starts_from_models
from loopmath.relay import RelayError, relay_tuning
from loopmath.robust import MAX_OS_PCT
from loopmath.sensitivity import max_sensitivity
from loopmath.tuning_rules import amigo_pid, simc_pi
from rl_agent import meta
from rl_agent.config import AgentConfig, RewardName
from rl_agent.history import EpisodeLog
from rl_agent.session import train_in_lab, training_schedule
from tanklab.parts import free_port, held_plc, wait_for_port
from tanklab.results import (
    FAMILIES,
    CurvePoint,
    HistoryPoint,
    RelayResult,
    SearchResult,
    StudyResults,
    StudyTuning,
    TrainingRun,
)
from tanklab.sweep import FixedTuning, RunConfig, RunSpec, RunTiming, run_sweep, write


class StudyConfig(RunTiming):
    """The ``[reproduce]`` section of lab.toml (env ``TANKLAB_REPRODUCE_*``), overridden by flags;
    the run lengths and the noise are ``RunTiming``'s, as a sweep's."""

    out: Path = Field(default=Path("out/reproduce"), description="directory for the report")
    overwrite: bool = Field(
        default=False, description="replace what a previous study left in out (else refused)"
    )
    speed: Speed = Field(default="max", description="emulator speed: max, or plant s per wall s")
    # One run of each is one draw: with the defaults (s16) a study of one seed said "not
    # reproduced" (its kp = 2 run ran ki away to 0.066: RL's mean IAE 32.8 against relay slow's
    # 29.5), one of three seeds "reproduced" (RL's mean over nine runs 23.2, eight of them 19.5
    # to 23.9). In bench.agent one kp = 2 run in ten (seed 8) runs ki away so.
    seeds: int = Field(default=3, ge=1, le=20, description="runs of each RL experiment")
    seed: int = Field(default=0, ge=0, description="first seed (agent and emulator noise)")
    step_hold_s: float = Field(default=1200.0, gt=0, description="plant s per step-test step")
    tcs: tuple[float, ...] = Field(
        default=(9.21, 15.0, 20.0, 25.0, 30.0), min_length=1, description="SIMC Tc values, s"
    )
    relay_d: float = Field(default=5.0, gt=0, le=50, description="relay amplitude, % output")
    best_budget: int = Field(
        default=80, ge=0, le=500,
        description="evaluations of the best-PID search (the oracle, loopmath.oracle; 0 = "
        "leave it out)",
    )  # fmt: skip
    bo_budget: int = Field(
        default=15, ge=0, le=500,
        description="evaluations of the Bayesian-optimisation peer (0 = leave it out)",
    )  # fmt: skip
    robust_budget: int = Field(
        default=600, ge=0, le=5000,
        description="evaluations of the robust best-PID search (the oracle on the robust merit, "
        "loopmath.robust, on the batched rig: about 10 s; 0 = leave it out)",
    )  # fmt: skip
    max_os: float = Field(
        default=8.0, gt=0, description="overshoot limit of both searches, % of the step"
    )
    curve: bool = Field(
        default=True, description="evaluate every episode's gains for the learning curve"
    )
    plc_port: int = Field(default=0, ge=0, le=65535, description="emulator port (0 = any free)")
    appendix: bool = Field(
        default=False,
        description="the appendix's grid as Ray tasks (tanklab.sweep): RL-1 to RL-10, SIMC, relay",
    )
    pretrained: str | None = Field(
        default="shipped",
        description="the pretrained context tuner of the row 'meta-RL (pretrained)' (shipped: "
        "the package's; a file; none: leave the row out); from kp = 4 and 2, each seed",
    )
    meta_episodes: int = Field(
        default=3, ge=1, le=100, description="training episodes of each pretrained run"
    )

    @field_validator("pretrained")
    @classmethod
    def _none(cls, v: str | None) -> str | None:
        return None if v in (None, "", "none") else v
    address: str | None = Field(default=None, description="Ray cluster (appendix); none: local")
    workers: int | None = Field(default=None, ge=1, description="CPUs of a local Ray (appendix)")

    @field_validator("tcs")
    @classmethod
    def _tcs(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if any(not tc > 0 for tc in v):
            raise ValueError("every Tc must be positive")
        return v


@dataclass(frozen=True)
class RlExperiment:
    key: str
    label: str
    init_kp: float
    constrained: bool
    paper_row: str
    reward: RewardName = "abs_du2"
    setpoints: tuple[float, ...] | None = None  # the constrained schedule's, where not its own
    headline: bool = True  # one of the paper's three RL runs (its nominal "RL" row)


# the pretrained agent's runs (the row "meta-RL (pretrained)"), from the paper's two starts
META_EXPERIMENTS = (
    RlExperiment("meta_kp4", "meta-RL kp=4", 4.0, False, ""),
    RlExperiment("meta_kp2", "meta-RL kp=2", 2.0, False, ""),
)
RL_EXPERIMENTS = (
    RlExperiment("rl_kp4", "RL kp=4", 4.0, False, "RL-2 (kp=4, |e|+0.1du^2)"),
    RlExperiment("rl_kp2", "RL kp=2", 2.0, False, "RL-3 (kp=2, |e|+0.1du^2)"),
    RlExperiment("rl_kp4c", "RL kp=4 constrained", 4.0, True, "RL-8 (kp=4, constrained)"),
)
# The appendix's grid (table:experimentSpecs): rewards, starts, constraint; RL-9 steps 60<->65
# only (it "hits the constraints at each step change"), RL-8 and RL-10 the 65, 60, 63, 60 cycle.
APPENDIX = (
    RlExperiment("rl1", "RL-1", 4.0, False, "RL-1 (kp=4, e^2+0.1du^2)", "sq_du2", headline=False),
    RlExperiment("rl2", "RL-2", 4.0, False, "RL-2 (kp=4, |e|+0.1du^2)"),
    RlExperiment("rl3", "RL-3", 2.0, False, "RL-3 (kp=2, |e|+0.1du^2)"),
    RlExperiment("rl4", "RL-4", 2.0, False, "RL-4 (kp=2, e^2+0.1du^2)", "sq_du2", headline=False),
    RlExperiment("rl5", "RL-5", 4.0, False, "RL-5 (kp=4, hybrid+0.1du^2)", "hybrid_du2",
                 headline=False),
    RlExperiment("rl6", "RL-6", 4.0, False, "RL-6 (kp=4, hybrid)", "hybrid", headline=False),
    RlExperiment("rl7", "RL-7", 2.0, False, "RL-7 (kp=2, hybrid)", "hybrid", headline=False),
    RlExperiment("rl8", "RL-8", 4.0, True, "RL-8 (kp=4, constrained)"),
    RlExperiment("rl9", "RL-9", 4.0, True, "RL-9 (kp=4, hybrid, constrained, 60<->65)", "hybrid",
                 setpoints=(65.0, 60.0), headline=False),
    RlExperiment("rl10", "RL-10", 4.0, True, "RL-10 (kp=4, hybrid, constrained)", "hybrid",
                 headline=False),
)  # fmt: skip
# For the time-left estimate only (it corrects itself as runs finish): plant s per wall s of a
# lockstep run at --speed max on a 2-core machine, the agent's wall s per episode, and the
# plant s a relay test usually takes. Measured on the three-seed study alone on a clean clone
# (909 s): the step tests 667 plant s per wall s, the searches 548, the RL runs 600 (with
# 1.5 s per episode for the agent), the table's evaluations 543; with these the plan comes to
# 926 s. (1000 and 2 s put it at 676 s.) An earlier measurement, of a study with other work
# beside it, took 270 s for the evaluations: the machine's load moves the pace more than
# the phases differ.
LOCKSTEP_PACE, AGENT_S, RELAY_PLANT_S, SEARCH_S = 560.0, 1.5, 600.0, 0.5
RUN_START_S = 10.0  # a Ray task's start-up: its worker, its soft-PLC's process


ROBUST_SEARCH_S = 12.0  # the robust oracle's 600 evaluations on the batch (9 s measured)
RIG_MS_S = 20.0  # the rig's frequency response under the three conditions (20 s measured)


def robust_best_on_batch(budget: int, timing: dict[str, float]) -> tuple[Oracle, float]:
    """The robust oracle (``twotank.best.robust_oracles``) on the batched rig, noise-free, with
    the study's evaluation ``timing``: the privileged reference, as the nominal oracle is over
    Modbus. Its step test is the batch's own; the reference is SIMC Tc = 20 s, its load IAE
    the load step's limit and its IAE under each condition a cap. Returns the search and the
    load limit (cm s)."""
    from twotank import batch
    from twotank.best import quiet, robust_oracles
    from twotank.tank import Tank

    rig = quiet(Tank())
    search = robust_oracles([rig], batch.step_test([rig]), budget, timing=timing)
    return search.oracles[0], search.load_limits[0]


BEST_TRIAL_S = 0.05  # one evaluation of the nominal oracle on the batch (about 20 ms measured)


def best_on_batch(
    starts: list[Tuning], budget: int, max_os: float, timing: dict[str, float], out_dir: Path,
    on_trial: Callable[[Evaluated], None] | None = None,
) -> Oracle:  # fmt: skip
    """The nominal oracle (``loopmath.oracle``) from ``starts`` on the batched rig, noise-free,
    each trial the study's evaluation (its ``timing``) of the paper's sequence: the privileged
    reference, as the robust oracle is. A trial over Modbus took about 2 s (80 of them 154 s
    of a 16.7-minute study); on the batch about 20 ms. Its history is ``out_dir/search.csv``,
    as a search on the PLC writes it."""
    from twotank.best import evaluate_many, quiet
    from twotank.tank import Tank

    rig = [quiet(Tank())]
    oracle = Oracle(budget=budget, max_os=max_os, starts=starts)
    record = trial_history(out_dir, on_trial)
    while not oracle.done:
        g = oracle.ask()
        ((iae, os_pct),) = evaluate_many([(0, g)], rig, timing=timing)
        record(oracle.tell(g, iae, os_pct))
    return oracle


def load_steps_on_batch(tunings: dict[str, StudyTuning]) -> dict[str, float]:
    """Each tuning's load-step IAE (cm s) on the batched rig, noise-free, with its own ktau."""
    from twotank import batch
    from twotank.best import quiet
    from twotank.tank import Tank

    rig = quiet(Tank())
    iaes = batch.load_step([rig] * len(tunings), [t.tuning for t in tunings.values()])
    return dict(zip(tunings, iaes, strict=True))


def rig_ms_on_conditions(
    tunings: dict[str, StudyTuning], dt: float, tf: float
) -> dict[str, dict[str, float]]:
    """Each tuning's Ms on the rig's own sampled frequency response under each of the paper's
    conditions (``plc_emulator.frequency``: sine tests on the soft-PLC's scan, noise-free),
    for the loop as the PLC runs it (sample time ``dt``, derivative filter ``tf``)."""
    from loopmath.sensitivity import controller_response, peak_sensitivity
    from plc_emulator.frequency import CONDITIONS as RIG_CONDITIONS
    from plc_emulator.frequency import rig_responses

    out: dict[str, dict[str, float]] = {n: {} for n in tunings}
    for cond in RIG_CONDITIONS:
        ws, p = rig_responses(cond)
        for n, t in tunings.items():
            c = controller_response(ws, kp=t.kp, ki=t.ki, kd=t.kd, tf=tf, dt=dt)
            out[n][cond] = peak_sensitivity(c * p)
    return out


def _tc_name(tc: float) -> str:
    return f"simc_tc{tc:g}".replace(".", "_")


class StudyProgress:
    """Which run is going and the time left, from the estimated work done and still to do.

    On a terminal a rich progress bar; otherwise one line per run (CI logs, files)."""

    def __init__(self, total: float, runs: int) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.total, self.done, self.runs, self.k = total, 0.0, runs, 0
        self.t0 = time.monotonic()
        self.console = Console(stderr=True)
        self.live = self.console.is_terminal
        self._bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.fields[left]}"),
            TimeElapsedColumn(),
            console=self.console,
            disable=not self.live,
        )
        self._task = self._bar.add_task("tanklab reproduce", total=total, left="")

    def __enter__(self) -> StudyProgress:
        self._bar.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._bar.stop()

    def left_s(self) -> float | None:
        if self.done <= 0:
            return None
        return (time.monotonic() - self.t0) * (self.total - self.done) / self.done

    def _left_text(self) -> str:
        left = self.left_s()
        return "time left: estimating" if left is None else f"about {left / 60:.1f} min left"

    def start(self, name: str) -> None:
        self.k += 1
        text = f"[{self.k}/{self.runs}] {name}"
        self._bar.update(self._task, description=text, left=self._left_text())
        if not self.live:
            el = time.monotonic() - self.t0
            print(f"tanklab reproduce {text} (elapsed {el:.0f} s, {self._left_text()})",
                  file=sys.stderr, flush=True)  # fmt: skip

    def advance(self, work: float) -> None:
        self.done = min(self.total, self.done + work)
        self._bar.update(self._task, completed=self.done, left=self._left_text())


async def _hold_at(plc: TagClient, scan: int, timeout_s: float = 30.0) -> None:
    """Let a held PLC run until its scan count is ``scan`` (``lab.hold_at_scan``), and hold."""
    await plc.write({HOLD: float(scan)})
    deadline = time.monotonic() + timeout_s
    while int((await plc.read("plant.scan_count"))["plant.scan_count"]) < scan:
        if time.monotonic() > deadline:
            raise RuntimeError(f"the PLC did not reach scan {scan} in {timeout_s:g} s")
        await asyncio.sleep(0.005)


async def fresh_rig(
    conn: PlcConnection, *, seed: int, every: int, sp: float, gains: Tuning
) -> None:
    """A held soft-PLC put where an RL run starts from, whatever ran on it before: the noise
    and exploration streams reseeded (``lab.seed``), the rig and both loops at rest at the
    initial level (``lab.reset_rig``), with the run's setpoint, starting gains and ktau in
    force, all in one scan, the first of a level-loop sample, then held. An RL run of the
    study is then a function of its seed and experiment only: what ran before it (the step
    test, the relay, the searches, the other runs) does not move its draws
    (tests/tanklab/test_reproduce.py)."""
    plc = TagClient(conn)
    await plc.connect()
    try:
        scan = int((await plc.read("plant.scan_count"))["plant.scan_count"])
        sample = scan + (-scan) % every  # held here, the next scan is a level-loop sample
        await _hold_at(plc, sample)
        # all land in that one scan: the PLC is held until the next _hold_at
        await plc.write({"lab.seed": float(seed), "lab.reset_rig": 1.0, "loop1.wsp": sp})
        await plc.write_tuning(gains)
        await _hold_at(plc, sample + 1)
    finally:
        await plc.close()


class Study:
    def __init__(self, cfg: StudyConfig, *, python_args: list[str] | None = None) -> None:
        self.cfg = cfg
        self.out = cfg.out
        self.runs_dir = self.out / "runs"
        self.port = cfg.plc_port or free_port()
        self.conn = PlcConnection(port=self.port, timeout_s=10)
        self.model: StepFit | None = None  # the step test's, once it has run
        self.check_model: LoopModel | None = None  # its second-lag model: the agent's check
        self.timing: LoopTiming | None = None  # the level loop's, read after the step test
        self.tuner: meta.ContextTuner | None = None  # the pretrained agent's (ModelFileError now)
        if self.meta_experiments:
            assert cfg.pretrained is not None
            self.tuner, _ = meta.load(None if cfg.pretrained == "shipped" else Path(cfg.pretrained))
        self.plc = held_plc(
            self.port, self.out / "logs" / "plc.log", speed=speed.text(cfg.speed), seed=cfg.seed,
            noise_cm=cfg.noise_cm, extra=python_args or (),
        )  # fmt: skip

    # ----- the plan ------------------------------------------------------------------------
    def _eval_plant_s(self, cond: str = "nominal") -> float:
        extra = self.cfg.perturbed_settle_s if cond != "nominal" else 0.0
        return self.cfg.settle_s + extra + 4 * self.cfg.eval_hold_s

    def _work(self, plant_s: float, episodes: int = 0) -> float:
        """Estimated wall seconds of a run, the unit of the progress display: plant time at the
        emulator's pace plus the agent's updates (about AGENT_S per episode)."""
        pace = (
            LOCKSTEP_PACE if self.cfg.speed == "max" else min(float(self.cfg.speed), LOCKSTEP_PACE)
        )
        return plant_s / pace + episodes * AGENT_S

    @property
    def meta_experiments(self) -> tuple[RlExperiment, ...]:
        """The pretrained agent's runs (not in the appendix: that is the paper's grid)."""
        return META_EXPERIMENTS if self.cfg.pretrained and not self.cfg.appendix else ()

    def tuning_names(self) -> list[str]:
        rl = [f"{e.key}_s{s}" for e in (*self.experiments, *self.meta_experiments)
              for s in self._seeds()]  # fmt: skip
        searches = [n for n, b in (("best", self.cfg.best_budget), ("bo", self.cfg.bo_budget),
                                   ("robust_best", self.cfg.robust_budget)) if b]  # fmt: skip
        return [*rl, *(_tc_name(tc) for tc in self.cfg.tcs), "amigo", "relay_slow", "relay_fast",
                *searches]  # fmt: skip

    @property
    def experiments(self) -> tuple[RlExperiment, ...]:
        return APPENDIX if self.cfg.appendix else RL_EXPERIMENTS

    def _seeds(self) -> range:
        return range(self.cfg.seed, self.cfg.seed + self.cfg.seeds)

    def plan(self) -> tuple[int, float]:
        """(runs, estimated wall seconds) of the study, for the progress display."""
        c = self.cfg
        evals = sum(self._eval_plant_s(cond) for cond in CONDITIONS)  # one tuning's, plant s
        n_rl = len(self.experiments) * c.seeds
        n_fixed = len(c.tcs) + 3  # SIMC for each Tc, AMIGO, the relay's two
        n_search = int(c.best_budget > 0) + int(c.bo_budget > 0)
        searches = (self._work(c.bo_budget * self._eval_plant_s()) + SEARCH_S * c.bo_budget
                    + BEST_TRIAL_S * c.best_budget)  # fmt: skip
        if c.robust_budget:
            n_search += 1
            searches += ROBUST_SEARCH_S
        ident = self._work(c.settle_s + 4 * c.step_hold_s) + self._work(c.settle_s + RELAY_PLANT_S)
        if c.appendix:  # the grid in parallel, each run with its own start-up; then the searches'
            workers = c.workers or os.cpu_count() or 1
            rl = self._work(c.episodes * c.hold_s + evals, c.episodes) + RUN_START_S
            grid = (n_rl * rl + n_fixed * (self._work(evals) + RUN_START_S)) / workers
            work = ident + searches + grid + n_search * self._work(evals) + RIG_MS_S
            return 4 + n_search + n_rl + n_fixed + n_search * len(CONDITIONS), work
        curve = (c.episodes + 1) * self._eval_plant_s() if c.curve else 0.0  # and the start
        rl = self._work(c.episodes * c.hold_s + curve, c.episodes)
        n_meta = len(self.meta_experiments) * c.seeds
        m_curve = (c.meta_episodes + 1) * self._eval_plant_s() if c.curve else 0.0
        meta = self._work(c.meta_episodes * c.hold_s + m_curve, c.meta_episodes)
        work = ident + searches + n_rl * rl + n_meta * meta
        work += self._work(evals) * len(self.tuning_names()) + RIG_MS_S
        return 3 + n_search + n_rl + n_meta + len(self.tuning_names()) * len(CONDITIONS), work

    # ----- running -------------------------------------------------------------------------
    def run(self, on_progress: Callable[[StudyProgress], None] | None = None) -> StudyResults:
        self.out.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        started = datetime.now(UTC).isoformat(timespec="seconds")
        self.plc.start()
        try:
            wait_for_port(self.port, self.plc)
            runs, work = self.plan()
            with StudyProgress(work, runs) as progress:
                if on_progress is not None:
                    on_progress(progress)
                results = asyncio.run(self._run(progress))
        finally:
            rc = self.plc.stop()
        if rc not in (0, None, -15):
            raise RuntimeError(f"the emulator exited with code {rc}:\n{self.plc.tail()}")
        return results.model_copy(
            update={"started": started, "wall_s": round(time.monotonic() - t0, 1)}
        )

    def _check_plc(self) -> None:
        if self.plc.returncode is not None:
            raise RuntimeError(
                f"the emulator exited with code {self.plc.returncode}:\n{self.plc.tail()}"
            )

    async def _run(self, progress: StudyProgress) -> StudyResults:
        c = self.cfg
        conn = self.conn
        tunings: dict[str, StudyTuning] = {}

        progress.start("step test (FOPDT and second-lag models of flow setpoint -> level)")
        model, second = await run_step_test(
            conn, self.runs_dir / "step-test", hold_s=c.step_hold_s, release=False
        )
        progress.advance(self._work(c.settle_s + 4 * c.step_hold_s))
        self.model = model
        # the agent checks each tuning's stability against the model with the second lag, which
        # follows the rig's frequency response where the FOPDT model's delay does not
        self.check_model = second.model
        self.timing = await self._level_loop_law()  # for each tuning's Ms
        for tc in c.tcs:
            r = simc_pi(model.k, model.tau, model.theta, tc)
            tunings[_tc_name(tc)] = self._tuning(
                r.gains, label=f"SIMC Tc={tc:g}", family="simc", tc=tc, kc=r.kc, tau_i=r.tau_i,
                paper_row=f"SIMC Tc={tc:g}",
            )  # fmt: skip

        if model.theta > 0:  # the classical robust baseline: AMIGO aims at Ms 1.4 and loads
            a = amigo_pid(model.k, model.tau, model.theta)
            tunings["amigo"] = self._tuning(
                feasible_gains(a.kp, a.ki, a.kd), label="AMIGO (FOPDT model)", family="amigo"
            )
        self._check_plc()
        progress.start("relay test (Accutune-style limit cycle)")
        try:
            cycle = await relay_test(
                conn, self.runs_dir / "relay", d=c.relay_d, settle_s=c.settle_s, release=False
            )
            relay = RelayResult(ku=cycle.ku, pu_s=cycle.period_s, amplitude=cycle.amplitude,
                                d=c.relay_d, cycles=cycle.cycles)  # fmt: skip
            for mode in ("slow", "fast"):
                tunings[f"relay_{mode}"] = self._tuning(
                    relay_tuning(cycle, mode), label=f"relay {mode}", family="relay", mode=mode,
                    paper_row="Accutune III slow" if mode == "slow" else None,
                )  # fmt: skip
        except RelayError as exc:
            relay = RelayResult(error=str(exc))
        progress.advance(self._work(c.settle_s + RELAY_PLANT_S))

        searches: dict[str, SearchResult] = {}
        simc20 = simc_pi(model.k, model.tau, model.theta, 20.0).gains
        for key, budget in (("best", c.best_budget), ("bo", c.bo_budget)):
            if not budget:
                continue
            self._check_plc()
            label = "best PID (oracle)" if key == "best" else f"BO ({budget} evaluations)"
            how = ("direct search from the model's optima, on the batched rig" if key == "best"
                   else "Bayesian optimisation")  # fmt: skip
            progress.start(f"{label}: {how}, {budget} evaluations")

            def on_trial(_: object, key: str = key) -> None:
                progress.advance(BEST_TRIAL_S if key == "best"
                                 else self._work(self._eval_plant_s()) + SEARCH_S)  # fmt: skip

            out = self.runs_dir / "search" / key
            gs: GainSearch | Oracle
            if key == "best":
                async with TagClient(conn) as plc:  # the output's room to move, at rest
                    rest = (await plc.read("loop1.out"))["loop1.out"]
                starts = [*starts_from_models(model, second, max_os=c.max_os, out_pct=rest), simc20]
                timing = {"hold_s": c.eval_hold_s, "settle_s": c.settle_s}
                gs = await asyncio.to_thread(
                    best_on_batch, starts, budget, c.max_os, timing, out, on_trial
                )
            else:
                gs = await search_gains(
                    conn, out, budget=budget, max_os=c.max_os, seed=c.seed, start=[simc20],
                    hold_s=c.eval_hold_s, settle_s=c.settle_s, release=False, on_trial=on_trial,
                )  # fmt: skip
            b = gs.best
            searches[key] = SearchResult(budget=budget, max_os=c.max_os, best_trial=b.number,
                                         feasible=b.feasible, trials=[t.as_dict() for t in gs.trials])  # fmt: skip
            tunings[key] = self._tuning(
                b.gains, label=label, family="best" if key == "best" else "bo"
            )

        load_limit: float | None = None
        if c.robust_budget:
            progress.start(f"robust best PID (oracle --robust, on the batched rig): "
                           f"{c.robust_budget} evaluations")  # fmt: skip
            timing = {"hold_s": c.eval_hold_s, "settle_s": c.settle_s,
                      "perturbed_settle_s": c.perturbed_settle_s}  # fmt: skip
            found, load_limit = await asyncio.to_thread(
                robust_best_on_batch, c.robust_budget, timing
            )
            b = found.best
            searches["robust_best"] = SearchResult(
                budget=c.robust_budget, max_os=MAX_OS_PCT["nominal"], best_trial=b.number,
                feasible=b.feasible, trials=[t.as_dict() for t in found.trials],
            )  # fmt: skip
            tunings["robust_best"] = self._tuning(
                b.gains, label="robust best PID (oracle --robust)", family="robust_best"
            )
            progress.advance(ROBUST_SEARCH_S)

        training: dict[str, TrainingRun] = {}
        evaluations: dict[str, dict[str, Evaluation]] = {}
        if c.appendix:  # the grid on Ray; the searches stay on this PLC
            grid = {n: t for n, t in tunings.items() if t.family in ("simc", "amigo", "relay")}
            training, evaluations = await self._appendix_on_ray(grid, progress)
        for exp in () if c.appendix else RL_EXPERIMENTS:
            for seed in self._seeds():
                self._check_plc()
                name = f"{exp.key}_s{seed}"
                progress.start(f"{exp.label}, seed {seed}: {c.episodes} episodes")
                training[name] = await self._train(exp, seed, progress)
        tuner = self.tuner
        for exp in self.meta_experiments:
            assert tuner is not None
            for seed in self._seeds():
                self._check_plc()
                name = f"{exp.key}_s{seed}"
                progress.start(f"{exp.label} (pretrained), seed {seed}: {c.meta_episodes} episodes")
                run = await self._train(exp, seed, progress, tuner=tuner, episodes=c.meta_episodes)
                training[name] = run
                last = run.history[-1]
                tunings[name] = self._tuning(
                    last.tuning, own_ktau=True,
                    label=f"meta-RL (pretrained), {c.meta_episodes} episodes, kp={exp.init_kp:g} "
                    f"(seed {seed})", family="meta", experiment=exp.key, seed=seed,
                    episodes=c.meta_episodes,
                )  # fmt: skip
        for exp in self.experiments:
            for seed in self._seeds():
                last = training[f"{exp.key}_s{seed}"].history[-1]
                tunings[f"{exp.key}_s{seed}"] = self._tuning(
                    last.tuning, own_ktau=True,
                    label=f"{exp.label} (seed {seed})", family="rl" if exp.headline else "rl_grid",
                    experiment=exp.key, seed=seed, paper_row=exp.paper_row,
                )  # fmt: skip

        for name, t in tunings.items():
            if name in evaluations:  # evaluated in its run on Ray
                continue
            evaluations[name] = {}
            for cond in CONDITIONS:
                self._check_plc()
                progress.start(f"evaluate {t.label}, {cond}")
                evaluations[name][cond] = await self._evaluate(name, t, cond)
                progress.advance(self._work(self._eval_plant_s(cond)))
        # the paper's order, then the peers
        tunings = dict(sorted(tunings.items(), key=lambda kv: FAMILIES.index(kv[1].family)))
        load = await asyncio.to_thread(load_steps_on_batch, tunings)
        assert self.timing is not None, "the loop's timing is read after the step test"
        progress.start("each tuning's Ms on the rig's own frequency response, per condition")
        rig_ms = await asyncio.to_thread(
            rig_ms_on_conditions, tunings, self.timing.dt, self.timing.tf
        )
        progress.advance(RIG_MS_S)
        return StudyResults(
            config=c.model_dump(mode="json"),
            model=model,
            check_model=second,
            relay=relay,
            searches=searches,
            tunings=tunings,
            evaluations={n: evaluations[n] for n in tunings},
            training=training,
            load=load,
            load_limit=load_limit,
            rig_ms=rig_ms,
            data=str(self.runs_dir),
        )

    def _tuning(self, g: Tuning, *, own_ktau: bool = False, **about: Any) -> StudyTuning:
        """A tuning with both forms of its gains and its Ms against the fitted models (the
        FOPDT one, as the paper's Ms; the second-lag one, as the agent's check); with
        ``own_ktau`` (an agent's), its ktau is recorded as its own, else it runs the PLC's."""
        m, timing = self.model, self.timing
        assert m is not None, "the step test runs first"
        assert timing is not None, "the loop's timing is read after the step test"
        dt, _, tf = timing
        ms = max_sensitivity(
            kp=g.kp, ki=g.ki, kd=g.kd, k=m.k, tau=m.tau, theta=m.theta, dt=dt, tf=tf
        )
        c = self.check_model
        ms_check = None if c is None else max_sensitivity(
            kp=g.kp, ki=g.ki, kd=g.kd, **c.plant_kwargs(), dt=dt, tf=tf,
        )  # fmt: skip
        return StudyTuning(kp=g.kp, ki=g.ki, kd=g.kd, ktau=g.ktau if own_ktau else None,
                           **g.to_hc900().model_dump(),
                           ms=ms, ms_check=ms_check, **about)  # fmt: skip

    async def _train(
        self, exp: RlExperiment, seed: int, progress: StudyProgress, *,
        tuner: meta.ContextTuner | None = None, episodes: int | None = None,
    ) -> TrainingRun:  # fmt: skip
        c = self.cfg
        n_ep = c.episodes if episodes is None else episodes
        d = self.runs_dir / "training" / f"{exp.key}_s{seed}"
        m = self.check_model
        assert m is not None, "the step test runs first"
        cfg = AgentConfig(seed=seed, init_kp=exp.init_kp, constrained=exp.constrained, model=m)
        logs: list[EpisodeLog] = []
        assert self.timing is not None, "the loop's timing is read after the step test"
        kp0, ki0, kd0, ktau0 = cfg.initial_gains
        rest = training_schedule(n_ep, constrained=exp.constrained).initial_sp
        await fresh_rig(self.conn, seed=seed, every=self.timing.every, sp=rest,
                        gains=Tuning(kp=kp0, ki=ki0, kd=kd0, ktau=ktau0))  # fmt: skip

        def on_episode(h: EpisodeLog) -> None:
            logs.append(h)
            progress.advance(self._work(c.hold_s, 1))

        await train_in_lab(conn=self.conn, cfg=cfg, data_dir=d / "data", episodes=n_ep,
                           hold_s=c.hold_s, on_episode=on_episode, release=False, tuner=tuner)  # fmt: skip
        history = [HistoryPoint(episode=0, kp=kp0, ki=ki0, kd=kd0, ktau=ktau0)]
        history += [
            HistoryPoint(episode=h.episode, kp=h.kp, ki=h.ki, kd=h.kd, ktau=h.ktau, ret=h.ret,
                         iae=h.iae, compute_s=h.compute_s)
            for h in logs
        ]  # fmt: skip
        curve: list[CurvePoint] = []
        if c.curve:
            for h in history:
                r = await evaluate(self.conn, h.tuning,
                                   d / "curve" / f"episode-{h.episode:03d}",
                                   hold_s=c.eval_hold_s, settle_s=c.settle_s, release=False)  # fmt: skip
                curve.append(CurvePoint(episode=h.episode, **r.average.as_dict()))
                progress.advance(self._work(self._eval_plant_s()))
        return TrainingRun(experiment=exp.key, label=exp.label, seed=seed, history=history,
                           curve=curve, data_dir=str(d / "data"))  # fmt: skip

    async def _appendix_on_ray(
        self, fixed: dict[str, StudyTuning], progress: StudyProgress
    ) -> tuple[dict[str, TrainingRun], dict[str, dict[str, Evaluation]]]:
        """The appendix's grid as Ray tasks (``tanklab.sweep``), each with a soft-PLC of its own:
        RL-1 to RL-10 (each seed's trained and then evaluated on its PLC, seeded with the run's
        seed) and the ``fixed`` tunings (SIMC for each Tc, the relay's: evaluated on a PLC seeded
        as this one). Every run is evaluated under each condition. The study's PLC waits, held."""
        c, model = self.cfg, self.check_model
        assert model is not None, "the step test runs first"
        judged = {"conditions": tuple(CONDITIONS), **c.timing()}
        names = [f"{e.key}_s{seed}" for e in APPENDIX for seed in self._seeds()]
        specs = [
            RunSpec(config=RunConfig(init_kp=e.init_kp, reward=e.reward, constrained=e.constrained,
                                     setpoints=e.setpoints, label=e.label),
                    seed=seed, model=model, **judged)
            for e in APPENDIX for seed in self._seeds()
        ]  # fmt: skip
        for name, t in fixed.items():  # the shortest last: they fill the workers' tails
            gains = FixedTuning(label=t.label, key=name, tuning=t.tuning)
            specs.append(RunSpec(config=gains, seed=c.seed, **judged))
            names.append(name)
        where = f"the Ray cluster at {c.address}" if c.address else "a local Ray"
        progress.start(f"the appendix's runs: {len(APPENDIX) * c.seeds} RL and {len(fixed)} "
                       f"fixed tunings on {where}")  # fmt: skip
        workers = c.workers or os.cpu_count() or 1
        evals = self._work(sum(self._eval_plant_s(cond) for cond in CONDITIONS))
        per_rl = (self._work(c.episodes * c.hold_s, c.episodes) + evals + RUN_START_S) / workers
        per_fixed = (evals + RUN_START_S) / workers

        def ended(entry: dict[str, Any]) -> None:
            progress.advance(per_fixed if entry["config"]["kind"] == "fixed" else per_rl)

        def say(text: str) -> None:  # the sweep's line, with the study's time left
            progress.start(text.removeprefix("tanklab sweep ").split(" (elapsed")[0])

        sweep_dir = self.runs_dir / "appendix"
        t0 = time.monotonic()
        entries = await asyncio.to_thread(
            run_sweep, specs, sweep_dir, address=c.address, workers=c.workers, say=say,
            on_entry=ended,
        )  # fmt: skip
        about = {"study": str(self.out), "wall_s": round(time.monotonic() - t0, 1)}
        write(sweep_dir, entries, about=about)  # the grid's own sweep.json and report.md
        training: dict[str, TrainingRun] = {}
        evaluations: dict[str, dict[str, Evaluation]] = {}
        for name, spec, entry in zip(names, specs, entries, strict=True):
            evaluations[name] = {
                cond: Evaluation.model_validate(ev) for cond, ev in entry["evaluations"].items()
            }
            if isinstance(spec.config, RunConfig):
                training[name] = TrainingRun(
                    experiment=name.rsplit("_s", 1)[0], label=spec.config.label, seed=spec.seed,
                    curve=[], history=[HistoryPoint.model_validate(h) for h in entry["history"]],
                    data_dir=str(Path(entry["data"]) / "data"),
                )  # fmt: skip
        return training, evaluations

    async def _level_loop_law(self) -> LoopTiming:
        """The level loop's sample time and Tf as the PLC runs them (for the Ms column)."""
        plc = TagClient(self.conn)
        await plc.connect()
        try:
            return await level_loop_law(plc)
        finally:
            await plc.close()

    async def _evaluate(self, name: str, t: StudyTuning, cond: str) -> Evaluation:
        return await evaluate(self.conn, t.tuning,
                              self.runs_dir / "evaluation" / name / cond, condition=cond,
                              hold_s=self.cfg.eval_hold_s, settle_s=self.cfg.settle_s,
                              perturbed_settle_s=self.cfg.perturbed_settle_s, release=False)  # fmt: skip
