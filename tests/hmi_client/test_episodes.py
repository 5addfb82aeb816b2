"""The episode protocol's pure parts: the event cursor and where a restarted schedule resumes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from hmi_client import episodes


def _append(path: Path, *events: dict[str, Any], torn: str = "") -> None:
    with open(path / "events.jsonl", "a", encoding="utf-8") as f:
        f.write("".join(json.dumps(e) + "\n" for e in events) + torn)


def test_the_reader_returns_each_event_once_and_never_a_torn_line(tmp_path: Path) -> None:
    reader = episodes.EventReader(tmp_path)
    assert reader.new() == []  # no log yet
    end1 = {"event": "episode_end", "episode": 1, "training": True, "fallback": None}
    _append(tmp_path, end1, torn='{"event": "episode_e')
    assert reader.new() == [end1]
    assert reader.new() == []
    with open(tmp_path / "events.jsonl", "a", encoding="utf-8") as f:
        f.write('nd", "episode": 2, "training": true, "fallback": "band"}\n')
    got = reader.new()
    assert episodes.finished_training(got) == [episodes.Finished(2, "band")]


def test_a_resume_counts_the_schedules_episodes_since_its_last_fresh_start(tmp_path: Path) -> None:
    def start(name: str, resumed: bool = False) -> dict[str, Any]:
        return {"event": "experiment_start", "name": name, "resumed": resumed}

    def end(ep: int, training: bool = True) -> dict[str, Any]:
        return {"event": "episode_end", "episode": ep, "training": training}

    assert episodes.resume_point(tmp_path, "train") == episodes.ResumePoint(0, 1, 0)
    _append(
        tmp_path,
        start("train"), end(1), end(2),  # an earlier, complete session
        start("train"), end(3), {"event": "episode_start", "episode": 4},  # fresh: cut off in 4
        start("evaluate"), end(5, training=False),  # another schedule in between
        start("train", resumed=True), end(6),
    )  # fmt: skip
    # episode 4 was cut, and nothing has discarded it yet
    assert episodes.resume_point(tmp_path, "train") == episodes.ResumePoint(2, 7, 6, cut=(4,))
    assert episodes.resume_point(tmp_path, "evaluate") == episodes.ResumePoint(1, 7, 0)
    _append(tmp_path, {"event": "episode_discarded", "episode": 4})
    assert episodes.resume_point(tmp_path, "train") == episodes.ResumePoint(2, 7, 6)
