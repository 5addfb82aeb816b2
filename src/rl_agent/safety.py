"""What the agent may write: bounds, a trust region per episode, and a stability check.

Pure functions over :class:`hc900.Tuning`, whose kp, ki and kd they clip and check (its ktau and
tf go with it). The trainer proposes a tuning
(the actor's gains, or an exploratory draw around them); before anything reaches the PLC the
tuning is clipped to the configured bounds and to a trust region around the gains in force,
its ki to the Reset the controller accepts with that kp (0.02-50 repeats/min), then checked
against the loop's fitted model (with a second lag, or FOPDT): the PID as the PLC runs it
(discrete, incremental, filtered derivative, behind the zero-order hold) must keep Ms at or
below a limit and, if configured, the overshoot of a setpoint step at or below another
(:class:`Limits`). A tuning that fails is projected onto the nearest that passes, or backed
off towards the gains in force, halving the step until it passes; if none does, the gains in
force stay.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import NamedTuple

import numpy as np

from hc900 import Tuning, ki_range
from loopmath.closed_loop import overshoot_pct, step_response
from loopmath.model import LoopModel
from loopmath.sensitivity import frequencies, max_sensitivity
from rl_agent.config import AgentConfig, GainBounds

Vec = tuple[float, float, float]  # (kp, ki, kd): the clipping's arithmetic, where a bound may be infinite


def _pid(g: Tuning, v: Iterable[float]) -> Tuning:
    """``g`` with (kp, ki, kd) from ``v``; its ktau and tf kept."""
    kp, ki, kd = v
    return g.replace(kp=kp, ki=ki, kd=kd)


def _clip_bounds(v: Vec, b: GainBounds) -> Vec:
    return (
        min(max(v[0], b.kp[0]), b.kp[1]),
        min(max(v[1], b.ki[0]), b.ki[1]),
        min(max(v[2], b.kd[0]), b.kd[1]),
    )


def clip_bounds(g: Tuning, b: GainBounds) -> Tuning:
    return _pid(g, _clip_bounds(g.pid, b))


def clip_reset(g: Tuning) -> Tuning:
    """ki within the Reset the controller accepts with this kp (``hc900.ki_range``): a Reset
    below 0.02 repeats/min is refused by an HC900 and by the emulator's register map."""
    lo, hi = ki_range(g.kp)
    return g.replace(ki=min(max(g.ki, lo), hi))


def in_bounds(g: Tuning, b: GainBounds) -> bool:
    """Within the configured bounds, and a Reset the controller accepts."""
    return clip_bounds(g, b) == g and clip_reset(g) == g


def _clip_trust(v: Vec, ref: Vec, step: float, floor: Vec) -> Vec:
    def one(x: float, r: float, f: float) -> float:
        lo, hi = r * (1.0 - step) - f, r * (1.0 + step) + f
        return min(max(x, max(lo, 0.0)), hi)

    return one(v[0], ref[0], floor[0]), one(v[1], ref[1], floor[1]), one(v[2], ref[2], floor[2])


def clip_trust(g: Tuning, ref: Tuning, step: float, floor: Vec) -> Tuning:
    """Each gain within ``ref * (1 +- step)``, widened by its ``floor`` (an absolute step, so
    that a gain at or near zero can still move)."""
    return _pid(g, _clip_trust(g.pid, ref.pid, step, floor))


def _clip_factor(v: Vec, ref: Vec, factor: float, floor: Vec, td_s: float = 0.0) -> Vec:
    if math.isinf(factor):
        return max(v[0], 0.0), max(v[1], 0.0), max(v[2], 0.0)

    def one(x: float, r: float, f: float, top: float = 0.0) -> float:
        return min(max(x, max(r / factor - f, 0.0)), max(r * factor + f, top))

    kp = one(v[0], ref[0], floor[0])
    return kp, one(v[1], ref[1], floor[1]), one(v[2], ref[2], floor[2], td_s * kp)


def clip_factor(g: Tuning, ref: Tuning, factor: float, floor: Vec, td_s: float = 0.0) -> Tuning:
    """Each gain within ``ref / factor - floor`` .. ``ref * factor + floor`` (not below 0): the
    pretrained agent's step, a factor per episode where the trust region is a fraction. kd may
    also rise to ``td_s`` times the (clipped) kp, a derivative time: from the paper's kd0 =
    0.01 kp no factor moves kd far (x 4 from kp = 2 leaves it at 4.08 s), and the held-out
    tanks' robust bests run kd/kp of 5-18 s. An infinite ``factor`` holds no gain (an offline
    proposal: one change, which an operator confirms)."""
    return _pid(g, _clip_factor(g.pid, ref.pid, factor, floor, td_s))


