"""``tanklab sweep``: RL runs over a grid of configurations, each run a Ray task with a soft-PLC of
its own on a free loopback port.

A run trains the agent through the lab's one path (``rl_agent.session.train_in_lab``: the HMI's
schedule and the trainer over Modbus, in lockstep, the plant held from its first scan) and
evaluates the final gains on the paper's sequence nominally and under each condition asked
for. Its PLC is seeded with the run's seed and nothing in a run reads the wall clock, so a run
gives the same numbers wherever it runs: in one process after another, on a local Ray, or on a
cluster (``--address``). The driver writes ``sweep.json`` (one entry per run) and ``report.md``
(mean ± std per configuration, with a figure).
"""

from __future__ import annotations

import asyncio
import functools
import json
import math
import os
import statistics
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import structlog
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from hc900 import Tuning
from hmi_client.analysis.evaluation import Evaluation
from hmi_client.config import PlcConnection
from hmi_client.experiments import CONDITIONS, evaluate
from labcore import cluster, logs
from loopmath.model import LoopModel
from plc_emulator.config import NOISE_CM
from rl_agent.config import AgentConfig, RewardName
from rl_agent.rewards import COSTS
from rl_agent.session import train_in_lab
from tanklab.parts import free_port, held_plc, wait_for_port

METRICS = ("iae", "ise", "tv", "tv_u", "os_pct", "st_s")


class RunConfig(BaseModel):
    """What distinguishes one configuration of the grid (seeds repeat it)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["rl"] = "rl"
    init_kp: float = Field(gt=0)
    reward: RewardName = "abs_du2"
    constrained: bool = False
    setpoints: tuple[float, ...] | None = None  # the constrained schedule's steps (RL-9: 65, 60)
    label: str = ""  # e.g. the paper's "RL-3"; else made from the fields

    @property
    def name(self) -> str:
        return self.label or (
            f"kp={self.init_kp:g} {self.reward}{' constrained' if self.constrained else ''}"
        )

    @property
    def key(self) -> str:
        c = "_c" if self.constrained else ""
        sp = "_" + "-".join(f"{x:g}" for x in self.setpoints) if self.setpoints else ""
        return f"kp{self.init_kp:g}_{self.reward}{c}{sp}".replace(".", "_")


class FixedTuning(BaseModel):
    """A tuning that is not learnt (SIMC for a Tc, the relay's): its run only evaluates it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["fixed"] = "fixed"
    label: str = Field(min_length=1)  # e.g. "SIMC Tc=20"
    key: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_]+$")  # e.g. simc_tc20
    tuning: Tuning

    @property
    def name(self) -> str:
        return self.label


