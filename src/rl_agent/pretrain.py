"""Pretraining the context tuner over the family of tanks (``rl-agent pretrain``).

The method (docs/design-notes.md, "The agent that arrives knowing tanks", says why):

1. **A privileged teacher.** Each training tank (``twotank.family.sample``) gets its step test
   and its best PID, the oracle (``twotank.best``) on its own noise-free simulation. Only
   pretraining sees these; the tuner never does.
2. **Rollouts of the HMI's training schedule on the batched simulator** (``twotank.batch``: the
   soft-PLC's own scan): settled at the low setpoint, then one step per episode, 240 s each,
   alternating, the noise on. After each episode the gains move by at most ``factor`` per
   episode (``safety.clip_factor``), within ``BOUNDS``, as on the PLC. Round 0's gains are
   scripted (from a paper start towards the teacher's gains with random fractions and noise);
   every later round's are the tuner's own, with exploration noise (DAgger: the tuner learns
   the teacher's answer in the situations its own proposals lead to).
3. **Training** the GRU on every round's contexts so far: after each episode, the teacher's
   log-gains (a Huber loss in log kp, log ki, log(1 + kd)).
4. **A held-out check** on the split pretraining never sees, in process (``heldout_check``).

Work is done in units, each a Ray task (one chunk of tanks' teacher, or one chunk's rollouts of
a round) on a local Ray by default or a cluster (``address``); ``workers=0`` runs them in this
process. Each unit's result and each round's network is written to the work directory as it
ends (atomically), so ``resume`` after a kill -9 redoes only the unit that was running.
"""

from __future__ import annotations

import io
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch
from pydantic import BaseModel, ConfigDict, Field

from hc900 import Tuning
from hmi_client.experiments import Experiment
from labcore import cluster
from loopmath.oracle import feasible_gains, merit, penalised
from loopmath.robust import CONDITIONS
from rl_agent import context, episode_model, meta
from rl_agent.config import WIDE_BOUNDS, AgentConfig
from rl_agent.safety import clip_bounds, clip_factor
from twotank import batch, best, family
from twotank.batch import LEVEL_DT_S, Batch
from twotank.family import scaled_start
from twotank.tank import Tank

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

# the HMI's training schedule: settled this long at the low setpoint, then one step per episode
SETTLE_S = float(Experiment.model_fields["settle_s"].default)
HOLD_S = float(context.HOLD)  # each this long (the training preset's hold)
BOUNDS = WIDE_BOUNDS  # the gains the pretrained agent may write
FLOOR = AgentConfig.model_fields["trust_floor"].default  # the trust region's floors
TD_S = AgentConfig.model_fields["pretrained_td_s"].default  # kd's reach, as a derivative time
LOSS_WEIGHTS = (1.0, 1.0, 0.5)  # log kp, log ki, log(1 + kd)


