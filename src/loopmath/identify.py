"""The loop's model from closed-loop operating data: no step test, only what the loop did.

The level loop's output ``u`` (%) is recorded, so the plant K e^{-theta s} / ((tau s + 1)
(tau2 s + 1)) (the second-lag model of :mod:`loopmath.fopdt`, K in % of the PV span per %) is
fitted directly from ``u`` to the PV (% of span), the output error minimised over windows of
the data (the caller's: ``rl_agent.offline`` takes one around each setpoint move; or
:func:`windows`, the data cut every ``window_s``). Each window is free to start anywhere: its
own offset and the free response of the model's two modes (``1``, ``a1^j``, ``a2^j``) are
solved for in closed form at each trial of the model (variable projection), so that a window
need not start at rest and a load change before it costs nothing. The first ``BURN_S`` of each
window are not scored (the model's input before the window is not known there).

A load change within a window (a valve moved: a change the output does not explain) costs that
window a residual far above the others', which would outweigh every other window's evidence
(on an 8-hour record, two such windows pulled a plain fit to K 0.01 and tau 3500 s). So the
fit starts robustly: each window is fitted alone from the equation error's start
(:func:`arx_start`), the one of those models that explains the most windows (a consensus, as
RANSAC takes it) is the start of the whole fit, and the windows it leaves unexplained are out
of it from the outset; the fit then leaves out, twice at most, what it still does not explain,
and reports how many.

The closed loop's own feedback is the classical objection to the direct method (the noise the
PID feeds back correlates with the input); with the level's noise a few hundredths of a % of
span and the operators' setpoint moves the dominant excitation, its bias is small against the
other errors (tested against the step-test fit on members of the family).

``bootstrap`` refits on windows drawn with replacement: the spread of the models says how well
the data pin the model down, and carries into the spread of every prediction made on it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.optimize import least_squares
from scipy.signal import lfilter, ss2tf

from loopmath.closed_loop import load_response, plant_coeffs, step_response
from loopmath.model import LoopModel

F64 = npt.NDArray[np.float64]

WINDOW_S = 1200.0
BURN_S = 40.0
THETA_GRID_S = (0.0, 4.0, 8.0, 12.0, 18.0, 26.0, 36.0)  # the dead time's starts, s
TAU2_FLOOR_S = 0.2
ARX_DT_S = 5.0  # the equation-error start's sample time
# A window is left out whose RMS residual is OUTLIER times the median window's and more than
# UNEXPLAINED of its own PV's standard deviation (a quiet window sits at the noise: it stays).
OUTLIER = 3.0
UNEXPLAINED = 0.2
INLIER = 0.1  # a window a start explains: residual RMS within this of its PV's spread
F_SCALE_PCT = 0.05  # the robust loss's scale, % of span: a residual beyond it counts less
BOUNDS = ((0.01, 100.0), (5.0, 20_000.0), (TAU2_FLOOR_S, 300.0), (0.0, 120.0))  # K tau tau2 theta


class IdentificationError(ValueError):
    """Data from which no model can be identified (too few windows, no input movement)."""


def model_doc(m: LoopModel) -> dict[str, float]:
    """An identified model as the offline proposal's document writes it (K in %/%)."""
    return {"k_pct_per_pct": m.k_pct, "tau_s": m.tau, "tau2_s": m.tau2, "theta_s": m.theta}


@dataclass
class Fit:
    """The identified model, how well it explains the data, and its bootstrap replicates."""

    model: LoopModel
    r2: float  # of the PV's variation within the windows scored, after each window's offset
    rms_pct: float  # residual RMS, % of span
    windows: int  # scored
    dropped: int  # left out as outliers
    boot: list[LoopModel] = field(default_factory=list)

    def spread(self) -> dict[str, list[float]]:
        """Each parameter's 10th and 90th percentile over the bootstrap."""
        if not self.boot:
            return {}
        arr = np.array([[m.k, m.tau, m.tau2, m.theta] for m in self.boot])
        lo, hi = np.percentile(arr, [10, 90], axis=0)
        names = ("k_pct_per_pct", "tau_s", "tau2_s", "theta_s")
        return {n: [float(a), float(b)] for n, a, b in zip(names, lo, hi, strict=True)}


def windows(
    u: F64, y: F64, segments: Sequence[tuple[int, int]], *, dt: float, window_s: float = WINDOW_S
) -> list[tuple[F64, F64]]:
    """The (u, y) windows of each segment [start, stop): whole windows of ``window_s``, the
    remainder joined to the last (or its own, if the segment is shorter)."""
    n = max(2, round(window_s / dt))
    out: list[tuple[F64, F64]] = []
    for a, b in segments:
        cuts = list(range(a, b, n))
        if len(cuts) > 1 and b - cuts[-1] < n // 2:
            cuts.pop()
        for s, e in zip(cuts, [*cuts[1:], b], strict=True):
            out.append((np.asarray(u[s:e], dtype=np.float64), np.asarray(y[s:e], dtype=np.float64)))
    return out


