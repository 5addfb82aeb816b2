"""The study's figures (matplotlib, Agg backend), drawn from the recorded process data.

- ``evaluation.png``: the nominal evaluation of every tuning, one panel each, on one page
- ``training_heatmap.png``: the paper's tracking heatmap, the level's distribution per episode
- ``gains.png``: kp, ki, kd over training for each RL run
- ``learning_curve.png``: evaluation IAE of each episode's gains, against SIMC Tc = 20
- ``step_test.png``: the step test's data against the fitted FOPDT model (fit quality)
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from hmi_client import data
from hmi_client.analysis.evaluation import Evaluation
from hmi_client.analysis.fit_figure import fit_figure
from hmi_client.analysis.step_data import steps_from_rows
from loopmath.fopdt import StepFit
from tanklab.results import CurvePoint, HistoryPoint, StudyResults, TrainingRun

RESPONSE_BINS = np.linspace(-0.3, 1.6, 77)  # (level - start) / step


def _save(fig: Any, path: Path) -> str:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def evaluation(panels: Mapping[str, Evaluation], path: Path) -> str:
    """One panel per tuning (keyed by its label): its nominal evaluation."""
    names = list(panels)
    ncol = 3
    nrow = math.ceil(len(names) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.0 * ncol, 2.6 * nrow), sharex=True, sharey=True,
                             squeeze=False, layout="constrained")  # the title keeps its room  # fmt: skip
    for ax, name in zip(axes.flat, names, strict=False):
        rows = [r for r in data.read_rows(Path(panels[name].data_file)) if r.episode > 0]
        if not rows:  # e.g. run on a cluster's worker, whose disk holds it
            ax.set_title(f"{name}: no process data on this machine", fontsize=9)
            continue
        t0 = rows[0].plant_time_s
        t = np.array([r.plant_time_s - t0 for r in rows])
        ax.plot(t, [r.sp for r in rows], "k--", lw=0.9, label="SP")
        ax.plot(t, [r.pv for r in rows], "C0", lw=1.2, label="level")
        m = panels[name].average
        ax.set_title(f"{name}: IAE {m.iae:.1f}, OS {m.os_pct:.1f} %", fontsize=9)
        tw = ax.twinx()
        tw.plot(t, [r.out for r in rows], color="0.6", lw=0.7)
        tw.set_ylim(0, 100)
        tw.tick_params(labelsize=7, colors="0.5")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    for ax in axes.flat[len(names) :]:
        ax.axis("off")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)", fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel("level (cm)", fontsize=8)
    axes.flat[0].legend(fontsize=7, loc="lower right")
    fig.suptitle("Nominal evaluation (60, 65, 60, 63 cm); grey: level loop output, % (right axis)")
    return _save(fig, path)


def training_heatmap(training: Mapping[str, TrainingRun], path: Path) -> str:
    """Per training episode, the distribution of the normalised response (level - start) /
    (setpoint - start): 0 is where the step began, 1 the setpoint, above 1 overshoot."""
    runs = list(training.items())
    fig, axes = plt.subplots(1, len(runs), figsize=(4.2 * len(runs), 3.4), squeeze=False)
    for ax, (_, tr) in zip(axes[0], runs, strict=True):
        rows = data.read_rows(Path(tr.data_dir))
        eps = sorted({r.episode for r in rows if r.episode > 0})
        img = np.zeros((len(RESPONSE_BINS) - 1, max(1, len(eps))))
        for j, ep in enumerate(eps):
            idx = [i for i, r in enumerate(rows) if r.episode == ep]
            y0 = rows[idx[0] - 1].pv if idx[0] > 0 else rows[idx[0]].pv
            step = rows[idx[0]].sp - y0
            if abs(step) < 1e-6:
                continue
            h, _ = np.histogram([(rows[i].pv - y0) / step for i in idx], bins=RESPONSE_BINS)
            img[:, j] = h / max(1, h.sum())
        ax.imshow(img, aspect="auto", origin="lower", cmap="Greys", vmax=max(1e-9, float(np.quantile(img, 0.99))),
                  extent=(0.5, len(eps) + 0.5, RESPONSE_BINS[0], RESPONSE_BINS[-1]))  # fmt: skip
        ax.axhline(1.0, color="C3", lw=0.8, ls="--")
        ax.set_title(tr.label, fontsize=9)
        ax.set_xlabel("training episode")
        ax.set_ylabel("normalised response")
        ax.xaxis.get_major_locator().set_params(integer=True)
    fig.suptitle("Training heatmap: time spent at each normalised level per episode "
                 "(darker = more; 1 = setpoint, above it overshoot)")  # fmt: skip
    fig.tight_layout()
    return _save(fig, path)


def gains(training: Mapping[str, TrainingRun], path: Path) -> str:
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for run, tr in training.items():
        ep = [h.episode for h in tr.history]
        for ax, k in zip(axes, ("kp", "ki", "kd"), strict=True):
            ax.plot(
                ep, [getattr(h, k) for h in tr.history], marker=".", label=f"{tr.label} ({run})"
            )
    for ax, (k, unit) in zip(axes, (("kp", ""), ("ki", " (1/s)"), ("kd", " (s)")), strict=True):
        ax.set_ylabel(k + unit)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[-1].set_xlabel("episode (0 = initial gains)")
    fig.suptitle("Gains over training")
    fig.tight_layout()
    return _save(fig, path)


def learning_curve(runs: Mapping[str, TrainingRun], simc: Evaluation | None, path: Path) -> str:
    """IAE (and % OS) of the evaluation with each episode's gains, against SIMC Tc = 20's
    (``simc``); without evaluations, the IAE of each training episode."""
    evaluated = any(tr.curve for tr in runs.values())
    fig, axes = plt.subplots(1, 2 if evaluated else 1, figsize=(12 if evaluated else 7, 4),
                             squeeze=False)  # fmt: skip
    keys = (
        (("iae", "normalised IAE"), ("os_pct", "% OS")) if evaluated else (("iae", "IAE (cm s)"),)
    )
    for ax, (k, name) in zip(axes[0], keys, strict=True):
        for run, tr in runs.items():
            pts: Sequence[CurvePoint | HistoryPoint] = tr.curve if evaluated else tr.history[1:]
            ax.plot([c.episode for c in pts], [getattr(c, k) for c in pts], marker="o", ms=3,
                    label=f"{tr.label} ({run})")  # fmt: skip
        if evaluated and simc is not None:
            ax.axhline(getattr(simc.average, k), color="k", ls="--", lw=1, label="SIMC Tc=20")
        ax.set_xlabel("episode (0 = initial gains)")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    what = "the evaluation with each episode's gains" if evaluated else "each training episode"
    fig.suptitle(f"Learning curve: {what}", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def step_test(m: StepFit, data_dir: Path, path: Path) -> str:
    """The step test's data (in ``data_dir``) against the model fitted to it."""
    steps = steps_from_rows(data.read_rows(data_dir))
    return str(fit_figure(steps, m, path))


def all_figures(results: StudyResults, directory: Path) -> dict[str, str]:
    nominal = {t.label: results.evaluations[n]["nominal"] for n, t in results.tunings.items()}
    out = {
        "evaluation": evaluation(nominal, directory / "evaluation.png"),
        "step_test": step_test(
            results.model, Path(results.data) / "step-test", directory / "step_test.png"
        ),
    }
    if results.training:
        training = results.training
        out["training_heatmap"] = training_heatmap(training, directory / "training_heatmap.png")
        out["gains"] = gains(training, directory / "gains.png")
        out["learning_curve"] = learning_curve(
            training, nominal.get("SIMC Tc=20"), directory / "learning_curve.png"
        )
    return out
