"""A run's output directory: a new run never mixes with what a previous one left there.

Every reader of process data takes a directory's files together (the metrics of an evaluation,
the agent's replay, the study's fits), so a lab or a study started where another ran would read
the old run's samples and episodes as its own. ``tanklab lab`` and ``tanklab reproduce`` claim
their ``--out`` first: what a previous run wrote there is refused, or with ``--overwrite``
removed; anything else in the directory is left alone.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

from hmi_client.errors import OutputInUse

LAB = ("data", "logs", "evaluation", "figures", "parts.json", "summary.json")
STUDY = (
    "runs", "logs", "figures", "report.md", "results.json", "tunings.csv", "metrics.csv",
    "nominal.csv", "robustness.csv", "robust.csv", "learning_curve.csv",
)  # fmt: skip
SWEEP = ("runs", "figures", "sweep.json", "report.md")


def claim(out: Path, entries: Sequence[str], *, overwrite: bool) -> list[str]:
    """Make ``out`` ready for a run that writes ``entries`` (names directly under it).

    Those a previous run left are removed if ``overwrite`` and refused otherwise (OutputInUse,
    nothing changed). Returns the names removed."""
    if out.exists() and not out.is_dir():
        raise OutputInUse(f"out: {out} is a file, not a directory")
    found = [name for name in entries if (out / name).exists() or (out / name).is_symlink()]
    if found and not overwrite:
        raise OutputInUse(
            f"out: {out} holds a previous run ({', '.join(found)}), whose data this run's would "
            "be read with: pass --overwrite to replace it, or choose another --out"
        )
    for name in found:
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return found