def _filters(m: LoopModel, dt: float) -> list[tuple[F64, F64, int]]:
    """(num, den, lag) of the model's two input paths: y from u_{k-n-1} and u_{k-n-2}."""
    phi, g0, g1, n = plant_coeffs(k=m.k, tau=m.tau, theta=m.theta, tau2=m.tau2, dt=dt)
    c = np.array([[0.0, 1.0]])
    out = []
    for g, lag in ((g0, n + 1), (g1, n + 2)):
        num, den = ss2tf(phi, g.reshape(2, 1), c, np.zeros((1, 1)))
        out.append((np.asarray(num[0], dtype=np.float64), np.asarray(den, dtype=np.float64), lag))
    return out


def simulate(u: F64, m: LoopModel, dt: float, filters: list[tuple[F64, F64, int]] | None = None) -> F64:
    """The model's response to ``u`` (deviation from ``u[0]``, held before it), from rest."""
    du = np.asarray(u, dtype=np.float64) - float(u[0])
    y = np.zeros(len(du))
    for num, den, lag in filters or _filters(m, dt):
        if lag < len(du):
            y[lag:] += lfilter(num, den, du[: len(du) - lag])
    return y


class _Problem:
    def __init__(self, wins: list[tuple[F64, F64]], dt: float) -> None:
        self.wins, self.dt = wins, dt
        self.burn = min(round(BURN_S / dt), 10_000)

    def residuals(self, m: LoopModel) -> list[F64]:
        """Each window's residual after its best offset and free response."""
        a1, a2 = math.exp(-self.dt / m.tau), math.exp(-self.dt / m.tau2)
        filters = _filters(m, self.dt)
        out = []
        for u, y in self.wins:
            f = simulate(u, m, self.dt, filters)
            j = np.arange(len(y), dtype=np.float64)
            basis = np.column_stack([np.ones(len(y)), a1**j, a2**j])[self.burn :]
            r = (y - f)[self.burn :]
            coef, *_ = np.linalg.lstsq(basis, r, rcond=None)
            out.append(r - basis @ coef)
        return out

    def vector(self, m: LoopModel) -> F64:
        return np.concatenate(self.residuals(m))


def _model(q: F64, theta: float | None = None) -> LoopModel:
    k, tau, tau2 = (float(v) for v in np.exp(q[:3]))
    th = float(q[3]) if theta is None else theta
    return LoopModel(k=k, tau=max(tau, tau2), tau2=min(tau, tau2), theta=th)


def _solve(p: _Problem, q0: F64, theta: float | None) -> tuple[F64, float]:
    lo = np.log([BOUNDS[0][0], BOUNDS[1][0], BOUNDS[2][0]])
    hi = np.log([BOUNDS[0][1], BOUNDS[1][1], BOUNDS[2][1]])
    if theta is None:
        lo, hi = np.append(lo, BOUNDS[3][0]), np.append(hi, BOUNDS[3][1])
    x0 = np.clip(q0 if theta is None else q0[:3], lo + 1e-9, hi - 1e-9)
    res = least_squares(lambda x: p.vector(_model(x, theta)), x0, bounds=(lo, hi),
                        x_scale="jac", max_nfev=200, loss="soft_l1", f_scale=F_SCALE_PCT)  # fmt: skip
    x = res.x if theta is None else np.append(res.x, theta)
    return x, float(res.cost)


