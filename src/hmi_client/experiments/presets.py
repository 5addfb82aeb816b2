"""The paper's schedules, by name (``hmi-client run PRESET``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from hmi_client.experiments.schema import (
    Experiment,
    ExperimentError,
    Perturbation,
    Phase,
    Relay,
    Supervisor,
)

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
    cycles: int = 8,
    hold_s: float = 240.0,
    episodes: int | None = None,
    setpoints: list[float] | None = None,
    **kw: Any,
) -> Experiment:
    # another tank's steps: its operating level's equivalents of 65 <-> 60 cm
    sps = list(setpoints or [65.0, 60.0])
    name = "60<->65" if setpoints is None else "<->".join(f"{x:g}" for x in sps)
    ph = Phase(name=name, setpoints=sps, cycles=cycles, hold_s=hold_s)
    kw.setdefault("initial_sp", sps[-1])  # settled at the schedule's low setpoint first
    return Experiment(
        name="train", phases=[ph] if episodes is None else exactly(ph, episodes), **kw
    )


def _train_constrained(
    cycles: int = 4,
    hold_s: float = 240.0,
    out_hi: float = 50.0,
    episodes: int | None = None,
    setpoints: list[float] | None = None,
    **kw: Any,
) -> Experiment:
    sps = setpoints or [65.0, 60.0, 63.0, 60.0]  # the paper's RL-9 steps 60<->65 only
    ph = Phase(
        name=f"{'<->'.join(f'{x:g}' for x in sps)} constrained",
        setpoints=sps,
        cycles=cycles,
        hold_s=hold_s,
        perturb=Perturbation(level_out_hi=out_hi),
    )
    phases = [ph] if episodes is None else exactly(ph, episodes)
    kw.setdefault("initial_sp", sps[-1])
    return Experiment(name="train-constrained", phases=phases, **kw)


PERTURBED_SETTLE_S = 900.0  # a few integral times of the slowest tunings studied


def _evaluate(
    perturb: Perturbation | None = None,
    name: str = "evaluate",
    hold_s: float = 240.0,
    setpoints: list[float] | None = None,
    **kw: Any,
) -> Experiment:
    # Settled at 63 cm first, so that each of the four setpoints is a step change (-3, +5, -5, +3).
    # A robustness condition is a changed plant, not a disturbance: it is applied, then the loop
    # settles under it (``perturbed_settle_s``) before the first step.
    perturbed_settle = kw.pop("perturbed_settle_s", PERTURBED_SETTLE_S) if perturb else 0.0
    sps = list(setpoints or EVALUATION)  # another tank's: its operating level's equivalents
    ph = Phase(
        name=name,
        setpoints=sps,
        hold_s=hold_s,
        training=False,
        perturb=perturb or Perturbation(),
        settle_s=perturbed_settle,
    )
    kw.setdefault("supervisor", Supervisor(enabled=False))
    return Experiment(
        name=name, initial_sp=sps[-1], settle_s=kw.pop("settle_s", 300.0), phases=[ph], **kw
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


def relay(
    sp: float = 60.0,
    d: float = 5.0,
    hysteresis: float = 0.1,
    max_s: float = 3600.0,
    min_cycles: int = 4,
    **kw: Any,
) -> Experiment:
    """The relay test about ``sp``, after settling there (``settle_s``, default 300 s)."""
    ph = Phase(
        name="relay",
        setpoints=[sp],
        hold_s=max_s,
        training=False,
        relay=Relay(d=d, hysteresis=hysteresis, max_s=max_s, min_cycles=min_cycles),
    )
    kw.setdefault("supervisor", Supervisor(enabled=False))
    return Experiment(
        name="relay", initial_sp=sp, settle_s=kw.pop("settle_s", 300.0), phases=[ph], **kw
    )


CONDITIONS = {"nominal": "evaluate", "valve50": "robust-valve50", "flowkp50": "robust-flowkp50"}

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
    "relay": relay,
}
