"""Replay memory built from the HMI's process data.

Rows are level-loop samples. Within a run of contiguous samples of one training episode
(consecutive scans of one PLC run, no gap, restart or reconnect between them), the PID's
observation is rebuilt from the recorded PV, setpoint, output and pre-saturation output,
exactly as the PLC computed it, and every window of ``history`` observations becomes a state.
Transitions never cross an episode boundary or a recorded gap: an episode's u_t, r_t and s'
all lie inside it. Its first states may look back at the contiguous samples just before it
(the plant's real past, whatever the gains were), so that the step itself, the proportional
kick and the start of the response are learned from, rather than lost to an empty history.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import torch

from hc900 import pid_law
from hmi_client.data import FLAG_GAP, FLAG_RECONNECT, FLAG_RESTART, Row
from rl_agent.networks import OBS_DIM
from rl_agent.rewards import DU2_WEIGHT, reward
from rl_agent.td3 import Batch

F64 = npt.NDArray[np.float64]
BREAKS = (FLAG_GAP, FLAG_RESTART, FLAG_RECONNECT)
FILTER_WARMUP = 6  # samples for the derivative filter to forget its unknown start (Tf^6 ~ 1e-6)


class Segment(NamedTuple):
    """Contiguous samples; ``rows[start:]`` belong to one episode, ``rows[:start]`` are the
    samples just before it (its lead: the plant's real past, used only as state history)."""

    rows: list[Row]
    start: int


def segments(rows: Sequence[Row], episodes: set[int], every: int, lead: int = 0) -> list[Segment]:
    """Runs of contiguous samples, each inside one of ``episodes``, with up to ``lead``
    contiguous samples before each (same PLC run, no gap, restart or reconnect between)."""
    out: list[Segment] = []
    run: list[Row] = []  # the current contiguous run, any episode
    cur = -1  # index in ``run`` where the current episode's samples start, -1 for none

    def close() -> None:
        if cur >= 0 and len(run) - cur > 1:
            lo = max(0, cur - lead)
            out.append(Segment(run[lo:], cur - lo))

    for r in rows:
        contiguous = (
            run
            and r.plc_run == run[-1].plc_run
            and r.scan - run[-1].scan == every
            and not any(r.has(f) for f in BREAKS)
        )
        if not contiguous:
            close()
            run, cur = [], -1
        elif cur >= 0 and r.episode != run[-1].episode:
            close()
            cur = -1
        if cur < 0:
            run = run[-lead:] if lead else []  # only the lead is needed before one
        run.append(r)
        if cur < 0 and r.episode in episodes:
            cur = len(run) - 1
    close()
    return out


def observations(
    seg: Sequence[Row], dt: float, tf: float, pv_span: tuple[float, float]
) -> tuple[F64, F64, F64]:
    """o_t for t = 1..n-1 of a segment (row 0 only seeds the differences), with e_t and u_t;
    the recorded PV and setpoint (engineering units) in % of ``pv_span``, as the PID sees them."""
    y = pid_law.percent(np.array([r.pv for r in seg]), pv_span)
    sp = pid_law.percent(np.array([r.sp for r in seg]), pv_span)
    u = np.array([r.out for r in seg])
    u_hat = np.array([r.u_hat for r in seg])
    obs = pid_law.features_of_samples(y, sp, u, u_hat, dt, tf)
    return obs, (sp - y)[1:], u[1:]


@dataclass
class Transitions:
    """(s, u, r, s', discount): with n-step returns r is the discounted sum of the next n
    rewards, s' the state n samples on and discount gamma^n (fewer at a segment's end)."""

    s: F64  # (N, H, 5)
    u: F64  # (N, 1)
    r: F64  # (N, 1)
    s2: F64  # (N, H, 5)
    discount: F64  # (N, 1)
    r1: F64  # (N, 1) the one-step rewards (for the episode's return)

    def __len__(self) -> int:
        return len(self.u)


def n_step(r: F64, n: int, gamma: float) -> tuple[F64, F64, npt.NDArray[np.int64]]:
    """For one segment's one-step rewards r_0..r_{m-1}: R_t = sum_{k<n} gamma^k r_{t+k} (cut at
    the segment's end), the bootstrap discount gamma^k and the index t + k - 1 of the transition
    whose s' is bootstrapped from."""
    m = len(r)
    out, disc, last = np.zeros(m), np.zeros(m), np.zeros(m, dtype=np.int64)
    for t in range(m):
        k = min(n, m - t)
        out[t] = float(np.dot(gamma ** np.arange(k), r[t : t + k]))
        disc[t], last[t] = gamma**k, t + k - 1
    return out, disc, last


def transitions(
    rows: Sequence[Row],
    episodes: set[int],
    *,
    every: int,
    dt: float,
    tf: float,
    history: int,
    reward_name: str,
    pv_span: tuple[float, float],
    reward_scale: float = 1.0,
    n: int = 1,
    gamma: float = 0.99,
    du2_weight: float = DU2_WEIGHT,
) -> Transitions:
    """(s, u, r, s', discount) from process data; r_t = -cost(e_{t+1}, u_t - u_{t-1}), summed
    over ``n`` steps (never past the segment, so never across an episode or a gap). States and
    errors are in % of ``pv_span``, the level transmitter's range from the register map."""
    ss, us, rs, s2s, ds, r1s = [], [], [], [], [], []
    for seg, start in segments(rows, episodes, every, lead=FILTER_WARMUP + history):
        obs, e, u = observations(seg, dt, tf, pv_span)
        # u_t is row t+1's output: the first action of the episode is t = start - 1 (the step's
        # proportional kick), when enough lead came before it to fill the history
        first = max(FILTER_WARMUP + history - 1, start - 1)
        ts = range(first, len(obs) - 1)
        if not ts:
            continue
        du = np.array([u[t] - obs[t, 4] for t in ts])  # u_t - u_{t-1}
        r1 = reward(reward_name, e[first + 1 : len(obs)], du, du2_weight) * reward_scale
        rn, disc, last = n_step(np.asarray(r1, dtype=float), n, gamma)
        for i, t in enumerate(ts):
            ss.append(obs[t - history + 1 : t + 1])
            t2 = ts[last[i]]
            s2s.append(obs[t2 - history + 2 : t2 + 2])
            us.append(u[t])
        rs.append(rn)
        ds.append(disc)
        r1s.append(r1)
    if not us:
        empty, none = np.zeros((0, history, OBS_DIM)), np.zeros((0, 1))
        return Transitions(empty, none, none.copy(), empty.copy(), none.copy(), none.copy())

    def col(xs: list[F64]) -> F64:
        return np.concatenate(xs).astype(float).reshape(-1, 1)

    return Transitions(
        np.array(ss), np.array(us)[:, None], col(rs), np.array(s2s), col(ds), col(r1s)
    )


class ReplayBuffer:
    """A ring of the last ``size`` transitions."""

    def __init__(self, size: int, history: int, gamma: float = 0.99) -> None:
        self.size = size
        self.gamma_1 = gamma  # the one-step discount, for checkpoints without one
        self.s = np.zeros((size, history, OBS_DIM))
        self.s2 = np.zeros((size, history, OBS_DIM))
        self.u = np.zeros((size, 1))
        self.r = np.zeros((size, 1))
        self.discount = np.zeros((size, 1))
        self.ptr = 0
        self.n = 0

    def __len__(self) -> int:
        return self.n

    def add(self, tr: Transitions) -> None:
        for i in range(len(tr)):
            self.s[self.ptr], self.s2[self.ptr] = tr.s[i], tr.s2[i]
            self.u[self.ptr], self.r[self.ptr] = tr.u[i], tr.r[i]
            self.discount[self.ptr] = tr.discount[i]
            self.ptr = (self.ptr + 1) % self.size
            self.n = min(self.n + 1, self.size)

    def sample(self, batch: int, rng: np.random.Generator) -> Batch:
        idx = rng.integers(0, self.n, size=batch)
        t = torch.from_numpy
        return Batch(
            t(self.s[idx]), t(self.u[idx]), t(self.r[idx]), t(self.s2[idx]), t(self.discount[idx])
        )

    def states(self) -> torch.Tensor:
        """Every state held, (n, H, 5)."""
        return torch.from_numpy(self.s[: self.n])

    def state_dict(self) -> dict[str, object]:
        return {"s": self.s, "s2": self.s2, "u": self.u, "r": self.r, "discount": self.discount,
                "ptr": self.ptr, "n": self.n}  # fmt: skip

    def load_state_dict(self, d: dict[str, object]) -> None:
        for k in ("s", "s2", "u", "r"):
            setattr(self, k, np.asarray(d[k]))
        # a checkpoint from before n-step returns holds one-step transitions: discount gamma
        self.discount = np.asarray(d.get("discount", np.full_like(self.r, self.gamma_1)))
        self.ptr, self.n = int(d["ptr"]), int(d["n"])  # type: ignore[call-overload]
