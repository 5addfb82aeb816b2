"""The agent's example settings load as the configuration's [agent] section."""

from __future__ import annotations

from pathlib import Path

from labcore import config as labconfig
from loopmath.model import LoopModel
from rl_agent.config import AgentConfig

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
PAPER_MODEL = LoopModel(k=3.44, tau=301.19, theta=9.21)


def changed(name: str) -> tuple[AgentConfig, set[str]]:
    cfg = labconfig.load(AgentConfig, section="agent", path=EXAMPLES / name, overrides={})
    default = AgentConfig().model_dump()
    return cfg, {k for k, v in cfg.model_dump().items() if v != default[k]}


def test_the_e1_example_loads_and_sets_what_it_says() -> None:
    cfg, keys = changed("agent-e1.toml")
    assert keys == {
        "actor_states", "stability_repair", "gamma", "critic_warmup", "explore_kd_s",
        "trust_floor", "kd_floor_s", "ki_lr_scale", "max_ms", "model", "on_policy_last",
    }  # fmt: skip
    assert (cfg.actor_states, cfg.stability_repair, cfg.kd_floor_s) == ("batch", "halve", 0.0)
    assert (cfg.ki_lr_scale, cfg.max_ms, cfg.gamma) == (1.0, 2.0, 0.995)
    assert cfg.model == PAPER_MODEL


def test_the_pw4_example_is_the_defaults_on_the_papers_model() -> None:
    cfg, keys = changed("agent-pw4.toml")
    assert keys == {"max_ms", "model", "project_kd_scale"}
    assert cfg.max_ms == 1.9 and cfg.model == PAPER_MODEL and cfg.project_kd_scale == 1.0
