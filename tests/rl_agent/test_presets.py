"""The agent's example settings load as the configuration's [agent] section."""

from __future__ import annotations

from pathlib import Path

from labcore import config as labconfig
from rl_agent.config import AgentConfig

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "agent-pw4.toml"


def test_the_pw4_example_loads_and_sets_what_it_says() -> None:
    cfg = labconfig.load(AgentConfig, section="agent", path=EXAMPLE, overrides={})
    default = AgentConfig()
    changed = {k for k, v in cfg.model_dump().items() if v != default.model_dump()[k]}
    assert changed == {
        "actor_states", "stability_repair", "gamma", "critic_warmup", "explore_kd_s",
        "trust_floor", "kd_floor_s", "ki_lr_scale", "max_ms",
    }  # fmt: skip
    assert (cfg.actor_states, cfg.stability_repair, cfg.kd_floor_s) == ("replay", "project", 0.5)
    assert (cfg.ki_lr_scale, cfg.max_ms) == (0.6, 1.9)