def within_trust(g: Tuning, ref: Tuning, step: float, floor: Vec, tol: float = 1e-9) -> bool:
    c = _clip_trust(g.pid, ref.pid, step, floor)
    return all(abs(a - b) <= tol * max(1.0, abs(b)) for a, b in zip(c, g.pid, strict=True))


def explore(
    mean: Tuning,
    std: float,
    rng: np.random.Generator | None,
    kd_std: float | None = None,
    *,
    z: np.ndarray | None = None,
) -> Tuning:
    """A log-normal draw around ``mean``: each gain times exp(std * N(0, 1)); with ``kd_std``
    (s), kd plus kd_std * N(0, 1) instead (not below 0), so that a kd at or near 0 is still
    explored. ``z``: the three standard normals to use instead of drawing them from ``rng``
    (a mirrored draw passes the last one's, negated)."""
    if z is None:
        assert rng is not None, "explore needs rng or z"
        z = rng.standard_normal(3)
    f = [math.exp(std * float(x)) for x in z]
    g = mean.scaled((f[0], f[1], f[2]))
    if kd_std is not None:
        g = g.replace(kd=max(0.0, mean.kd + kd_std * float(z[2])))
    return g


_W_CACHE: dict[float, np.ndarray] = {}


def ms(g: Tuning, model: LoopModel, *, dt: float, tf: float) -> float:
    """Ms of the level loop with these gains against ``model`` (see loopmath.sensitivity)."""
    w = _W_CACHE.get(dt)
    if w is None:
        w = _W_CACHE[dt] = frequencies(dt, n=1500)
    return max_sensitivity(
        kp=g.kp, ki=g.ki, kd=g.kd, **model.plant_kwargs(), dt=dt, tf=tf, w=w,
    )  # fmt: skip


def overshoot(g: Tuning, model: LoopModel, *, dt: float, tf: float) -> float:
    """% overshoot of a setpoint step with these gains against ``model``
    (see loopmath.closed_loop)."""
    y = step_response(
        kp=g.kp, ki=g.ki, kd=g.kd, **model.plant_kwargs(), dt=dt, tf=tf,
    )  # fmt: skip
    return overshoot_pct(y)


class Verdict(NamedTuple):
    gains: Tuning  # what may be written
    ms: float  # its Ms
    refused: int  # candidates refused on the way (0: the proposal passed as it was)
    clipped: bool  # the proposal was clipped to the bounds, the trust region or the Reset range
    os_pct: float | None = None  # its predicted % overshoot (None: the check is off)


class Limits:
    """A tuning against the limits: Ms <= ``ms_allow`` (default ``max_ms``) and, with
    ``max_os_pct`` set, predicted overshoot <= ``os_allow``. ``violation`` is the larger of the
    two excesses, each in units of its limit's margin (<= 0: passes), so that one Newton step
    serves either wall."""

    def __init__(
        self, cfg: AgentConfig, os_allow: float | None, *, dt: float, tf: float,
        ms_allow: float | None = None,
    ) -> None:  # fmt: skip
        self.cfg, self.os_allow, self.dt, self.tf = cfg, os_allow, dt, tf
        self.ms_allow = cfg.max_ms if ms_allow is None else ms_allow

    def __call__(self, g: Tuning) -> tuple[float, float, float | None]:
        """(violation, Ms, % OS or None) of ``g``."""
        cfg = self.cfg
        m = ms(g, cfg.model, dt=self.dt, tf=self.tf)
        # unstable on the model (Ms inf): fails whatever the allowance, the gains in force's too
        v = math.inf if math.isinf(m) else (m - self.ms_allow) / (cfg.max_ms - 1.0)
        if self.os_allow is None:
            return v, m, None
        os_pct = overshoot(g, cfg.model, dt=self.dt, tf=self.tf)
        return max(v, (os_pct - self.os_allow) / max(self.os_allow, 1.0)), m, os_pct


def _step_v(v: Vec, in_force: Vec, cfg: AgentConfig, factor: float | None) -> Vec:
    """``v`` held to the step allowed from ``in_force``: the trust region, or with ``factor``
    the pretrained agent's step (:func:`clip_factor`), each with the trust region's floors."""
    if factor is None:
        return _clip_trust(v, in_force, cfg.trust_step, cfg.trust_floor)
    return _clip_factor(v, in_force, factor, cfg.trust_floor, cfg.pretrained_td_s)


def _step(g: Tuning, in_force: Tuning, cfg: AgentConfig, factor: float | None) -> Tuning:
    return _pid(g, _step_v(g.pid, in_force.pid, cfg, factor))


