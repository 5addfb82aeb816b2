from __future__ import annotations

from pathlib import Path

import pytest

from loopmath.model import LoopModel
from rl_agent.cli import load_model, main
from rl_agent.config import AgentConfig
from tests.conftest import free_port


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


def test_a_previous_runs_checkpoint_is_not_trained_over(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without --resume, a data directory whose agent checkpointed is refused before the agent
    connects (the port has no PLC) and left as it was."""
    ckpt = tmp_path / "agent" / "checkpoint.pt"
    ckpt.parent.mkdir()
    ckpt.write_bytes(b"previous")
    port = free_port()
    assert main(["train", "--data", str(tmp_path), "--port", str(port), "--timeout", "1"]) == 2
    err = capsys.readouterr().err
    assert "previous run's checkpoint" in err and "--resume continues it" in err
    assert ckpt.read_bytes() == b"previous"
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["agent", "checkpoint.pt"]


def test_train_help_states_the_configurations_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    # it said 100 updates per episode while the agent ran 60
    assert main(["train", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    d = AgentConfig()
    assert f"TD3 updates per episode (default {d.updates_per_episode})" in text
    assert f"initial kp (default {d.init_kp:g};" in text
    assert f"seed of the agent (default {d.seed})" in text
    assert f"cost (default {d.reward}:" in text


def test_model_json_from_the_step_test_sets_the_stability_checks_model(tmp_path: Path) -> None:
    """hmi-client step-test's model.json: its second-lag model when it has one, else its FOPDT
    model (an older file, or one written by hand)."""
    both = tmp_path / "model.json"
    both.write_text(
        '{"K": 3.41, "tau": 301.4, "theta": 10.4, "rms": 0.12, "r2": 0.999, '
        '"second_lag": {"K": 3.41, "tau": 301.1, "tau2": 5.77, "theta": 4.78, "rms": 0.12, '
        '"r2": 0.999}}',
        encoding="utf-8",
    )
    m = load_model(both)
    assert (m.k, m.tau, m.tau2, m.theta) == (3.41, 301.1, 5.77, 4.78)
    first = tmp_path / "fopdt.json"
    first.write_text('{"K": 3.44, "tau": 301.19, "theta": 9.21}', encoding="utf-8")
    assert load_model(first) == LoopModel(k=3.44, tau=301.19, theta=9.21)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{not json", "Expecting property name"),
        ('{"K": 3.4, "tau": 301}', "no 'theta' in it"),
        ('{"K": 3.4, "tau": -1, "theta": 9}', "tau"),
        ("[1, 2]", "--model"),
    ],
)
def test_a_bad_model_file_exits_2_naming_it(
    text: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "model.json"
    f.write_text(text, encoding="utf-8")
    assert main(["train", "--data", str(tmp_path / "d"), "--model", str(f)]) == 2
    err = capsys.readouterr().err
    assert f"--model {f}" in err and needle in err
    assert not (tmp_path / "d").exists()
