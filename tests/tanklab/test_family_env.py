"""``TankFamily-v0``: the tuning task over the family on the batched simulator, as one
environment (gymnasium's checker) and as a vector environment (``gym.make_vec``)."""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import tanklab.envs  # noqa: F401 - registers the environments
from tanklab.envs.family import BOUNDS, TankFamilyVectorEnv, start_gains
from twotank import family
from twotank.tank import Tank

SHORT = {"episodes": 3, "hold_s": 60.0, "settle_s": 30.0}


def test_one_tank_passes_gymnasiums_and_sb3s_checkers_without_a_warning() -> None:
    env = gym.make("tanklab.envs:TankFamily-v0", **SHORT)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)  # incl. same seed -> same steps
        sb3_check_env(env.unwrapped, warn=True)
    # the checkers warn with UserWarning (a ResourceWarning from the GC is not theirs)
    assert [str(w.message) for w in seen if issubclass(w.category, UserWarning)] == []
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    obs, info = env.reset(seed=3)
    assert obs.shape == (9,) and env.observation_space.contains(obs)
    # the starting gains, observed as the action that holds them
    g = info["gains"]
    assert obs[6:] == pytest.approx(env.unwrapped.action_for(g["kp"], g["ki"], g["kd"]), abs=1e-6)  # type: ignore[attr-defined]
    assert family.in_family(Tank(**info["tank"])) == []
    for k in range(3):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        assert not term and trunc == (k == 2) and float(r) < 0
    env.close()


def test_make_vec_batches_the_tanks_and_is_seeded() -> None:
    v = gym.make_vec("tanklab.envs:TankFamily-v0", num_envs=6, **SHORT)
    assert isinstance(v.unwrapped, TankFamilyVectorEnv)
    assert v.observation_space.shape == (6, 9) and v.action_space.shape == (6, 3)
    acts = np.tile(v.unwrapped.action_for(3.0, 0.02, 2.0), (6, 1))  # type: ignore[attr-defined]

    def rollout(seed: int) -> tuple[list[dict[str, Any]], np.ndarray]:
        v.reset(seed=seed)
        rewards = []
        for _ in range(3):
            _obs, r, term, trunc, info = v.step(acts)
            rewards.append(r)
        assert trunc.all() and not term.any()
        return list(info["tank"]), np.array(rewards)

    tanks_a, rew_a = rollout(7)
    tanks_b, rew_b = rollout(7)
    tanks_c, _ = rollout(8)
    assert tanks_a == tanks_b and np.array_equal(rew_a, rew_b)
    assert tanks_a != tanks_c
    assert len({str(t) for t in tanks_a}) == 6  # six different tanks
    held = {str(t.model_dump()) for t in family.heldout()}
    assert not held & {str(t) for t in tanks_a}
    # next-step autoreset: the step after the last episode is a reset, with no reward
    _obs, r, _term, trunc, info = v.step(acts)
    assert np.array_equal(r, np.zeros(6)) and not trunc.any()
    assert (info["episodes_done"] == 0).all()
    v.close()


def test_the_heldout_split_and_given_gains() -> None:
    v = gym.make_vec("tanklab.envs:TankFamily-v0", num_envs=2, tanks="heldout", **SHORT)
    _obs, info = v.reset(seed=0, options={"gains": [(4.0, 0.05, 1.0), (500.0, 9.0, 999.0)]})
    assert Tank(**info["tank"][0]) == Tank()  # the paper's rig leads the split
    assert info["gains"][0] == {"kp": 4.0, "ki": 0.05, "kd": 1.0, "ktau": 0.1, "tf": 0.1}
    g = info["gains"][1]  # clipped into the bounds, as a PLC would hold them
    assert g["kp"] == BOUNDS["kp"][1] and g["kd"] == BOUNDS["kd"][1]
    v.close()


def test_a_better_tuning_earns_a_better_reward_on_the_papers_rig() -> None:
    """The paper's start against the best PID, over the same training episodes."""
    kw = {"episodes": 4, "hold_s": 240.0, "settle_s": 300.0, "noise": False}
    v = gym.make_vec("tanklab.envs:TankFamily-v0", num_envs=2, tanks=[Tank(), Tank()], **kw)
    v.reset(seed=0)
    start = start_gains(Tank())
    assert (start.kp, start.ki) == pytest.approx((4.0 * 3.44 / (Tank().level_gain()), 4.0 * 3.44 / Tank().level_gain() / 60), rel=1e-9)
    u = v.unwrapped
    acts = np.stack([u.action_for(start.kp, start.ki, start.kd), u.action_for(7.25, 0.0171, 33.1)])  # type: ignore[attr-defined]
    total = np.zeros(2)
    for _ in range(4):
        _, r, *_ = v.step(acts)
        total += r
    assert total[1] > total[0]
    v.close()


@pytest.mark.parametrize(
    ("kw", "needle"),
    [({"tanks": "all"}, "tanks"), ({"episodes": 0}, "episodes"), ({"reward": "best"}, "reward"),
     ({"settle_s": -1.0}, "settle_s"), ({"tanks": [Tank()]}, "tanks: 1 given for 2")],
)  # fmt: skip
def test_bad_arguments_are_refused_naming_them(kw: dict[str, Any], needle: str) -> None:
    with pytest.raises(ValueError, match=needle):
        gym.make_vec("tanklab.envs:TankFamily-v0", num_envs=2, **kw)


def test_sb3_and_gymnasiums_episode_statistics_run_on_it() -> None:
    """SB3's logger reads ``info["episode"]`` as the Monitor's {"r", "l", "t"}; the env's own
    count is ``episodes_done``, so a TD3 run over whole episodes logs instead of failing."""
    from stable_baselines3 import TD3
    from stable_baselines3.common.monitor import Monitor

    env = Monitor(gym.make("tanklab.envs:TankFamily-v0", episodes=3, hold_s=60.0, settle_s=0.0))
    model = TD3("MlpPolicy", env, learning_starts=4, seed=0, verbose=0,
                policy_kwargs={"net_arch": [8]})  # fmt: skip
    model.learn(total_timesteps=12, log_interval=4)  # four episodes: the logger runs after them
    assert [round(float(x["l"])) for x in model.ep_info_buffer] == [3, 3, 3, 3]
    stats = gym.wrappers.RecordEpisodeStatistics(gym.make("tanklab.envs:TankFamily-v0",
                                                          episodes=2, hold_s=60.0))  # fmt: skip
    stats.reset(seed=0)
    for _ in range(2):
        *_, info = stats.step(stats.action_space.sample())
    assert info["episode"]["l"] == 2 and info["episodes_done"] == 2
    env.close()
    stats.close()