class PretrainConfig(BaseModel):
    """What ``rl-agent pretrain`` does; the model card records it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    tanks: int = Field(default=1024, ge=1, description="training tanks drawn from the family")
    seed: int = Field(default=0, ge=0, description="seed of the draw, the rollouts and torch")
    teacher: Literal["robust", "nominal"] = Field(
        default="robust",
        description="robust: each training tank's robust best PID (loopmath.robust: the mean "
        "IAE over nominal, valve at 50 % and flow Gain halved, with the overshoot and load-step "
        "constraints); nominal: its best PID on the nominal evaluation alone",
    )
    budget: int = Field(default=200, ge=1, description="oracle evaluations per training tank")
    screen: int = Field(
        default=32, ge=0, description="the robust teacher's spread starts around its reference"
    )
    restarts: int = Field(default=2, ge=0, description="the robust teacher's further searches")
    margin_budget: int = Field(
        default=40, ge=0,
        description="the robust teacher's second search, from its best, inside the constraints "
        "by the margins below (twotank.best.robust_margin; 0 = none: the target is the robust "
        "best itself, on the constraints' edge)",
    )  # fmt: skip
    margin_os: float = Field(
        default=2.0, ge=0.0, lt=10.0,
        description="that search's overshoot margin, % points under each limit",
    )
    margin_iae: float = Field(
        default=0.05, ge=0.0, lt=0.5,
        description="its margin under the reference's load IAE and under each condition's "
        "(no worse than SIMC Tc = 20's), as a fraction",
    )
    perturb: float = Field(
        default=0.4, ge=0.0, le=1.0,
        description="share of rollout episodes run on a changed plant (valve at 50 % or flow "
        "Gain halved, half each, drawn per tank and episode)",
    )  # fmt: skip
    rounds: int = Field(default=4, ge=0, description="DAgger rounds after the scripted one")
    repeats: int = Field(default=2, ge=1, description="rollouts per tank and round")
    episodes: int = Field(default=10, ge=2, description="episodes per rollout")
    chunk: int = Field(default=128, ge=1, description="tanks per unit of work (a Ray task)")
    hidden: int = Field(default=64, ge=4, description="GRU hidden size")
    steps: int = Field(default=1500, ge=1, description="gradient steps per round")
    batch_size: int = Field(default=256, ge=1, description="rollouts per gradient step")
    lr: float = Field(default=3e-3, gt=0, description="Adam learning rate")
    explore: float = Field(default=0.15, ge=0, description="rollouts' log-gain noise (DAgger)")
    factor: float = Field(
        default=AgentConfig.model_fields["pretrained_factor"].default, gt=1,
        description=f"largest change of a gain per episode (kd may also rise to {TD_S:g} s times kp)",
    )  # fmt: skip
    model_episodes: int = Field(
        default=0, ge=0,
        description="in the held-out check, the episodes after which the agent also proposes "
        "from a model identified from its episodes (as rl-agent train does, "
        "pretrained_model_episodes)",
    )  # fmt: skip
    check_budget: int = Field(
        default=best.ROBUST_BUDGET, ge=1,
        description="oracle evaluations per held-out tank in the final check",
    )
    loss: Literal["cost", "gains"] = Field(
        default="cost",
        description="cost: the error priced by each tank's curvature of log(merit) at its best "
        "PID (the privileged critic); gains: a plain Huber loss in log-gains (cloning)",
    )


def limit(proposed: Tuning, in_force: Tuning, factor: float) -> Tuning:
    """What the tuner may write after ``in_force``: each gain within ``factor`` of it (with the
    trust region's floors, and kd up to ``TD_S`` times kp), within ``BOUNDS``, at a Reset the
    controller accepts: what the trainer's write lets through, but for the Ms check."""
    g = clip_factor(proposed, in_force, factor, FLOOR, TD_S)
    g = clip_bounds(g, BOUNDS)
    return feasible_gains(max(g.kp, BOUNDS.kp[0]), g.ki, g.kd)


Episodes = list[list[tuple[F64, F64]]]  # per tank, per episode: (u %, y % of span) from before
Propose = Callable[[int, F32, list[Tuning], Episodes], list[Tuning]]


def rollout(
    tanks: Sequence[Tank],
    starts: Sequence[Tuning],
    propose: Propose,
    *,
    episodes: int,
    seed: int,
    noise: bool = True,
    plants: npt.NDArray[np.int64] | None = None,
) -> tuple[F32, list[list[Tuning]]]:
    """The HMI's training schedule on every tank at once: contexts (N, episodes, DIM) and the
    gains in force in each episode. ``propose(i, contexts so far, gains in force, episodes so
    far)`` gives the gains for episode i + 2 after episode i + 1 (its result as the PLC will
    hold it); the episodes are each tank's recorded (output %, level % of span), from the sample
    before each step.
    ``plants[k, i]``: the plant tank k runs episode i on, an index into ``PLANTS`` (changed at
    the episode's start, as a drifting plant changes under a running loop; default nominal)."""
    n = len(tanks)
    b = Batch(tanks, list(starts), noise=noise, seed=seed)
    own_valve = np.array([t.valve_pct for t in tanks])
    b.run(SETTLE_S)
    spans = [t.span_cm for t in tanks]
    sp_prev = np.array([t.training_setpoints[-1] for t in tanks])
    gains = [batch.plc_gains(g) for g in starts]
    ctx = np.zeros((n, episodes, context.DIM), dtype=np.float32)
    history: list[list[Tuning]] = []
    recorded: Episodes = [[] for _ in tanks]
    for i in range(episodes):
        b.set_gains(gains)
        history.append(list(gains))
        if plants is not None:
            conds = [batch.CONDITIONS[PLANTS[int(c)]] for c in plants[:, i]]
            b.set_valve([v if c.valve_pct is None else c.valve_pct
                         for v, c in zip(own_valve, conds, strict=True)])  # fmt: skip
            b.set_flow_gain_factor([c.flow_gain_factor for c in conds])
        sps = np.array([t.training_setpoints[i % 2] for t in tanks])
        last = b.run(LEVEL_DT_S, record=True)
        b.set_setpoint(sps)
        rec = b.run(HOLD_S, record=True)
        assert last is not None
        assert rec is not None
        for k in range(n):
            u = np.concatenate([last.out[-1:, k], rec.out[:, k]])
            y = np.concatenate([last.pv[-1:, k], rec.pv[:, k]]) * 100.0 / spans[k]
            recorded[k].append((u, y))
            ctx[k, i] = context.of_samples(
                rec.pv[:, k], rec.out[:, k], sp=float(sps[k]), sp_before=float(sp_prev[k]),
                out_before=float(last.out[-1, k]), gains=gains[k], span=spans[k],
            )  # fmt: skip
        sp_prev = sps
        if i + 1 < episodes:
            gains = [batch.plc_gains(g) for g in propose(i, ctx[:, : i + 1], gains, recorded)]
    return ctx, history


PLANTS = CONDITIONS  # the plants a rollout's episodes run on: nominal, valve50, flowkp50


def draw_plants(n: int, episodes: int, share: float, rng: np.random.Generator) -> Any:
    """Each tank's plant in each episode (indices into ``PLANTS``): nominal, or with
    probability ``share`` one of the changed plants, half each."""
    p = [1.0 - share, share / 2.0, share / 2.0]
    return rng.choice(len(PLANTS), size=(n, episodes), p=p).astype(np.int64)


def _logs(gs: Sequence[Tuning]) -> F64:
    return np.array([context.log_gains(g) for g in gs])


def scripted(best_x: F64, rng: np.random.Generator, factor: float, sigma: float = 0.3) -> Propose:
    """Round 0's proposals: a random fraction of the way to the teacher's gains, with noise."""

    def propose(i: int, ctx: F32, gains: list[Tuning], _eps: Episodes) -> list[Tuning]:
        x = _logs(gains)
        a = rng.uniform(0.3, 1.0, size=(len(gains), 1))
        y = x + a * (best_x - x) + sigma * rng.standard_normal(x.shape)
        return [limit(context.from_log(v), g, factor) for v, g in zip(y, gains, strict=True)]

    return propose


def by_model(
    model: meta.ContextTuner, rng: np.random.Generator | None, factor: float, sigma: float = 0.0
) -> Propose:
    """The tuner's proposals (with ``rng``: half of the tanks' with log-gain noise ``sigma``)."""

    def propose(i: int, ctx: F32, gains: list[Tuning], _eps: Episodes) -> list[Tuning]:
        with torch.no_grad():
            y = model(torch.from_numpy(np.ascontiguousarray(ctx)))[:, -1].numpy().astype(np.float64)
        if rng is not None and sigma > 0:
            on = rng.random(len(gains)) < 0.5
            y = y + sigma * rng.standard_normal(y.shape) * on[:, None]
        return [limit(context.from_log(v), g, factor) for v, g in zip(y, gains, strict=True)]

    return propose


def with_model(base: Propose, factor: float, episodes: int) -> Propose:
    """``base``'s proposals, except that after each of the first ``episodes`` episodes a
    model identified from the tank's episodes so far proposes its robust best where it
    predicts that better (``rl_agent.episode_model.choose``, as the trainer does online)."""

    def propose(i: int, ctx: F32, gains: list[Tuning], eps: Episodes) -> list[Tuning]:
        tuned = base(i, ctx, gains, eps)
        if i >= episodes:
            return tuned
        out: list[Tuning] = []
        for k, (t, g) in enumerate(zip(tuned, gains, strict=True)):
            fit = episode_model.identified(eps[k], LEVEL_DT_S)
            u0 = float(eps[k][-1][0][0])  # the output before the step: where the loop runs

            def lim(x: Tuning, g: Tuning = g) -> Tuning:
                return limit(x, g, factor)

            pick, _, _ = episode_model.choose(t, fit, u0, lim)
            out.append(pick)
        return out

    return propose


def _starts(tanks: Sequence[Tank], rng: np.random.Generator) -> list[Tuning]:
    """Training starts: the paper's, from kp0 log-uniform in 1.5 .. 6, scaled by the tank's K
    (its linearised gain, jittered by 20 %: a step test's K is not exact)."""
    kp0 = np.exp(rng.uniform(math.log(1.5), math.log(6.0), len(tanks)))
    jitter = np.exp(0.2 * rng.standard_normal(len(tanks)))
    return [scaled_start(float(a), t.level_gain_pct() * float(j))
            for a, t, j in zip(kp0, tanks, jitter, strict=True)]  # fmt: skip


# ----- units of work (each runs anywhere: a Ray worker, or this process) -------------------
CURVATURE_STEP = 0.2  # the critic's finite-difference step, in log-gains (a factor 1.22)
CURVATURE_FLOOR = 0.02  # its least eigenvalue: every direction costs something
_PAIRS = ((0, 1), (0, 2), (1, 2))


def _probes(x: F64, h: float) -> list[F64]:
    """The points around ``x`` that :func:`curvature` reads: +-h on each axis, then +h and -h
    on each pair of axes together."""
    e = np.eye(3) * h
    return [x + s * e[i] for i in range(3) for s in (1.0, -1.0)] + [
        x + s * (e[i] + e[j]) for i, j in _PAIRS for s in (1.0, -1.0)
    ]


def curvature(f0: float, f: Sequence[float], h: float) -> F64:
    """The Hessian of a function at a point from its values there (``f0``) and at
    :func:`_probes` (``f``), by central differences, its eigenvalues held at or above
    ``CURVATURE_FLOOR`` (a minimum's curvature, made positive definite)."""
    hess = np.zeros((3, 3))
    for i in range(3):
        hess[i, i] = (f[2 * i] - 2.0 * f0 + f[2 * i + 1]) / h**2
    for k, (i, j) in enumerate(_PAIRS):
        pp, mm = f[6 + 2 * k], f[6 + 2 * k + 1]
        hess[i, j] = hess[j, i] = (
            pp + mm - f[2 * i] - f[2 * i + 1] - f[2 * j] - f[2 * j + 1] + 2.0 * f0
        ) / (2.0 * h**2)
    w, v = np.linalg.eigh(hess)
    return np.asarray((v * np.maximum(w, CURVATURE_FLOOR)) @ v.T)


def _curvatures(
    xs: F64, merits: Callable[[list[tuple[int, Tuning]]], list[float]]
) -> list[F64]:
    """Each tank's :func:`curvature` of log(merit) at its log-gains ``xs[k]``, from one batch
    of ``merits`` of (tank index, tuning) at each point and its :func:`_probes`."""
    h = CURVATURE_STEP
    probes = [(k, context.from_log([float(v) for v in p])) for k, x in enumerate(xs)
              for p in [x, *_probes(x, h)]]  # fmt: skip
    got = merits(probes)
    n = 1 + len(_probes(xs[0], h))
    out = []
    for k in range(len(xs)):
        f = np.log(np.maximum(got[k * n : (k + 1) * n], 1e-9))
        out.append(curvature(float(f[0]), list(f[1:]), h))
    return out


def teacher_unit(job: dict[str, Any]) -> dict[str, Any]:
    """The privileged teacher and critic on one chunk of tanks (noise-free): each tank's best
    PID (the oracle: with ``teacher`` "robust", ``twotank.best.robust_oracles`` on the robust
    merit; else the nominal evaluation's), as log-gains, and the curvature of log(merit) there
    (the oracle's own score: merit plus its constraint penalty), so that the loss prices each
    direction of error as the tank's own judgement would. Also each tank's step-test model (the
    family's extent)."""
    torch.set_num_threads(1)
    tanks = [best.quiet(Tank(**t)) for t in job["tanks"]]
    models = batch.step_test(tanks)
    robust = job.get("teacher", "nominal") == "robust"
    limits: list[float] = []
    if robust:  # the robust best, without the caps (the margin's search adds them)
        search = best.robust_oracles(tanks, models, job["budget"], screen=job["screen"],
                                     restarts=job["restarts"], caps=False)  # fmt: skip
        os_, limits = search.oracles, search.load_limits
    else:
        os_ = best.oracles(tanks, models, job["budget"])
    found = [o.best for o in os_]
    gs = [feasible_gains(*clip_bounds(f.gains, BOUNDS).pid) for f in found]
    xs = _logs(gs)

    def merits(probes: list[tuple[int, Tuning]]) -> list[float]:
        if robust:
            return [penalised(sc.merit, sc.excess)
                    for sc in best.robust_scores(probes, tanks, limits)]  # fmt: skip
        return [merit(iae, os_, best.MAX_OS) for iae, os_ in best.evaluate_many(probes, tanks)]

    hess = _curvatures(xs, merits)
    fits = [(m.sopdt.k_pct, m.sopdt.tau, m.sopdt.theta, m.sopdt.tau2) for m in models]
    return {"x": xs.tolist(), "iae": [f.iae for f in found], "model": fits,
            "hess": np.array(hess).tolist(), "limit": limits or [math.inf] * len(tanks)}  # fmt: skip


def margin_unit(job: dict[str, Any]) -> dict[str, Any]:
    """The robust teacher's second search on one chunk (``twotank.best.robust_margin``): from
    each tank's robust best (``job["x"]``, log-gains), the target held inside the constraints
    by the margins, as log-gains, and the curvature of log(merit) there under the same
    tightened constraints (as :func:`teacher_unit`)."""
    torch.set_num_threads(1)
    tanks = [best.quiet(Tank(**t)) for t in job["tanks"]]
    models = batch.step_test(tanks)
    starts = [context.from_log([float(v) for v in x]) for x in job["x"]]
    search = best.robust_margin(tanks, models, starts, job["budget"], os_margin=job["os"],
                                iae_margin=job["iae"])  # fmt: skip
    gs = [feasible_gains(*clip_bounds(o.best.gains, BOUNDS).pid) for o in search.oracles]
    xs = _logs(gs)
    hess = _curvatures(xs, lambda probes: [penalised(sc.merit, sc.excess)
                                           for sc in search.scores(probes, tanks)])  # fmt: skip
    return {"x": xs.tolist(), "iae": [o.best.iae for o in search.oracles],
            "feasible": [o.best.feasible for o in search.oracles],
            "hess": np.array(hess).tolist()}  # fmt: skip


def rollout_unit(job: dict[str, Any]) -> dict[str, Any]:
    """One chunk's rollouts of one round: contexts and the teacher's targets."""
    torch.set_num_threads(1)
    tanks = [Tank(**t) for t in job["tanks"]]
    best_x = np.asarray(job["best_x"], dtype=np.float64)
    hess = np.asarray(job["hess"], dtype=np.float32)
    rng = np.random.default_rng(job["seed"])
    model = None
    if job["model"] is not None:
        model = meta.ContextTuner(hidden=job["hidden"])
        model.load_state_dict(torch.load(io.BytesIO(job["model"]), weights_only=True))
        model.eval()
    ctxs, targets = [], []
    for r in range(job["repeats"]):
        starts = _starts(tanks, rng)
        if model is None:
            propose = scripted(best_x, rng, job["factor"])
        else:
            propose = by_model(model, rng, job["factor"], job["explore"])
        plants = draw_plants(len(tanks), job["episodes"], job.get("perturb", 0.0), rng)
        ctx, _ = rollout(tanks, starts, propose, episodes=job["episodes"],
                         seed=job["seed"] * 31 + r, plants=plants)  # fmt: skip
        ctxs.append(ctx)
        targets.append(best_x)
    return {"ctx": np.concatenate(ctxs), "y": np.concatenate(targets).astype(np.float32),
            "h": np.concatenate([hess] * job["repeats"])}  # fmt: skip


# ----- training ----------------------------------------------------------------------------
def train_round(
    model: meta.ContextTuner,
    opt: torch.optim.Optimizer,
    ctx: F32,
    y: F32,
    hess: F32 | None,
    *,
    steps: int,
    batch_size: int,
    seed: int,
) -> float:
    """``steps`` Adam steps on (contexts, teacher log-gains); the last 100 steps' mean loss.

    With ``hess`` (each rollout's tank's curvature of log(merit) at its best PID), the loss
    after each episode is ``d' H d / 2`` for the error ``d`` in log-gains (the predicted
    log(IAE / best IAE) of the proposal, a quadratic critic that sees the tank), plus a tenth of
    the Huber loss of ``d`` (far from the best, where the quadratic no longer holds, it keeps
    the way there); without, the Huber loss alone, weighted by ``LOSS_WEIGHTS``."""
    gen = torch.Generator().manual_seed(seed)
    xs, ys = torch.from_numpy(ctx), torch.from_numpy(y)
    hs = None if hess is None else torch.from_numpy(np.asarray(hess, dtype=np.float32))
    w = torch.tensor(LOSS_WEIGHTS)
    losses: list[float] = []
    model.train()
    for _ in range(steps):
        idx = torch.randint(0, len(xs), (min(batch_size, len(xs)),), generator=gen)
        pred = model(xs[idx])
        target = ys[idx][:, None, :].expand_as(pred)
        err = torch.nn.functional.huber_loss(pred, target, reduction="none", delta=0.5)
        if hs is None:
            loss = (err * w).mean()
        else:
            d = pred - target
            quad = 0.5 * torch.einsum("bti,bij,btj->bt", d, hs[idx], d)
            loss = quad.mean() + 0.1 * err.mean()
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        losses.append(float(loss.detach()))
    model.eval()
    return float(np.mean(losses[-100:]))


# ----- the held-out check ------------------------------------------------------------------
AT = (1, 3, 10)


def heldout_check(
    model: meta.ContextTuner,
    *,
    factor: float,
    budget: int = 80,
    seed: int = 0,
    teacher: str = "nominal",
    model_episodes: int = 0,
) -> dict[str, Any]:
    """The tuner on the held-out split in process: from the paper's kp = 2 and kp = 4 starts
    (scaled by the step test's K), the noise on, ten episodes; the gains after 1, 3 and 10
    judged on each tank's noise-free evaluation against its best PID (the oracle, ``budget``
    evaluations). With ``teacher`` "robust", judged on the robust merit against the tank's
    robust best, and each judged tuning's constraints checked (``infeasible10``: after 10
    episodes, over an overshoot limit or the reference's load IAE). After each of the first
    ``model_episodes`` episodes the agent also proposes from a model identified from its
    episodes (:func:`with_model`). The Ms check of the real path is not applied here
    (bench.meta runs the real path)."""
    held = family.heldout()
    quiet = [best.quiet(t) for t in held]
    models = batch.step_test(quiet)
    robust = teacher == "robust"
    search = None
    if robust:
        search = best.robust_oracles(quiet, models, budget)
        bests = [o.best for o in search.oracles]
    else:
        bests = [o.best for o in best.oracles(quiet, models, budget)]

    def judge(gs: Sequence[Tuning]) -> list[tuple[float, bool]]:
        if search is not None:
            scores = search.scores(list(enumerate(gs)), quiet)
            return [(sc.merit, sc.feasible) for sc in scores]
        return [(e.iae, True) for e in batch.evaluate(quiet, gs)]

    rows: list[dict[str, Any]] = []
    for kp0 in (2.0, 4.0):
        starts = [scaled_start(kp0, m.fopdt.k_pct) for m in models]
        propose = by_model(model, None, factor)
        if model_episodes:
            propose = with_model(propose, factor, model_episodes)
        _, hist = rollout(held, starts, propose, episodes=max(AT) + 1, seed=seed)
        judged = [judge(gs) for gs in [starts] + [hist[ep] for ep in AT]]
        for k in range(len(held)):
            rows.append({"tank": k, "kp0": kp0, "best": bests[k].iae, "start": judged[0][k][0],
                         **{f"at{ep}": judged[j + 1][k][0] for j, ep in enumerate(AT)},
                         "feasible10": judged[-1][k][1]})  # fmt: skip
    out: dict[str, Any] = {"rows": rows, "judged_on": "robust merit" if robust else "nominal IAE"}
    for ep in AT:
        r = [row[f"at{ep}"] / row["best"] for row in rows]
        out[f"median{ep}"], out[f"worst{ep}"] = float(np.median(r)), float(np.max(r))
    out["worse_than_start"] = sum(row[f"at{max(AT)}"] > row["start"] for row in rows)
    out["infeasible10"] = sum(not row["feasible10"] for row in rows)
    return out


# ----- the whole job -----------------------------------------------------------------------
def _save_npz(path: Path, **arrays: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    tmp.replace(path)


def _model_bytes(model: meta.ContextTuner) -> bytes:
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    return buf.getvalue()


class Pretraining:
    """The job, unit by unit, resumable from its work directory."""

    def __init__(
        self,
        cfg: PretrainConfig,
        out: Path,
        *,
        ranges: tuple[family.Range, ...] = family.RANGES,
        family_file: str | None = None,
        workers: int = 1,
        address: str | None = None,
        resume: bool = False,
        say: Callable[[str], None] = print,
    ) -> None:
        self.cfg, self.out, self.ranges = cfg, out, ranges
        self.family_file = family_file
        self.workers, self.address, self.say = workers, address, say
        self.work = out.with_name(out.name + ".work")
        if self.work.exists() and not resume:
            raise FileExistsError(
                f"{self.work} holds a previous pretraining: --resume continues it, or remove it"
            )
        self.work.mkdir(parents=True, exist_ok=True)
        meta_file = self.work / "job.json"
        job = {"config": cfg.model_dump(), "family": family_file}
        if meta_file.exists():
            before = json.loads(meta_file.read_text(encoding="utf-8"))
            if before != job:
                raise ValueError(f"{self.work} was started with other settings: {before}")
        else:
            meta_file.write_text(json.dumps(job, indent=1), encoding="utf-8")
        self.tanks = family.sample(cfg.tanks, cfg.seed, ranges)
        self.t0 = time.monotonic()
        self.timing: dict[str, float] = {}
        self.reused: dict[str, str] = {}  # units a resumed run read from the work directory
        self.model_ranges: dict[str, tuple[float, float]] = {}

    def _chunks(self) -> list[list[dict[str, Any]]]:
        c = self.cfg.chunk
        return [[t.model_dump() for t in self.tanks[i : i + c]] for i in range(0, len(self.tanks), c)]

    def _map(
        self, stage: str, fn: Callable[[dict[str, Any]], dict[str, Any]], jobs: list[dict[str, Any]],
        paths: list[Path], save: Callable[[Path, dict[str, Any]], None],
    ) -> None:  # fmt: skip
        todo = [(j, p) for j, p in zip(jobs, paths, strict=True) if not p.exists()]
        done0 = len(jobs) - len(todo)
        if done0:
            self.reused[stage] = f"{done0} of {len(jobs)}"
        if not todo:
            return
        t0 = time.monotonic()

        def on_done(i: int, result: dict[str, Any], done: int) -> None:
            save(todo[i][1], result)
            el = time.monotonic() - t0
            left = el / done * (len(todo) - done)
            self.say(f"rl-agent pretrain [{stage} {done0 + done}/{len(jobs)}] "
                     f"elapsed {el / 60:.1f} min, about {left / 60:.1f} min left in this stage")  # fmt: skip

        cluster.map_tasks(fn, [j for j, _ in todo], on_done=on_done)
        self.timing[stage] = self.timing.get(stage, 0.0) + time.monotonic() - t0

    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        with cluster.session(address=self.address, workers=self.workers):
            return self._run(cfg)

    def _run(self, cfg: PretrainConfig) -> dict[str, Any]:
        chunks = self._chunks()
        tpaths = [self.work / f"teacher-{k:03d}.npz" for k in range(len(chunks))]
        tjobs = [{"tanks": c, "budget": cfg.budget, "teacher": cfg.teacher, "screen": cfg.screen,
                  "restarts": cfg.restarts} for c in chunks]  # fmt: skip
        self._map("teacher", teacher_unit, tjobs, tpaths,
                  lambda p, r: _save_npz(p, x=np.array(r["x"]), iae=np.array(r["iae"]),
                                         model=np.array(r["model"]), hess=np.array(r["hess"]),
                                         limit=np.array(r["limit"])))  # fmt: skip
        best_x = [np.load(p)["x"] for p in tpaths]
        hess = [np.load(p)["hess"] for p in tpaths]
        if cfg.teacher == "robust" and cfg.margin_budget:
            mpaths = [self.work / f"margin-{k:03d}.npz" for k in range(len(chunks))]
            mjobs = [{"tanks": c, "x": best_x[k].tolist(), "budget": cfg.margin_budget,
                      "os": cfg.margin_os, "iae": cfg.margin_iae} for k, c in enumerate(chunks)]  # fmt: skip
            self._map("teacher's margin", margin_unit, mjobs, mpaths,
                      lambda p, r: _save_npz(p, x=np.array(r["x"]), iae=np.array(r["iae"]),
                                             feasible=np.array(r["feasible"]),
                                             hess=np.array(r["hess"])))  # fmt: skip
            best_x = [np.load(p)["x"] for p in mpaths]
            hess = [np.load(p)["hess"] for p in mpaths]
        fits = np.concatenate([np.load(p)["model"] for p in tpaths])
        self.model_ranges = {k: (float(fits[:, j].min()), float(fits[:, j].max()))
                             for j, k in enumerate(("k", "tau_s", "theta_s", "tau2_s"))}  # fmt: skip
        torch.manual_seed(cfg.seed)
        model = meta.ContextTuner(hidden=cfg.hidden)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        data_c: list[F32] = []
        data_y: list[F32] = []
        data_h: list[F32] = []
        losses: list[float] = []
        for rnd in range(cfg.rounds + 1):
            mpath = self.work / f"model-{rnd}.pt"
            jobs = [{"tanks": c, "best_x": best_x[k].tolist(), "hess": hess[k].tolist(), "seed": cfg.seed * 100_003 + rnd * 1009 + k,
                     "repeats": cfg.repeats, "episodes": cfg.episodes, "factor": cfg.factor,
                     "perturb": cfg.perturb,
                     "explore": cfg.explore, "hidden": cfg.hidden,
                     "model": None if rnd == 0 else _model_bytes(model)}
                    for k, c in enumerate(chunks)]  # fmt: skip
            rpaths = [self.work / f"round-{rnd}-{k:03d}.npz" for k in range(len(chunks))]
            if not mpath.exists():
                self._map(f"round {rnd} rollouts", rollout_unit, jobs, rpaths,
                          lambda p, r: _save_npz(p, ctx=r["ctx"], y=r["y"], h=r["h"]))  # fmt: skip
            for p in rpaths:
                with np.load(p) as z:
                    data_c.append(z["ctx"])
                    data_y.append(z["y"])
                    data_h.append(z["h"])
            if mpath.exists():
                self.reused[f"round {rnd} training"] = mpath.name
                blob = torch.load(mpath, weights_only=True)
                model.load_state_dict(blob["model"])
                opt.load_state_dict(blob["opt"])
                losses = list(blob["losses"])
                continue
            t0 = time.monotonic()
            ctx, y, hs = np.concatenate(data_c), np.concatenate(data_y), np.concatenate(data_h)
            if rnd == 0:
                model.normalise(torch.from_numpy(ctx))
            loss = train_round(model, opt, ctx, y, hs if cfg.loss == "cost" else None,
                               steps=cfg.steps, batch_size=cfg.batch_size, seed=cfg.seed * 7 + rnd)  # fmt: skip
            losses.append(loss)
            buf = io.BytesIO()
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "losses": losses}, buf)
            tmp = mpath.with_name(mpath.name + ".tmp")
            tmp.write_bytes(buf.getvalue())
            tmp.replace(mpath)
            self.timing["training"] = self.timing.get("training", 0.0) + time.monotonic() - t0
            self.say(f"rl-agent pretrain [round {rnd}/{cfg.rounds}] {len(ctx)} rollouts, "
                     f"loss {loss:.4f}, elapsed {(time.monotonic() - self.t0) / 60:.1f} min")  # fmt: skip
        t0 = time.monotonic()
        check = heldout_check(model, factor=cfg.factor, budget=cfg.check_budget, seed=cfg.seed,
                              teacher=cfg.teacher, model_episodes=cfg.model_episodes)  # fmt: skip
        self.timing["held-out check"] = time.monotonic() - t0
        card = self.card(check, losses)
        meta.save(model, self.out, card)
        self.out.with_suffix(".md").write_text(model_card_text(card), encoding="utf-8")
        return card

    def card(self, check: dict[str, Any], losses: list[float]) -> dict[str, Any]:
        cfg = self.cfg
        fam = [{"field": r.field, "lo": r.lo, "hi": r.hi, "scale": r.scale, "unit": r.unit,
                "choices": list(r.choices)} for r in self.ranges]  # fmt: skip
        return {
            "command": f"rl-agent pretrain --out {self.out} --seed {cfg.seed} --tanks {cfg.tanks}"
            + f" --workers {self.workers}" + (f" --family {self.family_file}" if self.family_file else ""),
            "config": cfg.model_dump(),
            "family": fam,
            "family_file": self.family_file,
            "heldout_split": family.HELDOUT,
            "model_ranges": self.model_ranges,
            "rollouts": (cfg.rounds + 1) * cfg.repeats * cfg.tanks,
            "gradient_steps": (cfg.rounds + 1) * cfg.steps,
            "oracle_evaluations": (cfg.budget + cfg.margin_budget) * cfg.tanks,
            "plant_s": (cfg.rounds + 1) * cfg.repeats * cfg.tanks * (SETTLE_S + cfg.episodes * (HOLD_S + 1)),
            "losses": losses,
            "workers": self.workers if not self.address else f"cluster {self.address}",
            "wall_s": {k: round(v, 1) for k, v in self.timing.items()},
            "units_reused": self.reused,
            "factor": cfg.factor,
            "bounds": BOUNDS.model_dump(),
            "heldout": {k: v for k, v in check.items() if k != "rows"},
            "heldout_rows": check["rows"],
        }