class RunTiming(BaseModel):
    """How long a run trains and is judged, and the rig's noise: one owner for the fields a
    sweep, a study and each of their runs share (``[sweep]``, ``[reproduce]``, ``RunSpec``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    episodes: int = Field(default=15, ge=1, le=1000, description="training episodes per RL run")
    hold_s: float = Field(default=240.0, gt=0, description="plant s per training episode")
    eval_hold_s: float = Field(default=240.0, gt=0, description="plant s per evaluation step")
    settle_s: float = Field(default=300.0, ge=0, description="plant s of settling before a run")
    perturbed_settle_s: float = Field(
        default=900.0, ge=0, description="plant s settling under a robustness condition first"
    )
    noise_cm: float = Field(
        default=NOISE_CM, ge=0, le=5, description="level measurement noise std, cm (0 = none)"
    )

    def timing(self) -> dict[str, Any]:
        """These fields alone, for a ``RunSpec``."""
        return {k: getattr(self, k) for k in RunTiming.model_fields}


class RunSpec(RunTiming):
    """One run: a configuration (trained from a start, or fixed gains), a seed, how long it
    trains and is judged, and under which conditions."""

    config: RunConfig | FixedTuning = Field(discriminator="kind")
    seed: int = Field(ge=0)
    conditions: tuple[str, ...] = ("nominal", "valve50", "flowkp50")  # () = train only
    model: LoopModel | None = (
        None  # the agent's stability check (None: the configuration's default)
    )

    @model_validator(mode="after")
    def _conditions(self) -> RunSpec:
        bad = [c for c in self.conditions if c not in CONDITIONS]
        if bad:
            raise ValueError(
                f"conditions: choose from {', '.join(CONDITIONS)} (not {', '.join(bad)})"
            )
        if isinstance(self.config, FixedTuning) and not self.conditions:
            raise ValueError("conditions: a fixed-gains run is its evaluation; give at least one")
        return self

    @property
    def key(self) -> str:
        return f"{self.config.key}_s{self.seed}"


def run_one(spec: RunSpec, out_dir: str) -> dict[str, Any]:
    """Run ``spec`` with a soft-PLC of its own; its entry of ``sweep.json`` (a Ray task's body,
    and callable as it is: this is all a worker runs)."""
    if not structlog.is_configured():  # a Ray worker: warnings, not every write
        logs.configure(level="warning", json=False)
    t0 = time.monotonic()
    d = Path(out_dir) / spec.key
    d.mkdir(parents=True, exist_ok=True)
    port = free_port()
    plc = held_plc(port, d / "plc.log", speed="max", seed=spec.seed, noise_cm=spec.noise_cm)
    plc.start()
    try:
        wait_for_port(port, plc)
        history, evaluations = asyncio.run(_train_and_evaluate(spec, PlcConnection(port=port), d))
    finally:
        plc.stop()
    last = history[-1]
    return {
        "key": spec.key,
        "configuration": spec.config.name,
        "config": spec.config.model_dump(),
        "seed": spec.seed,
        "spec": spec.model_dump(exclude={"config", "seed"}),
        "gains": {k: last[k] for k in ("kp", "ki", "kd", "ktau")},
        "history": history,
        "metrics": {cond: ev.average.as_dict() for cond, ev in evaluations.items()},
        "evaluations": {cond: ev.model_dump(mode="json") for cond, ev in evaluations.items()},
        "wall_s": round(time.monotonic() - t0, 3),
        "data": str(d),
    }


async def _train_and_evaluate(
    spec: RunSpec, conn: PlcConnection, d: Path
) -> tuple[list[dict[str, Any]], dict[str, Evaluation]]:
    """The run's history of gains (episode 0: the start; fixed gains: that alone) and its
    evaluation under each condition."""
    c = spec.config
    if isinstance(c, FixedTuning):
        history: list[dict[str, Any]] = [{"episode": 0, **c.tuning.model_dump(exclude={"tf"})}]
    else:
        cfg = AgentConfig(seed=spec.seed, init_kp=c.init_kp, constrained=c.constrained,
                          reward=c.reward, **({"model": spec.model} if spec.model else {}))  # fmt: skip
        state = await train_in_lab(conn=conn, cfg=cfg, data_dir=d / "data", episodes=spec.episodes,
                                   hold_s=spec.hold_s, release=False, setpoints=c.setpoints)  # fmt: skip
        kp0, ki0, kd0, ktau0 = cfg.initial_gains
        history = [{"episode": 0, "kp": kp0, "ki": ki0, "kd": kd0, "ktau": ktau0}]
        history += [
            {"episode": h.episode, "kp": h.kp, "ki": h.ki, "kd": h.kd, "ktau": h.ktau,
             "return": h.ret, "iae": h.iae, "compute_s": h.compute_s}
            for h in state.history
        ]  # fmt: skip
    last = history[-1]
    g = Tuning(kp=last["kp"], ki=last["ki"], kd=last["kd"], ktau=last["ktau"])
    evaluations = {}
    for cond in spec.conditions:
        evaluations[cond] = await evaluate(
            conn, g, d / "evaluation" / cond, condition=cond, hold_s=spec.eval_hold_s,
            settle_s=spec.settle_s, perturbed_settle_s=spec.perturbed_settle_s, release=False,
        )  # fmt: skip
    return history, evaluations


# ----- the grid and the sweep --------------------------------------------------------------
class SweepConfig(RunTiming):
    """``tanklab sweep``'s settings: ``[sweep]`` in lab.toml, ``TANKLAB_SWEEP_*``, flags."""

    init_kp: tuple[float, ...] = Field(default=(4.0,), description="starting kp of the agent")
    reward: tuple[RewardName, ...] = Field(default=("abs_du2",), description="costs by name")
    constrained: bool = Field(default=False, description="the constrained training schedule")
    seeds: int = Field(default=1, ge=1, le=1000, description="runs of each configuration")
    seed: int = Field(default=0, ge=0, description="first seed")
    condition: tuple[str, ...] = Field(
        default=("nominal", "valve50", "flowkp50"), description="evaluation conditions"
    )
    out: Path = Field(default=Path("out/sweep"), description="directory for sweep.json, report")
    overwrite: bool = Field(default=False, description="replace a previous sweep in out")
    address: str | None = Field(
        default=None, description="Ray cluster to use (ray start --head's address); none: local"
    )
    workers: int | None = Field(
        default=None, ge=1, description="CPUs of a local Ray (none: the machine's)"
    )

    @field_validator("condition")
    @classmethod
    def _conditions(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        bad = [c for c in v if c not in CONDITIONS]
        if bad or not v:
            raise ValueError(
                f"choose from {', '.join(CONDITIONS)} (not {', '.join(bad) or 'none'})"
            )
        return tuple(dict.fromkeys(v))

    @field_validator("init_kp")
    @classmethod
    def _kps(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        if not v or not all(k > 0 and math.isfinite(k) for k in v):
            raise ValueError("each must be a positive number")
        return tuple(dict.fromkeys(v))

    @field_validator("reward")
    @classmethod
    def _rewards(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if not v:
            raise ValueError(f"at least one of {', '.join(COSTS)}")
        return tuple(dict.fromkeys(v))

    def runs(self) -> list[RunSpec]:
        configs = [
            RunConfig(init_kp=kp, reward=r, constrained=self.constrained)
            for kp in self.init_kp
            for r in self.reward
        ]
        return specs(configs, self)


def specs(configs: Iterable[RunConfig], cfg: SweepConfig) -> list[RunSpec]:
    """Every configuration with each of the sweep's seeds."""
    return [
        RunSpec(config=c, seed=s, conditions=cfg.condition, **cfg.timing())
        for c in configs
        for s in range(cfg.seed, cfg.seed + cfg.seeds)
    ]


def run_sweep(
    runs: Sequence[RunSpec],
    out: Path,
    *,
    address: str | None = None,
    workers: int | None = None,
    say: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True),
    on_entry: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Every run as a Ray task; the entries in the order of ``runs``, each given to
    ``on_entry`` and said as it ends."""
    runs_dir = str(out.resolve() / "runs")  # workers need not share the driver's cwd
    t0 = time.monotonic()

    def said(i: int, entry: dict[str, Any], done: int) -> None:
        if on_entry is not None:
            on_entry(entry)
        el = time.monotonic() - t0
        left = el / done * (len(runs) - done)
        m = entry["metrics"]
        iae = (m.get("nominal") or next(iter(m.values())))["iae"] if m else None
        what = (
            f"IAE {iae:.2f}" if iae is not None else f"{len(entry['history']) - 1} episodes trained"
        )
        say(f"tanklab sweep [{done}/{len(runs)}] {entry['key']}: {what} in "
            f"{entry['wall_s']:.0f} s (elapsed {el / 60:.1f} min, about {left / 60:.1f} min "
            "left)")  # fmt: skip

    with cluster.session(address=address, workers=workers):
        return cluster.map_tasks(
            functools.partial(run_one, out_dir=runs_dir), list(runs), on_done=said
        )


# ----- what a sweep writes -----------------------------------------------------------------
def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    v = [x for x in values if not math.isnan(x)]
    if not v:
        return math.nan, math.nan
    return statistics.fmean(v), statistics.stdev(v) if len(v) > 1 else 0.0


def summary(entries: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per configuration: runs, and mean ± std over its runs of each metric under each
    condition, and over runs x conditions ("robust", as the paper's appendix averages)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for e in entries:
        groups.setdefault(e["configuration"], []).append(e)
    out = {}
    for name, runs in groups.items():
        conds = list(runs[0]["metrics"])
        row: dict[str, Any] = {"runs": len(runs), "seeds": [r["seed"] for r in runs]}
        for cond in [*conds, "robust"]:
            cells = [r["metrics"][c] for r in runs for c in (conds if cond == "robust" else [cond])]
            row[cond] = {m: _mean_std([c[m] for c in cells]) for m in METRICS}
        out[name] = row
    return out


def write(out: Path, entries: Sequence[dict[str, Any]], *, about: dict[str, Any]) -> dict[str, str]:
    """``sweep.json``, ``report.md`` and ``figures/sweep_iae.png`` in ``out``."""
    table = summary(entries)
    tmp = out / "sweep.json.tmp"
    tmp.write_text(json.dumps({"about": about, "runs": list(entries), "summary": table},
                              indent=2, default=str), encoding="utf-8")  # fmt: skip
    os.replace(tmp, out / "sweep.json")
    fig = _figure(table, out / "figures" / "sweep_iae.png")
    conds = [c for c in next(iter(table.values())) if c not in ("runs", "seeds")] if table else []
    lines = [
        "# tanklab sweep",
        "",
        f"{len(entries)} runs; {about.get('wall_s', 0) / 60:.1f} min wall. Each cell: mean ± std "
        "over the configuration's runs (robust: over its runs and conditions, as the paper's "
        "appendix). IAE and ISE of the error normalised by each step, s.",
        "",
    ]
    for cond in conds:
        lines += [f"## {cond}", "", "| configuration | runs | " + " | ".join(METRICS) + " |",
                  "|---|---|" + "---|" * len(METRICS)]  # fmt: skip
        for name, row in table.items():
            cells = " | ".join(f"{m:.2f} ± {s:.2f}" for m, s in (row[cond][k] for k in METRICS))
            lines.append(f"| {name} | {row['runs']} | {cells} |")
        lines.append("")
    lines += [f"![IAE per configuration]({fig.relative_to(out)})", ""]
    (out / "report.md").write_text("\n".join(lines), encoding="utf-8")
    return {"json": str(out / "sweep.json"), "report": str(out / "report.md"), "figure": str(fig)}


def _figure(table: dict[str, dict[str, Any]], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(table)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(names) + 2), 3.5))
    for j, cond in enumerate(("nominal", "robust")):
        vals = [table[n].get(cond, {}).get("iae", (math.nan, math.nan)) for n in names]
        x = [i + (j - 0.5) * 0.35 for i in range(len(names))]
        ax.bar(x, [v[0] for v in vals], 0.35, yerr=[v[1] for v in vals], capsize=3, label=cond)
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right")
    ax.set_ylabel("IAE (normalised, s)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
