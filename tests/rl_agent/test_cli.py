from __future__ import annotations

from pathlib import Path

import pytest

from rl_agent.cli import main


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["train", "--data", "d", "--port", "70000"], "hmi.port"),
        (["train", "--data", "d", "--reward", "best"], "--reward"),
        (["train", "--data", "d", "--episodes", "0"], "--episodes"),
        (["train"], "--data"),
        (["train", "--data", "d", "--seed", "-1"], "agent.seed"),
    ],
)
def test_bad_flags_exit_2(
    argv: list[str],
    needle: str,
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_bad_agent_config_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f = tmp_path / "lab.toml"
    f.write_text("[agent]\ngamma = 1.5\n", encoding="utf-8")
    assert main(["train", "--data", str(tmp_path), "--config", str(f)]) == 2
    assert "agent.gamma" in capsys.readouterr().err
