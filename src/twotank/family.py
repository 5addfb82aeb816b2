"""The family of two-tank rigs: parameter ranges, a seeded sampler and a held-out split.

Each parameter of a :class:`~twotank.tank.Tank` has a range that covers physically sensible
bench-top two-tank rigs (``RANGES``): the top tank's and the outlet pipe's radius, the pump's
capacity, each of the four small lags, the sample line's dead time, the outflow valve, the
level noise, the level transmitter's span (50, 100 or 200 cm) and the operating level in % of
it. The paper's rig is a member.

- ``sample(n, seed)`` draws members: radii and the pump's capacity log-uniformly (they scale the
  plant), the rest uniformly, the span from its three values; a draw whose pump cannot hold its
  operating level (``Tank``'s own check) is drawn again. It never returns a held-out member,
  nor one within ``HOLDOUT_RADIUS`` of one (in the unit cube of the ranges).
- ``heldout()`` is the split named ``HELDOUT``: the paper's rig first, then 19 members drawn from
  a stream of their own. Pretraining samples with ``sample``, so it never sees them; the
  benchmarks judge on them.
"""

from __future__ import annotations

import hashlib
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from hc900 import Tuning, paper_start
from loopmath.oracle import feasible_gains
from twotank.tank import Tank, TankInvalid

Scale = Literal["log", "linear", "choice"]