def _box(
    in_force: Tuning, cfg: AgentConfig, factor: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where :func:`safe_tuning` may put a candidate: the lowest and highest gains its clipping
    to the bounds and the trust region around ``in_force`` lets through, and each gain's
    trust-region half-width, kd's times ``cfg.project_kd_scale`` (the projection's unit of
    length: the larger a gain's unit, the more of the repair it takes)."""
    def clipped(x: float) -> np.ndarray:
        return np.array(_step_v(_clip_bounds((x, x, x), cfg.bounds), in_force.pid, cfg, factor))

    half = np.array(in_force.pid) * cfg.trust_step + np.array(cfg.trust_floor)
    half[2] *= cfg.project_kd_scale
    return clipped(-math.inf), clipped(math.inf), np.maximum(half, 1e-9)


def project_onto_limits(
    cand: Tuning,
    judged: tuple[float, float, float | None],
    in_force: Tuning,
    cfg: AgentConfig,
    check: Limits,
    *,
    iters: int = 12,
    factor: float | None = None,
) -> tuple[Tuning, tuple[float, float, float | None]] | None:
    """The tuning nearest ``cand`` (``judged``: its ``check``; each gain measured in its
    trust-region half-width) that passes ``check``, within the bounds, the trust region and the
    Reset range, with its ``check``; None if the search does not find one.

    Newton steps onto the surface where the violation is just below 0 along its normal (a
    forward-difference gradient), holding any gain that sits at a face of the box the step
    would cross. Where the proposal crosses the Ms wall mostly in kp, the nearest stable tuning
    keeps the proposal's ki and kd steps, with a little more kd (kd moves the wall: kp 6.3 at
    kd 0, 7.3 at kd 16 s, on the paper's model); the halving back-off, towards the gains in
    force, undid them with the kp step."""
    lo, hi, unit = _box(in_force, cfg, factor)
    target = -1e-3
    g, c = cand, judged
    x = np.array(g.pid, dtype=float)
    h = 1e-4
    for _ in range(iters):
        if c[0] <= 0.0:
            return g, c
        if not math.isfinite(c[0]):  # unstable on the model: no gradient to follow
            return None
        grad = np.zeros(3)
        for i in range(3):
            d = h * unit[i] if x[i] + h * unit[i] <= hi[i] else -h * unit[i]
            y = x.copy()
            y[i] += d
            v_i = check(_pid(g, (float(v) for v in y)))[0]
            grad[i] = (v_i - c[0]) * unit[i] / d  # per trust-region half-width
        # a gain at a face the descent would cross is held (the active set)
        held = ((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0))
        grad[held] = 0.0
        n2 = float(grad @ grad)
        if n2 == 0.0 or not math.isfinite(n2):  # flat, or a neighbour unstable on the model
            return None
        x = np.clip(x - (c[0] - target) / n2 * grad * unit, lo, hi)
        g = clip_reset(_pid(g, (float(v) for v in x)))
        x = np.array(g.pid)
        c = check(g)
    return (g, c) if c[0] <= 0.0 else None


def safe_tuning(
    proposal: Tuning,
    in_force: Tuning,
    cfg: AgentConfig,
    *,
    dt: float,
    tf: float,
    halvings: int = 5,
    factor: float | None = None,
) -> Verdict:
    """The proposal clipped to bounds, trust region and the controller's Reset range, then
    checked: Ms <= ``cfg.max_ms`` and, with ``cfg.max_os_pct`` set, a predicted overshoot no
    more than that or than the gains in force predict, whichever is more (a run that starts
    above the limit may not rise further above it). A tuning that fails is, with
    ``cfg.stability_repair`` "project", the nearest tuning that passes
    (:func:`project_onto_limits`); with "halve", or if that finds none, backed off towards
    ``in_force`` until it passes. If nothing passes and the gains in force are themselves above
    the Ms limit, the same is done again with each of :func:`ms_ladder`'s allowances in turn,
    from just above the limit up to their Ms, and the first that lets a tuning through holds:
    the run comes down as far as its step can take it, and may not rise. (On held-out tanks
    where the paper's start has Ms 2.5-5.6 against 1.6, no step within the trust region reached
    the limit, and TD3 kept its start for 15 episodes. With their Ms as the only allowance, the
    pretrained agent's first step on held-out 4 from kp = 4 landed at the start's Ms, 3.47 on
    the tank's model, with kp 3.5 and kd 70, and that tuning is unstable on the tank: 6.05
    times its robust best.)
    Else ``in_force`` stays. ``factor``: the pretrained agent's step, each gain within that
    factor of ``in_force`` (with the trust region's floors), instead of the trust region;
    everything else is the same."""
    os_allow = None
    if cfg.max_os_pct is not None:
        os_allow = max(cfg.max_os_pct, overshoot(in_force, cfg.model, dt=dt, tf=tf))
    # the Reset last: a tuning in force that the controller accepted keeps the clipped ki within
    # the trust region (the mediants of the back-off below keep ki / kp in range too)
    cand = clip_reset(_step(clip_bounds(proposal, cfg.bounds), in_force, cfg, factor))
    clipped = cand != proposal
    check = Limits(cfg, os_allow, dt=dt, tf=tf)
    v = _repair(cand, in_force, cfg, check, clipped, halvings, factor)
    if v is None:
        ms_now = ms(in_force, cfg.model, dt=dt, tf=tf)
        for allow in ms_ladder(cfg.max_ms, ms_now):
            check = Limits(cfg, os_allow, dt=dt, tf=tf, ms_allow=allow)
            v = _repair(cand, in_force, cfg, check, clipped, halvings, factor, ms_in_force=ms_now)
            if v is not None:
                break
    if v is not None:
        return v
    c = check(in_force)
    return Verdict(in_force, c[1], halvings + 1, clipped, c[2])


SCALE_DOWN = 0.7  # each scaling down of a proposal from gains in force unstable on the model
MS_LADDER_RATIO = 1.25  # each rung's Ms - 1 over the last's
MS_LADDER_TOP = 20.0  # the highest rung below the gains in force's Ms (inf: unstable on the model)


def ms_ladder(limit: float, now: float, ratio: float = MS_LADDER_RATIO) -> list[float]:
    """The Ms allowances tried, lowest first, when nothing meets ``limit`` and the gains in
    force (Ms ``now``, ``math.inf`` if they are unstable on the model) are above it:
    1 + (limit - 1) x ratio^k below ``now`` and ``MS_LADDER_TOP``, then ``now`` itself (inf:
    any tuning stable on the model); empty if ``now`` is within the limit. The lowest that
    lets a tuning through is the one written, so a run above the limit comes down as far as
    its step can take it."""
    out: list[float] = []
    allow = 1.0 + (limit - 1.0) * ratio
    while allow < min(now, MS_LADDER_TOP):
        out.append(allow)
        allow = 1.0 + (allow - 1.0) * ratio
    return [*out, now] if now > limit else []


def _repair(
    cand: Tuning, in_force: Tuning, cfg: AgentConfig, check: Limits, clipped: bool,
    halvings: int, factor: float | None, *, ms_in_force: float | None = None,
) -> Verdict | None:  # fmt: skip
    """``cand`` if it passes ``check``, else the projection onto it or the first of the halved
    steps towards ``in_force`` that passes (from ``in_force`` unstable on the model, of
    ``cand``'s gains scaled down together); None if none does. ``ms_in_force``: Ms of
    ``in_force`` if the caller has it."""
    c = check(cand)
    if c[0] <= 0.0:
        return Verdict(cand, c[1], 0, clipped, c[2])
    if cfg.stability_repair == "project":
        near = project_onto_limits(cand, c, in_force, cfg, check, factor=factor)
        if near is not None:
            return Verdict(near[0], near[1][1], 1, clipped, near[1][2])
    first = cand
    for refused in range(1, halvings + 1):
        cand = _pid(cand, ((a + b) / 2.0 for a, b in zip(cand.pid, in_force.pid, strict=True)))
        c = check(cand)
        if c[0] <= 0.0:
            return Verdict(cand, c[1], refused, clipped, c[2])
    # towards gains in force that are unstable on the model nothing passes: the proposal's
    # gains are scaled down together instead (L scales with them, so the loop comes to rest),
    # within the bounds but not the step limit, which a step to a stable loop need not keep to
    if math.isfinite(check(in_force)[1] if ms_in_force is None else ms_in_force):
        return None
    for refused in range(1, 2 * halvings + 1):
        scaled = _pid(first, (v * SCALE_DOWN**refused for v in first.pid))
        cand = clip_reset(clip_bounds(scaled, cfg.bounds))
        c = check(cand)
        if c[0] <= 0.0:
            return Verdict(cand, c[1], halvings + refused, clipped, c[2])
        if math.isfinite(c[0]) and cfg.stability_repair == "project":  # stable: onto the wall
            near = project_onto_limits(cand, c, in_force, cfg, check, factor=factor)
            if near is not None:
                return Verdict(near[0], near[1][1], halvings + refused, clipped, near[1][2])
    return None