def model_card_text(card: dict[str, Any]) -> str:
    """The model card as Markdown (written beside the model file)."""
    cfg = card["config"]
    h = card["heldout"]
    robust = cfg.get("teacher", "nominal") == "robust"
    if robust:
        teacher = (
            f"the robust oracle (the mean IAE over nominal, valve at 50 % and flow Gain halved; "
            f"% OS <= 10 / 20, a load step no worse than SIMC Tc = 20's) with {cfg['budget']} "
            f"robust scores each ({cfg['screen']} spread starts, {cfg['restarts']} restarts; "
            f"{card['oracle_evaluations']:,} scores)"
        )
        if cfg.get("margin_budget"):
            teacher += (
                f", then held inside those constraints by {cfg['margin_os']:g} points of "
                f"overshoot and {cfg['margin_iae']:.0%} of the load IAE, each condition's IAE "
                f"also no worse than SIMC's (a {cfg['margin_budget']}-score search from it, "
                "so that the tuner's own error does not cross them)"
            )
        plants = (f"; {cfg['perturb']:.0%} of the episodes on a changed plant (valve at 50 % or "
                  "flow Gain halved, drawn per tank and episode)")  # fmt: skip
        judged = (f"robust merit over the tank's robust best (the robust oracle, "
                  f"{cfg['check_budget']} scores)")  # fmt: skip
    else:
        teacher = (f"the oracle with {cfg['budget']} evaluations each "
                   f"({card['oracle_evaluations']:,} evaluations)")  # fmt: skip
        plants = ""
        judged = "IAE over the tank's best PID"
    lines = [
        "# Model card: tanklab context tuner",
        "",
        "A GRU over the episodes a level loop has run (the HMI's recorded response to each "
        "training step under the gains in force) that proposes the next PID gains. Pretrained "
        "over simulated two-tank rigs against a privileged teacher (each training tank's "
        + ("robust " if robust else "") + "best PID by the oracle); it never sees a tank's model.",
        "",
        f"Rebuild: `{card['command']}` (seed {cfg['seed']}).",
        "",
        "## Family",
        "",
        "| field | range | scale |",
        "|---|---|---|",
    ]
    for r in card["family"]:
        rng = ", ".join(f"{c:g}" for c in r["choices"]) if r["choices"] else f"{r['lo']:g} .. {r['hi']:g}"
        lines.append(f"| {r['field']} | {rng} {r['unit']} | {r['scale']} |")
    lines += [
        "",
        f"Held-out split `{card['heldout_split']}` (20 tanks, the paper's rig first) is never drawn.",
        "",
        "## Training",
        "",
        f"- {cfg['tanks']} training tanks, teacher: {teacher}",
        f"- {cfg['rounds'] + 1} rounds (1 scripted, {cfg['rounds']} DAgger), {card['rollouts']:,} "
        f"rollouts of {cfg['episodes']} episodes, {card['plant_s'] / 3600:,.0f} plant hours{plants}",
        f"- {card['gradient_steps']:,} Adam steps (lr {cfg['lr']}, batch {cfg['batch_size']}), "
        f"final loss {card['losses'][-1]:.4f}",
        f"- step limit: each gain within x/÷ {cfg['factor']:g} per episode (kd also up to {TD_S:g} s x kp), "
        f"bounds {card['bounds']}",
        f"- compute: {card['workers']} worker(s); wall s by stage {card['wall_s']}"
        + (f"; units read from the work directory of an earlier run (their time is that run's, "
           f"not counted here): {card['units_reused']}" if card.get("units_reused") else ""),
        "",
        "## Held-out results (in process, noise on, without the real path's Ms check)",
        "",
        f"The {judged}, 20 tanks x 2 starts (paper kp = 2, 4 scaled by 3.44 / K):",
        "",
        "| after episodes | median | worst |",
        "|---|---|---|",
        *[f"| {ep} | {h[f'median{ep}']:.3f} | {h[f'worst{ep}']:.3f} |" for ep in AT],
        "",
        f"Runs ending worse than their start: {h['worse_than_start']} of 40."
        + (f" Runs ending over a constraint: {h['infeasible10']} of 40." if robust else ""),
        "The real path's figures (soft-PLC over Modbus, the Ms check on every write) are "
        + ("`python -m bench.robust --card`'s." if robust else "`python -m bench.meta`'s."),
        "",
    ]
    return "\n".join(lines)
