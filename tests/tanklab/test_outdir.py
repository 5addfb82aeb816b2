"""A run's output directory: what a previous run left is refused, or replaced on request."""

from __future__ import annotations

from pathlib import Path

import pytest

from hmi_client.errors import OutputInUse
from tanklab import outdir


def listing(d: Path) -> dict[str, int]:
    return {str(p.relative_to(d)): p.stat().st_mtime_ns for p in sorted(d.rglob("*"))}


def test_a_new_or_foreign_directory_is_claimed_as_it_is(tmp_path: Path) -> None:
    assert outdir.claim(tmp_path / "new" / "lab", outdir.LAB, overwrite=False) == []
    assert (tmp_path / "new" / "lab").is_dir()
    (tmp_path / "notes.txt").write_text("mine")
    assert outdir.claim(tmp_path, outdir.LAB, overwrite=False) == []
    assert (tmp_path / "notes.txt").read_text() == "mine"


def test_a_previous_run_is_refused_and_left_as_it_was(tmp_path: Path) -> None:
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "process-1.csv").write_text("scan\n1\n")
    (tmp_path / "summary.json").write_text("{}")
    before = listing(tmp_path)
    with pytest.raises(
        OutputInUse, match=r"holds a previous run \(data, summary\.json\).*--overwrite"
    ):
        outdir.claim(tmp_path, outdir.LAB, overwrite=False)
    assert listing(tmp_path) == before


def test_overwrite_removes_only_what_a_run_writes(tmp_path: Path) -> None:
    for name in ("runs/training/x", "logs", "figures"):
        (tmp_path / name).mkdir(parents=True)
    (tmp_path / "runs" / "training" / "x" / "process-1.csv").write_text("scan\n")
    (tmp_path / "results.json").write_text("{}")
    (tmp_path / "notes.txt").write_text("mine")
    kept = tmp_path.parent / "kept"
    kept.mkdir()
    (kept / "precious.csv").write_text("1")
    (tmp_path / "report.md").symlink_to(kept)  # a link is removed, never followed
    removed = outdir.claim(tmp_path, outdir.STUDY, overwrite=True)
    assert removed == ["runs", "logs", "figures", "report.md", "results.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    assert (kept / "precious.csv").read_text() == "1"


def test_a_file_is_not_a_directory(tmp_path: Path) -> None:
    (tmp_path / "out").write_text("")
    with pytest.raises(OutputInUse, match="is a file"):
        outdir.claim(tmp_path / "out", outdir.LAB, overwrite=True)
