"""The study's results, typed: what ``tanklab.study`` returns and ``tanklab.report`` reads.

Frozen models, so a result cannot change after the run that produced it; their JSON dump
(``StudyResults.model_dump(mode="json", by_alias=True)``) is the results part of
``results.json``, beside the report's tables and verdict. The per-evaluation models
(``Evaluation``, ``Metrics``) are the HMI's, which runs the evaluations.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from hc900 import Tuning
from hmi_client.analysis.evaluation import Evaluation, Metrics
from loopmath.fopdt import StepFit

# rl: the paper's three headline runs (its nominal "RL" row); rl_grid: the appendix's others
# best: the oracle on the nominal evaluation; robust_best: on the robust merit (loopmath.robust)
# amigo: the classical robust baseline (AMIGO PID from the FOPDT model, Ms about 1.4)
Family = Literal["rl", "meta", "rl_grid", "simc", "amigo", "relay", "bo", "best", "robust_best"]
FAMILIES: tuple[Family, ...] = (
    "rl", "meta", "rl_grid", "simc", "amigo", "relay", "bo", "best", "robust_best"
)  # report order  # fmt: skip


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", populate_by_name=True)


class StudyTuning(_Frozen):
    """One tuning the study compares: its gains (both forms), where it came from, its Ms."""

    label: str
    family: Family
    paper_row: str | None = None  # the paper's row it stands beside
    kp: float
    ki: float  # 1/s
    kd: float  # s
    ktau: float | None = None  # the agent's anti-windup gain (else the PLC's default)
    gain: float  # the HC900's Gain, Reset (repeats/min), Rate (min)
    reset: float
    rate: float
    ms: float  # max sensitivity against the fitted model, for the loop as the PLC runs it
    # the same against the second-lag model, the agent's stability check (its wall is
    # AgentConfig.max_ms); None in results written before it was recorded
    ms_check: float | None = None
    # where it came from, by family
    tc: float | None = None  # simc: the closed-loop time constant, s
    kc: float | None = None  # simc: the PI's gain
    tau_i: float | None = None  # simc: integral time, s
    mode: Literal["slow", "fast"] | None = None  # relay: the rule
    experiment: str | None = None  # rl: which of the paper's experiments
    seed: int | None = None  # rl
    episodes: int | None = None  # meta: the episodes the pretrained agent had

    @property
    def tuning(self) -> Tuning:
        """What the PLC runs: its gains, with its ktau or the PLC's default."""
        return Tuning(kp=self.kp, ki=self.ki, kd=self.kd,
                      **({} if self.ktau is None else {"ktau": self.ktau}))  # fmt: skip


class HistoryPoint(_Frozen):
    """The actor's gains after an episode (episode 0: the start), and what it learnt from."""

    episode: int
    kp: float
    ki: float
    kd: float
    ktau: float
    ret: float | None = Field(default=None, alias="return")  # sum of rewards (None at start)
    iae: float | None = None  # the training episode's IAE, cm*s
    compute_s: float | None = None

    @property
    def tuning(self) -> Tuning:
        return Tuning(kp=self.kp, ki=self.ki, kd=self.kd, ktau=self.ktau)


class CurvePoint(Metrics):
    """The evaluation of one episode's gains (the learning curve)."""

    episode: int


class TrainingRun(_Frozen):
    experiment: str
    label: str
    seed: int
    history: list[HistoryPoint]  # from episode 0, the starting gains
    curve: list[CurvePoint]  # empty unless the study evaluates every episode
    data_dir: str


class RelayResult(_Frozen):
    """The relay test's limit cycle, or why there was none."""

    ku: float | None = None
    pu_s: float | None = None
    amplitude: float | None = None  # cm
    d: float | None = None  # relay amplitude, %
    cycles: int | None = None
    error: str | None = None


class SearchResult(_Frozen):
    budget: int
    max_os: float
    best_trial: int
    feasible: bool
    # every trial: gains, IAE, %OS, feasible (and the oracle's phase: start or search)
    trials: list[dict[str, float | int | bool | str]]


class StudyResults(_Frozen):
    config: dict[str, Any]  # the StudyConfig the study ran with, as JSON
    model: StepFit  # the step test's FOPDT model, flow setpoint (%) -> level (cm)
    # with a second lag, the agent's check's (None: results from before it was fitted)
    check_model: StepFit | None = None
    relay: RelayResult
    searches: dict[str, SearchResult]
    tunings: dict[str, StudyTuning]  # in the report's order
    evaluations: dict[str, dict[str, Evaluation]]  # tuning -> condition -> evaluation
    training: dict[str, TrainingRun]
    # each tuning's load step (outflow valve 100 -> 70 % and back at 63 cm, 1,200 s each), IAE
    # in cm s, on the batched rig without noise (equal to the HMI's load-step schedule over
    # Modbus to 1e-4: tests/twotank/test_batch.py); empty in results from before it was run
    load: dict[str, float] = Field(default_factory=dict)
    load_limit: float | None = None  # the robust merit's: SIMC Tc = 20's load IAE on the batch
    # each tuning's Ms on the rig's own frequency response under each condition (in process,
    # noise-free: plc_emulator.frequency), beside its Ms on the fitted models (StudyTuning.ms, ms_check)
    rig_ms: dict[str, dict[str, float]] = Field(default_factory=dict)
    data: str  # the runs' process data
    started: str = ""
    wall_s: float = 0.0

    def as_json(self) -> dict[str, Any]:
        """The results as results.json holds them."""
        return self.model_dump(mode="json", by_alias=True)