def arx_start(wins: list[tuple[F64, F64]], dt: float) -> F64:
    """A start for the output-error fit from the equation error (ARX(2, 2), each window its
    own offset), the delay from a grid: linear least squares, so no start of its own is
    needed, and a load change costs it only the samples of its transient (the output error
    carries it on to the window's end). log K, log tau, log tau2, theta."""
    best: tuple[float, F64] | None = None
    m = max(1, round(ARX_DT_S / dt))  # at the loop's own rate the equation error is the noise's
    wins = [(u[: len(u) // m * m].reshape(-1, m).mean(axis=1), y[m - 1 :: m][: len(u) // m])
            for u, y in wins]  # fmt: skip
    dt = dt * m
    for n in range(int(40.0 / dt) + 1):  # delays up to 40 s
        rows_, rhs = [], []
        for j, (u, y) in enumerate(wins):
            k0 = n + 3
            if len(y) <= k0 + 10:
                continue
            k = np.arange(k0, len(y))
            cols = [y[k - 1], y[k - 2], u[k - n - 1], u[k - n - 2]]
            off = np.zeros((len(k), len(wins)))
            off[:, j] = 1.0
            rows_.append(np.column_stack([*cols, off]))
            rhs.append(y[k])
        if not rows_:
            continue
        a = np.vstack(rows_)
        b = np.concatenate(rhs)
        coef, *_ = np.linalg.lstsq(a, b, rcond=None)
        cost = float(np.sum((a @ coef - b) ** 2))
        if best is None or cost < best[0]:
            a1, a2, b1, b2 = (float(c) for c in coef[:4])
            roots = np.roots([1.0, -a1, -a2])
            if np.all(np.isreal(roots)) and np.all((roots.real > 0) & (roots.real < 1)):
                taus = sorted(-dt / np.log(roots.real))
                gain = (b1 + b2) / max(1.0 - a1 - a2, 1e-9)
                if gain > 0:
                    x = np.array([math.log(gain), math.log(max(taus[1], BOUNDS[1][0])),
                                  math.log(max(taus[0], TAU2_FLOOR_S)), n * dt])  # fmt: skip
                    best = (cost, x)
    if best is None:
        return np.array([0.0, math.log(300.0), math.log(5.0), 5.0])
    return best[1]


def _fit(p: _Problem, q0: F64 | None) -> F64:
    if q0 is not None:
        return _solve(p, q0, None)[0]
    start = arx_start(p.wins, p.dt)
    best = _solve(p, start, None)
    for th in THETA_GRID_S:  # the dead time from a grid too: the equation error's is biased
        cand = _solve(p, start, th)
        if cand[1] < best[1]:
            best = _solve(p, cand[0], None)
    return best[0]


def _noise(y: F64) -> float:
    """The PV's white noise in a window, from its second differences (model-free)."""
    return float(np.std(np.diff(y, 2))) / math.sqrt(6.0) if len(y) > 3 else 0.0


def _ratio(wins: list[tuple[F64, F64]], q: F64, dt: float) -> list[float]:
    """Each window's residual RMS under ``q`` over what it may be and count as explained:
    ``INLIER`` of its own PV's spread, or ``OUTLIER`` times its noise (a quiet window is
    explained by its noise). <= 1: explained."""
    res = _Problem(wins, dt).residuals(_model(q))
    return [float(np.sqrt(np.mean(r**2))) / max(INLIER * float(np.std(y)), OUTLIER * _noise(y), 1e-6)
            for r, (_, y) in zip(res, wins, strict=True)]  # fmt: skip


def _consensus(wins: list[tuple[F64, F64]], q: F64, dt: float) -> tuple[int, float]:
    """How many windows ``q`` explains (:func:`_ratio`), then minus its mean ratio on them:
    the start the most windows agree on."""
    r = _ratio(wins, q, dt)
    good = [x for x in r if x <= 1.0]
    return len(good), -float(np.mean(good)) if good else -math.inf


def _explained(wins: list[tuple[F64, F64]], keep: list[int], q: F64, dt: float) -> list[int]:
    """The windows of ``keep`` the model ``q`` explains: residual RMS within ``OUTLIER`` times
    the median window's, or within ``UNEXPLAINED`` of the window's own PV spread."""
    res = _Problem([wins[i] for i in keep], dt).residuals(_model(q))
    rms = np.array([float(np.sqrt(np.mean(r**2))) for r in res])
    floor = max(float(np.median(rms)), 1e-3)
    spread = [float(np.std(wins[i][1])) for i in keep]
    stay = [i for i, v, sd in zip(keep, rms, spread, strict=True)
            if v <= OUTLIER * floor or v <= UNEXPLAINED * sd]  # fmt: skip
    return stay if len(stay) >= 2 else keep


def fit(
    wins: list[tuple[F64, F64]], *, dt: float, bootstrap: int = 0, seed: int = 0
) -> Fit:
    """The second-lag model from closed-loop windows (u in %, y in % of span); windows whose
    residual stands out are left out (twice at most) and the fit repeated; ``bootstrap``
    refits on windows drawn with replacement."""
    if len(wins) < 2:
        raise IdentificationError(f"{len(wins)} window(s) of data: at least 2 are needed")
    if max(float(np.ptp(u)) for u, _ in wins) < 0.1:
        raise IdentificationError("the output never moved by 0.1 %: nothing to identify from")
    keep = list(range(len(wins)))
    if len(wins) >= 3:
        # each window alone first, from the equation error's start; the one of those models
        # (or their median) that explains the most windows starts the whole fit, and the
        # windows it does not explain are out of it from the outset (a load change in one
        # window outweighs every other window's evidence; in a short record it may reach most)
        start = arx_start(wins, dt)
        singles = [_solve(_Problem([w], dt), start, None)[0] for w in wins]
        cands = [*singles, np.median(np.array(singles), axis=0)]
        q = max(cands, key=lambda c: _consensus(wins, c, dt))
        keep = [j for j, x in enumerate(_ratio(wins, q, dt)) if x <= 1.0] or keep
        q = _fit(_Problem([wins[i] for i in keep], dt), q)
    else:
        q = _fit(_Problem(wins, dt), None)
    for _ in range(2):  # what the fit still leaves unexplained is left out, and it is redone
        stay = _explained(wins, keep, q, dt)
        if len(stay) == len(keep):
            break
        keep = stay
        q = _fit(_Problem([wins[i] for i in keep], dt), q)
    used = [wins[i] for i in keep]
    p = _Problem(used, dt)
    res = p.residuals(_model(q))
    r = np.concatenate(res)
    centred = np.concatenate([(y - y.mean())[p.burn :] for _, y in used])
    r2 = 1.0 - float(r @ r) / max(float(centred @ centred), 1e-12)
    rng = np.random.default_rng(seed)
    boot = []
    for _ in range(bootstrap):
        pick = rng.integers(0, len(used), len(used))
        boot.append(_model(_fit(_Problem([used[i] for i in pick], dt), q)))
    return Fit(_model(q), r2, float(np.sqrt(np.mean(r**2))), len(used), len(wins) - len(used), boot)


# ----- what a tuning would do on the model -------------------------------------------------
EVALUATION_STEPS_PCT = (3.0, 5.0, 5.0, 3.0)  # the paper's evaluation: 63 -> 60, 65, 60, 63 cm


def predicted_evaluation(
    kp: float, ki: float, kd: float, m: LoopModel, *, out_pct: float, dt: float = 1.0,
    hold_s: float = 240.0,
) -> tuple[float, float]:  # fmt: skip
    """The paper's evaluation as the model predicts it for a tuning: (IAE, % OS), each the
    average over its four steps (IAE in s, of the error over the step size), each step from
    rest, with the output's room to move from ``out_pct``, its operating point."""
    room = max(min(out_pct, 100.0 - out_pct), 1.0)
    iae = os_ = 0.0
    for step in EVALUATION_STEPS_PCT:
        y = step_response(kp=kp, ki=ki, kd=kd, k=m.k, tau=m.tau, theta=m.theta, tau2=m.tau2,
                          dt=dt, horizon_s=hold_s, u_range=room * 100.0 / step)  # fmt: skip
        if not np.all(np.isfinite(y)) or np.max(np.abs(y)) > 1e4:
            return math.inf, math.inf
        iae += float(np.sum(np.abs(100.0 - y[1:])) / 100.0 * dt)
        os_ += max(0.0, float(np.max(y)) - 100.0)
    n = len(EVALUATION_STEPS_PCT)
    return iae / n, os_ / n


def predicted_iae(
    kp: float, ki: float, kd: float, m: LoopModel, *, out_pct: float, dt: float = 1.0,
    hold_s: float = 240.0,
) -> float:  # fmt: skip
    """The evaluation IAE of :func:`predicted_evaluation`."""
    return predicted_evaluation(kp, ki, kd, m, out_pct=out_pct, dt=dt, hold_s=hold_s)[0]


def predicted_load_iae(
    kp: float, ki: float, kd: float, m: LoopModel, *, out_pct: float, load_pct: float,
    hold_s: float, dt: float = 1.0,
) -> float:  # fmt: skip
    """The load step as the model predicts it: a load of ``load_pct`` (% of output) onto the
    plant's input for ``hold_s``, then off for as long, from rest at the setpoint; the
    integrated absolute error over both, in % of span x s (the loop is linear within its
    output's room from ``out_pct``, so the two halves mirror each other)."""
    if load_pct <= 0:
        raise ValueError(f"load_pct must be > 0, not {load_pct}")
    room = max(min(out_pct, 100.0 - out_pct), 1.0)
    y = load_response(kp=kp, ki=ki, kd=kd, k=m.k, tau=m.tau, theta=m.theta, tau2=m.tau2, dt=dt,
                      horizon_s=hold_s, u_range=room * 100.0 / load_pct)  # fmt: skip
    if not np.all(np.isfinite(y)) or np.max(np.abs(y)) > 1e4:
        return math.inf
    return 2.0 * float(np.sum(np.abs(y[1:]))) * load_pct / 100.0 * dt
