"""The step test's fit-quality figure: each recorded step against the fitted FOPDT model."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt

from loopmath.fopdt import StepData, StepFit
from loopmath.model import response


def fit_figure(steps: Sequence[StepData], model: StepFit, path: Path) -> Path:
    """Draw the data (one colour per step) and the model's response (dashed) to ``path``."""
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, s in enumerate(steps):
        ax.plot(s.t, s.y - s.y0, color=f"C{i}", lw=1.5, label=f"data, du = {s.du:+.1f} %")
        ax.plot(s.t, response(s.t, model.k, model.tau, model.theta, s.du), "k--", lw=0.8)
    ax.set_xlabel("time from the step (s)")
    ax.set_ylabel("level change (cm)")
    ax.set_title(f"Step test and FOPDT fit (dashed): K {model.k:.3f}, tau {model.tau:.1f} s, "
                 f"theta {model.theta:.2f} s, rms {model.rms:.3f} cm, R^2 {model.r2:.4f}",
                 fontsize=9)  # fmt: skip
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
