"""The paper's schedules, by name (``hmi-client run PRESET``)."""

from __future__ import annotations

import itertools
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


LOAD_VALVE_FACTOR = 0.7  # the load step: the outflow valve to 0.7 of its opening, then back
LOAD_HOLD_S = 1200.0  # plant s at each opening (a few integral times of the slowest tunings)


def _load_step(
    hold_s: float = LOAD_HOLD_S,
    setpoint: float = EVALUATION[-1],
    factor: float = LOAD_VALVE_FACTOR,
    **kw: Any,
) -> Experiment:
    # A load at a fixed setpoint (the evaluation's last, 63 cm on the rig): settled there, the
    # outflow valve to ``factor`` of its opening for ``hold_s``, then back for as long. Each
    # half is an episode; the load IAE is the error integrated over both.
    if not 0.0 < factor < 1.0:
        raise ExperimentError(f"factor: the valve's share of its opening, in (0, 1), not {factor:g}")
    down = Phase(
        name=f"valve x{factor:g}", setpoints=[setpoint], hold_s=hold_s, training=False,
        perturb=Perturbation(valve_factor=factor),
    )  # fmt: skip
    back = Phase(name="valve back", setpoints=[setpoint], hold_s=hold_s, training=False)
    kw.setdefault("supervisor", Supervisor(enabled=False))
    return Experiment(
        name="load-step", initial_sp=setpoint, settle_s=kw.pop("settle_s", 300.0),
        phases=[down, back], **kw,
    )  # fmt: skip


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


# A day of operation (``hmi-client run operations``): what a plant's history holds.
OPS_MOVE_S = (900.0, 3600.0)  # plant s between an operator's setpoint moves (uniform)
OPS_MIN_MOVE = 0.1  # the smallest move, as a fraction of the band's width
OPS_DISTURBANCE_EVERY_S = 3 * 3600.0  # one valve disturbance per this much plant time
OPS_DISTURBANCE_S = (600.0, 2400.0)  # how long the valve stays moved (uniform)
OPS_VALVE_FACTOR = (0.75, 0.92)  # what it is moved to, times its opening (uniform)
OPS_RETUNE_FACTOR = (0.6, 1.7)  # a retune's factor on kp and on ki, each (log-uniform)
OPS_MIN_PHASE_S = 30.0  # events closer than this fall together


def operations(
    hours: float = 8.0,
    seed: int = 0,
    retunes: int = 0,
    band: tuple[float, float] = (55.0, 65.0),
    disturbances: int | None = None,
    **kw: Any,
) -> Experiment:
    """``hours`` of plant operation, drawn from ``seed``: an operator moves the level setpoint
    at random times (every 15 to 60 min) to random levels within ``band`` (PV units); the
    outflow valve is closed part-way for 10 to 40 min once every 3 h (``disturbances``: how
    many in all); ``retunes`` times, at random, the operator retunes by hand (kp and ki each
    times a factor 0.6 to 1.7). One episode per stretch of constant conditions; no fallback
    (a plant runs on its own tuning), nothing for an agent to train on."""
    import numpy as np

    lo, hi = band
    if not 0 < hours <= 24 * 14:
        raise ExperimentError(f"hours must be > 0 and at most two weeks, not {hours:g}")
    if not lo < hi:
        raise ExperimentError(f"band {lo:g},{hi:g}: the low end must be below the high end")
    if retunes < 0 or (disturbances is not None and disturbances < 0):
        raise ExperimentError("retunes and disturbances must be >= 0")
    rng = np.random.default_rng(seed)
    total = hours * 3600.0
    width = hi - lo
    first = sp = round(float(rng.uniform(lo, hi)), 2)
    moves: dict[int, float] = {}  # plant s -> the new setpoint
    t = float(rng.uniform(*OPS_MOVE_S))
    while t < total - OPS_MIN_PHASE_S:
        nxt = sp
        while abs(nxt - sp) < OPS_MIN_MOVE * width:
            nxt = round(float(rng.uniform(lo, hi)), 2)
        moves[round(t)] = sp = nxt
        t += float(rng.uniform(*OPS_MOVE_S))
    n_dist = int(total // OPS_DISTURBANCE_EVERY_S) if disturbances is None else disturbances
    windows: list[tuple[int, int, float]] = []
    for _ in range(n_dist):
        length = min(float(rng.uniform(*OPS_DISTURBANCE_S)), 0.5 * total)
        w0 = round(float(rng.uniform(0.0, total - length)))
        windows.append((w0, w0 + round(length), round(float(rng.uniform(*OPS_VALVE_FACTOR)), 3)))
    log_f = np.log(OPS_RETUNE_FACTOR)
    retune_at: dict[int, tuple[float, float, float]] = {}
    for _ in range(retunes):
        at = round(float(rng.uniform(0.15, 0.85)) * total)
        retune_at[at] = (round(float(np.exp(rng.uniform(*log_f))), 3),
                         round(float(np.exp(rng.uniform(*log_f))), 3), 1.0)  # fmt: skip
    cuts = sorted({0.0, *moves, *retune_at, *(x for w in windows for x in w[:2] if 0 < x < total)})
    edges: list[float] = [0.0]
    for c in cuts[1:]:
        if c - edges[-1] >= OPS_MIN_PHASE_S and total - c >= OPS_MIN_PHASE_S:
            edges.append(c)
    edges.append(total)
    phases = []
    for start, end in itertools.pairwise(edges):
        sp = max([(float(at), v) for at, v in moves.items() if at <= start], default=(0.0, first))[1]
        valve = next((f for a, b, f in windows if a <= start < b), None)
        retune = next((f for at, f in retune_at.items() if start <= at < end), None)
        what = [f"sp {sp:g}"] + ([f"valve x{valve:g}"] if valve else [])
        what += [f"retune kp x{retune[0]:g} ki x{retune[1]:g}"] if retune else []
        phases.append(Phase(
            name=", ".join(what), setpoints=[sp], hold_s=end - start, training=False,
            perturb=Perturbation(valve_factor=valve), retune=retune,
        ))  # fmt: skip
    kw.setdefault("supervisor", Supervisor(enabled=False))
    kw.setdefault("settle_s", 300.0)
    return Experiment(name="operations", initial_sp=first, phases=phases, **kw)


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
    "load-step": _load_step,
    "step-test": _step_test,
    "relay": relay,
    "operations": operations,
}
