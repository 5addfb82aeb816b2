"""The pretrained agent: its contexts, its model file, and its run through the real path.

The real path is the soft-PLC as its own process at speed max, stepped in lockstep by the HMI's
training schedule, the trainer over Modbus; the batch is ``rl_agent.pretrain.rollout`` on the
batched simulator. Pretraining learns from the second and is used through the first, so the
contexts the two give for the same tank and gains must be the same.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from hc900 import Tuning
from hmi_client.config import PlcConnection
from hmi_client.tags import TagClient
from rl_agent import context, meta, pretrain
from rl_agent.config import AgentConfig
from rl_agent.session import train_in_lab
from rl_agent.trainer import Trainer
from twotank.tank import Tank

FACTOR = AgentConfig().pretrained_factor  # the real path's step; the batch's by hand

# ----- contexts ----------------------------------------------------------------------------


def test_a_context_reads_the_step_in_the_pid_units_and_refuses_no_step() -> None:
    y = np.full(240, 60.0)
    y[:10] = np.linspace(60.0, 64.0, 10)
    y[10:] = 65.0
    u = np.full(240, 40.0)
    g = Tuning(kp=4.0, ki=0.05, kd=2.0)
    c = context.of_samples(y, u, sp=65.0, sp_before=60.0, out_before=38.0, gains=g, span=100.0)
    assert c.shape == (context.DIM,)
    assert c[0] == pytest.approx(1.0)  # (65 - 60) / 5 at the first sample
    assert c[context.POINTS - 1] == pytest.approx(0.0)  # settled at the end
    assert c[context.POINTS] == pytest.approx(np.arcsinh(2.0 / 5.0))  # +2 % of output per 5 %
    assert list(c[context.GAINS]) == pytest.approx(context.log_gains(g), rel=1e-6)
    assert c[-1] == 1.0  # a step up
    # a 200 cm span reads the same step of 10 cm as the same % move: the same error trace
    c2 = context.of_samples(2 * y, u, sp=130.0, sp_before=120.0, out_before=38.0, gains=g,
                            span=200.0)  # fmt: skip
    assert np.allclose(c2, c)
    with pytest.raises(ValueError, match="no setpoint step"):
        context.of_samples(y, u, sp=60.0, sp_before=60.0, out_before=38.0, gains=g, span=100.0)
    short = context.of_samples(y[:5], u[:5], sp=65.0, sp_before=60.0, out_before=38.0, gains=g,
                               span=100.0)  # fmt: skip
    assert short[context.POINTS - 1] == pytest.approx((65.0 - y[4]) / 5.0)  # padded with its last


def test_log_gains_round_trip() -> None:
    g = Tuning(kp=7.2, ki=0.0169, kd=33.6)
    back = context.from_log(context.log_gains(g))
    assert (back.kp, back.ki, back.kd) == pytest.approx((g.kp, g.ki, g.kd))


# ----- the model file ----------------------------------------------------------------------


def _tuner(seed: int = 0) -> meta.ContextTuner:
    torch.manual_seed(seed)
    m = meta.ContextTuner(hidden=8)
    with torch.no_grad():
        for p in m.parameters():
            p.normal_(0.0, 0.05)
    return m


def test_a_model_file_round_trips_with_its_card(tmp_path: Path) -> None:
    m = _tuner()
    path = tmp_path / "t.pt"
    meta.save(m, path, {"seed": 3})
    back, card = meta.load(path)
    assert card == {"seed": 3}
    x = torch.randn(2, 4, context.DIM)
    assert torch.equal(back(x), m.eval()(x))


class _Evil:
    """An object a pickle rebuilds by calling code (what weights_only refuses)."""

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (print, ("ran",))


def test_a_corrupt_or_foreign_model_file_is_refused_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "t.pt"
    meta.save(_tuner(), path, {})
    raw = path.read_bytes()
    (tmp_path / "half.pt").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(meta.ModelFileError, match=r"half\.pt: not a readable model file") as e:
        meta.load(tmp_path / "half.pt")
    msg = str(e.value)
    assert "corrupt, truncated" in msg and "make pretrained" in msg
    (tmp_path / "zeros.pt").write_bytes(b"\x00" * 64)
    with pytest.raises(meta.ModelFileError, match="corrupt, truncated or not a torch file"):
        meta.load(tmp_path / "zeros.pt")
    # a file that carries objects beyond tensors (code, on unpickling): refused, and the
    # message never recommends torch's way round the refusal
    torch.save({"format": meta.FORMAT, "obj": _Evil()}, tmp_path / "evil.pt")
    with pytest.raises(meta.ModelFileError, match="objects other than weights") as e:
        meta.load(tmp_path / "evil.pt")
    for m in (msg, str(e.value)):
        assert "weights_only" not in m and "\n" not in m and e.value.__cause__ is None
    blob = torch.load(path, weights_only=True)
    blob["state"]["head.2.bias"] += 1.0  # a flipped weight: still a valid torch file
    torch.save(blob, tmp_path / "flipped.pt")
    with pytest.raises(meta.ModelFileError, match="checksum"):
        meta.load(tmp_path / "flipped.pt")
    blob = torch.load(path, weights_only=True)
    blob["version"] = meta.VERSION + 1
    torch.save(blob, tmp_path / "newer.pt")
    with pytest.raises(meta.ModelFileError, match="format version 2; this tanklab reads version 1"):
        meta.load(tmp_path / "newer.pt")
    torch.save({"weights": 1}, tmp_path / "other.pt")
    with pytest.raises(meta.ModelFileError, match="not a tanklab pretrained model"):
        meta.load(tmp_path / "other.pt")
    with pytest.raises(meta.ModelFileError, match="no such model file"):
        meta.load(tmp_path / "missing.pt")


def test_the_shipped_model_loads_and_has_its_card() -> None:
    path = meta.shipped_path()
    assert path.stat().st_size <= 20 * 2**20
    m, card = meta.load()
    assert card["heldout_split"] == "heldout-v1"
    assert card["config"]["seed"] == 0
    assert path.with_suffix(".md").is_file()  # the model card beside it
    g = m.propose([np.zeros(context.DIM, dtype=np.float32)])
    assert g.kp > 0


# ----- the real path -----------------------------------------------------------------------


def _untrained_on_the_rig(
    plc_process: Any, tmp_path: Path, tuner: meta.ContextTuner, start: Tuning, *,
    episodes: int, model_episodes: int, factor: float = FACTOR,
) -> Any:  # fmt: skip
    """``tuner`` through the real path on the paper's rig (a soft-PLC without noise) from
    ``start``, ``episodes`` episodes, each gain within ``factor`` a step: the trainer's final
    state."""
    plc = plc_process("--speed", "max", "--start-held", "--seed", "0", "--noise-cm", "0")
    conn = PlcConnection(port=plc.port)
    cfg = AgentConfig(seed=0, init_kp=start.kp, init_ki=start.ki, init_kd=start.kd,
                      pretrained_model_episodes=model_episodes, pretrained_factor=factor)  # fmt: skip
    return asyncio.run(asyncio.wait_for(
        train_in_lab(conn, cfg, tmp_path / "train", episodes=episodes, tuner=tuner), timeout=280))  # fmt: skip


@pytest.mark.timeout(300)
def test_the_real_paths_contexts_are_the_batchs(plc_process: Any, tmp_path: Path) -> None:
    """An untrained tuner proposes the gains in force, so the PLC runs one tuning all along (one
    that settles each step, so the HMI's supervisor has no cause to fall back): the contexts
    the trainer reads from the HMI's files are those the batch computes, noise off."""
    untrained = meta.ContextTuner(hidden=8)
    start = Tuning(kp=7.0, ki=0.017, kd=20.0)
    state = _untrained_on_the_rig(plc_process, tmp_path, untrained, start, episodes=3,
                                  model_episodes=0)  # fmt: skip
    real = np.array(state.contexts, dtype=np.float32)
    assert real.shape == (3, context.DIM)
    tank = Tank(noise_cm=0.0)
    sim, _ = pretrain.rollout([tank], [start], pretrain.by_model(untrained, None, FACTOR),
                                 episodes=3, seed=0, noise=False)  # fmt: skip
    assert np.max(np.abs(real - sim[0])) < 1e-4
    # every write was the tuner's proposal after the safety check, and cost well under 2 s
    assert all(h.written and not h.explored for h in state.history)
    assert [h.written_gains for h in state.history] == [h.tuning for h in state.history]
    assert max(h.compute_s for h in state.history) < 2.0


@pytest.mark.timeout(120)
def test_a_bad_model_file_writes_nothing_to_the_plc(plc_process: Any, tmp_path: Path) -> None:
    from rl_agent import cli

    plc = plc_process("--speed", "max")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")

    async def gains() -> tuple[float, ...]:
        tc = TagClient(PlcConnection(port=plc.port))
        await tc.connect()
        try:
            g = await tc.read_tuning()
            return (g.kp, g.ki, g.kd)
        finally:
            await tc.close()

    before = asyncio.run(gains())
    code = cli.main(["train", "--port", str(plc.port), "--data", str(tmp_path / "d"),
                     "--episodes", "2", "--init-kp", "9", "--pretrained", str(bad)])  # fmt: skip
    assert code == 2
    assert asyncio.run(gains()) == before


def test_the_pretrained_agent_runs_under_its_own_limits_unless_set() -> None:
    from rl_agent.trainer import for_pretrained

    cfg = for_pretrained(AgentConfig())
    assert cfg.max_ms == 2.0
    assert cfg.bounds.kd[1] == 300.0
    cfg = for_pretrained(AgentConfig(max_ms=1.7))
    assert cfg.max_ms == 1.7


def test_a_model_outside_the_family_is_named() -> None:
    from rl_agent.config import RIG_MODEL
    from rl_agent.trainer import outside_family

    card = {"model_ranges": {"k": (0.5, 10.0), "tau_s": (50.0, 3000.0), "theta_s": (0.0, 30.0),
                             "tau2_s": (0.0, 20.0)}}  # fmt: skip
    assert outside_family(RIG_MODEL, card) == []
    far = outside_family(RIG_MODEL.model_copy(update={"tau": 9000.0, "theta": 60.0}), card)
    assert far == ["tau 9000 s (pretrained on 50 .. 3000)", "theta 60 s (pretrained on 0 .. 30)"]


def test_trainer_refuses_nothing_when_no_tuner(tmp_path: Path) -> None:
    t = Trainer(AgentConfig(), TagClient(PlcConnection(port=1)), tmp_path)
    assert not t.pretrained_now


@pytest.mark.timeout(120)
def test_a_loop_outside_the_family_is_warned_of_by_the_cli(plc_process: Any, tmp_path: Path) -> None:
    """``rl-agent train --pretrained`` with a step-test model far outside the family: a warning
    naming what lies outside, then it trains as asked (stopped here by SIGTERM, waiting for the
    HMI's first episode)."""
    import json
    import signal
    import subprocess
    import sys
    import time

    plc = plc_process("--speed", "max")
    far = tmp_path / "model.json"
    far.write_text(json.dumps({"K": 3.4, "tau": 9000.0, "theta": 60.0}), encoding="utf-8")
    err = tmp_path / "stderr.txt"
    with open(err, "w", encoding="utf-8") as f:
        p = subprocess.Popen(
            [sys.executable, "-m", "rl_agent.cli", "train", "--port", str(plc.port), "--data",
             str(tmp_path / "d"), "--episodes", "1", "--pretrained", "--model", str(far)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=f,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 90
        while "outside the family" not in err.read_text(encoding="utf-8"):
            assert p.poll() is None, err.read_text(encoding="utf-8")
            assert time.monotonic() < deadline, "no warning in 90 s"
            time.sleep(0.1)
        time.sleep(1.0)  # it goes on: connects and writes its start
        assert p.poll() is None
    finally:
        p.send_signal(signal.SIGTERM)
        code = p.wait(timeout=30)
    text = err.read_text(encoding="utf-8")
    assert "tau 9000 s (pretrained on" in text and "theta 60 s (pretrained on" in text
    assert code == 0


@pytest.mark.timeout(300)
def test_after_its_first_episode_the_agent_proposes_from_a_model_of_it(
    plc_process: Any, tmp_path: Path
) -> None:
    """The episode's record gives a model (loopmath.identify) whose robust best the agent
    writes where the model predicts it better than the tuner's answer (here an untrained
    tuner's, the gains in force: a slow PI the load step condemns): the real path's choice and
    gains are the batch's (``pretrain.with_model``), to the fit's tolerance."""
    untrained = meta.ContextTuner(hidden=8)
    start = Tuning(kp=2.0, ki=0.005, kd=0.0)
    # a factor 4 a step, so that the step, not the Ms check (which the batch does not apply),
    # is what holds the model's answer: one step's model overrates the loop (factor 10 lets
    # through kp 20, which the Ms check cuts to 6.5)
    state = _untrained_on_the_rig(plc_process, tmp_path, untrained, start, episodes=2,
                                  model_episodes=1, factor=4.0)  # fmt: skip
    assert len(state.episodes) == 2 and len(state.episodes[0][0]) == context.HOLD + 1
    real = state.history[0].written_gains
    _, hist = pretrain.rollout(
        [Tank(noise_cm=0.0)], [start],
        pretrain.with_model(pretrain.by_model(untrained, None, 4.0), 4.0, 1), episodes=2, seed=0,
        noise=False,
    )  # fmt: skip
    sim = hist[1][0]
    assert real != (start.kp, start.ki, start.kd)  # the model's answer, not the tuner's
    assert (real.kp, real.ki) == pytest.approx((sim.kp, sim.ki), rel=0.05), (real, sim)
    # kd from 0: at most a derivative time of pretrained_td_s (the Ms check's projection may
    # add some: kd moves the wall)
    assert max(real.kd, sim.kd) <= AgentConfig().pretrained_td_s * real.kp
    assert real.ki > 2 * start.ki  # more integral action: the slow mode is what it removes