@dataclass(frozen=True)
class Range:
    """One parameter's range in the family."""

    field: str
    lo: float
    hi: float
    scale: Scale
    unit: str
    choices: tuple[float, ...] = ()

    def draw(self, u: float) -> float:
        """The value at ``u`` in [0, 1) of this range."""
        if self.scale == "choice":
            return self.choices[min(int(u * len(self.choices)), len(self.choices) - 1)]
        if self.scale == "log":
            return math.exp(math.log(self.lo) + u * (math.log(self.hi) - math.log(self.lo)))
        return self.lo + u * (self.hi - self.lo)

    def unit_of(self, value: float) -> float:
        """Where ``value`` lies in the range, 0 .. 1 (the inverse of ``draw``)."""
        if self.scale == "choice":
            i = min(range(len(self.choices)), key=lambda k: abs(self.choices[k] - value))
            return (i + 0.5) / len(self.choices)
        if self.scale == "log":
            return (math.log(value) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
        return (value - self.lo) / (self.hi - self.lo)

    def contains(self, value: float) -> bool:
        if self.scale == "choice":
            return any(abs(value - c) <= 1e-9 * c for c in self.choices)
        return self.lo - 1e-12 <= value <= self.hi + 1e-12


RANGES: tuple[Range, ...] = (
    Range("r_tank_cm", 8.0, 20.0, "log", "cm"),
    Range("r_pipe_cm", 0.35, 0.8, "log", "cm"),
    Range("f_max_lpm", 30.0, 120.0, "log", "L/min"),
    Range("tau_p_s", 0.5, 4.0, "linear", "s"),
    Range("tau_in_s", 0.5, 4.0, "linear", "s"),
    Range("tau_out_s", 0.5, 4.0, "linear", "s"),
    Range("tau_m_s", 0.5, 4.0, "linear", "s"),
    Range("dead_time_s", 0.0, 20.0, "linear", "s"),
    Range("valve_pct", 40.0, 100.0, "linear", "%"),
    Range("noise_cm", 0.0, 0.03, "linear", "cm"),
    Range("span_cm", 50.0, 200.0, "choice", "cm", (50.0, 100.0, 200.0)),
    Range("level_pct", 30.0, 80.0, "linear", "% of span"),
)
PAPER_K = 3.44  # the paper's FOPDT gain, % per %: its starts are for it


def scaled_start(init_kp: float, k_pct: float) -> Tuning:
    """The paper's start from ``init_kp`` (ki = kp/60, kd = 0.01 kp) scaled by 3.44 / K, for a
    tank of gain ``k_pct`` (% of the level span per % of output), as an HC900 holds it."""
    g = paper_start(init_kp * PAPER_K / k_pct)
    return feasible_gains(g.kp, g.ki, g.kd)


HELDOUT = "heldout-v1"
HELDOUT_SIZE = 20
HOLDOUT_RADIUS = 0.05  # in the unit cube of the ranges (Euclidean, continuous ranges only)
_MAX_DRAWS = 1000


def _stream(name: str, seed: int) -> np.random.Generator:
    digest = hashlib.sha256(f"tanklab-family:{name}:{seed}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


def _draw(rng: np.random.Generator, ranges: tuple[Range, ...] = RANGES) -> Tank:
    for _ in range(_MAX_DRAWS):
        values = {r.field: r.draw(float(rng.random())) for r in ranges}
        try:
            return Tank.from_data(values, source="family")
        except TankInvalid:
            continue  # a pump too small for its level: draw again
    raise RuntimeError("the family's ranges admit no tank")  # pragma: no cover


def in_family(tank: Tank) -> list[str]:
    """The fields of ``tank`` outside the family's ranges (empty: a member)."""
    return [r.field for r in RANGES if not r.contains(float(getattr(tank, r.field)))]


def _unit(tank: Tank) -> np.ndarray:
    return np.array(
        [r.unit_of(float(getattr(tank, r.field))) for r in RANGES if r.scale != "choice"]
    )


def heldout() -> list[Tank]:
    """The held-out split: the paper's rig, then 19 members of a stream pretraining never uses."""
    rng = _stream(HELDOUT, 0)
    return [Tank(), *(_draw(rng) for _ in range(HELDOUT_SIZE - 1))]


def _near_heldout(tank: Tank, held: np.ndarray) -> bool:
    return bool(np.min(np.linalg.norm(held - _unit(tank), axis=1)) < HOLDOUT_RADIUS)


def sample(n: int, seed: int, ranges: tuple[Range, ...] = RANGES) -> list[Tank]:
    """``n`` members for training, seeded; none of them held out or near a held-out member.
    ``ranges``: another family's (:func:`load_ranges`); the held-out split stays this one's."""
    if n < 0:
        raise ValueError(f"n must be >= 0, not {n}")
    rng = _stream("train", seed)
    held = np.array([_unit(t) for t in heldout()])
    out: list[Tank] = []
    while len(out) < n:
        t = _draw(rng, ranges)
        if not _near_heldout(t, held):
            out.append(t)
    return out


def _limits(name: str) -> tuple[float, float]:
    """The physical bounds ``Tank`` puts on a field (its ge/gt and le/lt)."""
    lo, hi = -math.inf, math.inf
    for m in Tank.model_fields[name].metadata:
        lo = float(getattr(m, "ge", getattr(m, "gt", lo)))
        hi = float(getattr(m, "le", getattr(m, "lt", hi)))
    return lo, hi


def load_ranges(path: str | Path) -> tuple[Range, ...]:
    """Another family, from a TOML file's ``[family]`` table: ``field = [lo, hi]`` for any of
    the ranges' fields (``span_cm``: its choices), the rest as ``RANGES``. ValueError naming the
    file and the field for an unknown field, a range upside down, or one outside the physical
    bounds of a tank."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"{path}: {e}") from e
    table = data.get("family")
    if not isinstance(table, dict) or set(data) - {"family"}:
        raise ValueError(f"{path}: expected one [family] table of field = [lo, hi]")
    by_name = {r.field: r for r in RANGES}
    out = dict(by_name)
    for name, value in table.items():
        if name not in by_name:
            raise ValueError(f"{path}: family.{name}: unknown field; ranges exist for "
                             f"{', '.join(by_name)}")  # fmt: skip
        r = by_name[name]
        if not (isinstance(value, list) and value and all(isinstance(v, (int, float)) for v in value)):
            raise ValueError(f"{path}: family.{name}: a list of numbers, [lo, hi], not {value!r}")
        vals = [float(v) for v in value]
        lo, hi = _limits(name)
        bad = [v for v in vals if not lo <= v <= hi]
        if bad:
            raise ValueError(f"{path}: family.{name}: {bad[0]:g} is outside a tank's {lo:g} .. {hi:g}")
        if r.scale == "choice":
            out[name] = Range(name, min(vals), max(vals), "choice", r.unit, tuple(sorted(vals)))
            continue
        if len(vals) != 2 or vals[0] > vals[1]:
            raise ValueError(f"{path}: family.{name}: [lo, hi] with lo <= hi, not {value!r}")
        if r.scale == "log" and vals[0] <= 0:
            raise ValueError(f"{path}: family.{name}: a log range needs lo > 0")
        out[name] = Range(name, vals[0], vals[1], r.scale, r.unit)
    return tuple(out[r.field] for r in RANGES)
