"""``rl-agent pretrain``: a tiny pretraining end to end, its resume after a kill -9, its flags.

The pretraining's quality is ``python -m bench.meta``'s (and the shipped model's card); these
tests hold what a run does: units written as they end, a resume that redoes none of them, a
model file with its card, and the errors a user meets.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from labcore import cluster
from rl_agent import cli, meta, pretrain
from twotank.family import scaled_start
from twotank.tank import Tank

TINY = ["--tanks", "8", "--chunk", "2", "--budget", "4", "--margin-budget", "3", "--rounds", "1",
        "--repeats", "1", "--episodes", "3", "--steps", "30", "--batch-size", "8",
        "--check-budget", "3"]  # fmt: skip


def _pretrain(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "rl_agent.cli", "pretrain", *args],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


@pytest.mark.timeout(600)
def test_a_pretraining_killed_and_resumed_redoes_no_finished_unit(tmp_path: Path) -> None:
    out = tmp_path / "tuner.pt"
    work = tmp_path / "tuner.pt.work"
    p = _pretrain("--out", str(out), "--workers", "0", *TINY)
    deadline = time.monotonic() + 300
    while not (work / "teacher-001.npz").exists():
        assert p.poll() is None, p.communicate()
        assert time.monotonic() < deadline, "no unit finished in 300 s"
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=30)
    done = {f.name: f.stat().st_mtime_ns for f in work.glob("*.npz")}
    assert "teacher-000.npz" in done
    assert not out.exists()
    # without --resume the work directory is refused, naming it
    again = _pretrain("--out", str(out), "--workers", "0", *TINY)
    _, err = again.communicate(timeout=120)
    assert again.returncode == 2
    assert "tuner.pt.work holds a previous pretraining: --resume" in err
    # other settings than the stopped run's are refused too
    other = _pretrain("--out", str(out), "--workers", "0", "--resume", *TINY, "--seed", "5")
    _, err = other.communicate(timeout=120)
    assert other.returncode == 2
    assert "was started with other settings" in err
    resumed = _pretrain("--out", str(out), "--workers", "0", "--resume", *TINY)
    so, err = resumed.communicate(timeout=500)
    assert resumed.returncode == 0, err
    for name, mtime in done.items():  # finished units were read, not redone
        assert (work / name).stat().st_mtime_ns == mtime, name
    assert "rl-agent pretrain [teacher 4/4]" in err  # progress, with the time left
    assert "rl-agent pretrain [teacher's margin 4/4]" in err
    assert len(list(work.glob("margin-*.npz"))) == 4
    with np.load(work / "round-0-000.npz") as r, np.load(work / "margin-000.npz") as m:
        assert np.allclose(r["y"][: len(m["x"])], m["x"])  # the rollouts learn the margin's target
    assert "min left" in err
    _, card = meta.load(out)
    assert card["config"]["tanks"] == 8
    assert card["units_reused"]["teacher"].endswith(" of 4")  # the card says what it did not time
    assert card["heldout_split"] == "heldout-v1"
    assert set(card["model_ranges"]) == {"k", "tau_s", "theta_s", "tau2_s"}
    assert len(card["heldout_rows"]) == 40  # 20 held-out tanks x 2 starts
    assert out.with_suffix(".md").read_text(encoding="utf-8").startswith("# Model card")
    assert f"wrote {out}" in so


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--tanks", "0"], "--tanks: Input should be greater than or equal to 1"),
        (["--factor", "1"], "--factor: Input should be greater than 1"),
        (["--workers", "-1"], "--workers must be >= 0"),
    ],
)
def test_bad_flags_are_refused_naming_them(tmp_path: Path, flags: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["pretrain", "--out", str(tmp_path / "t.pt"), *flags]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "t.pt.work").exists()  # nothing started


def test_a_family_file_narrows_the_ranges_and_bad_ones_are_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from twotank import family

    good = tmp_path / "big.toml"
    good.write_text("[family]\nr_tank_cm = [15.0, 30.0]\nspan_cm = [200.0]\n", encoding="utf-8")
    ranges = family.load_ranges(good)
    tanks = family.sample(5, 0, ranges)
    assert all(15.0 <= t.r_tank_cm <= 30.0 and t.span_cm == 200.0 for t in tanks)
    for body, msg in [
        ("[family]\nwheels = [1, 2]\n", "family.wheels: unknown field"),
        ("[family]\nr_tank_cm = [1.0, 30.0]\n", "family.r_tank_cm: 1 is outside a tank's 2 .. 100"),
        ("[family]\nr_pipe_cm = [0.8, 0.4]\n", "family.r_pipe_cm: [lo, hi] with lo <= hi"),
        ("[tanks]\n", "expected one [family] table"),
    ]:
        bad = tmp_path / "bad.toml"
        bad.write_text(body, encoding="utf-8")
        assert cli.main(["pretrain", "--out", str(tmp_path / "t.pt"), "--family", str(bad)]) == 2
        assert msg in capsys.readouterr().err


def test_the_curvature_is_the_hessian_of_a_quadratic() -> None:
    hess = np.array([[2.0, 0.5, 0.1], [0.5, 1.0, 0.2], [0.1, 0.2, 0.3]])
    x0 = np.array([0.3, -4.0, 2.0])

    def f(x: np.ndarray) -> float:
        d = x - x0
        return float(0.5 * d @ hess @ d + 1.0)

    probes = pretrain._probes(x0, 0.2)
    got = pretrain.curvature(f(x0), [f(p) for p in probes], 0.2)
    assert np.allclose(got, hess)
    # a saddle is made a minimum: no direction is free
    flat = pretrain.curvature(0.0, [0.0] * len(probes), 0.2)
    assert np.allclose(flat, np.eye(3) * pretrain.CURVATURE_FLOOR)


def test_a_rollout_is_the_hmis_schedule_and_holds_the_step_limit() -> None:
    tank = Tank(noise_cm=0.0)
    start = scaled_start(2.0, tank.level_gain_pct())
    wild = pretrain.Tuning(kp=90.0, ki=2.0, kd=250.0)
    ctx, hist = pretrain.rollout([tank], [start], lambda i, c, g, e: [pretrain.limit(wild, g[0], 4.0)],
                                 episodes=3, seed=0, noise=False)  # fmt: skip
    assert ctx.shape == (1, 3, meta.context.DIM)
    assert ctx[0, 0, -1] == 1.0 and ctx[0, 1, -1] == -1.0  # up to 65, down to 60, ...
    g1 = hist[1][0]
    assert g1.kp <= start.kp * 4.0 + 0.05 + 1e-6  # a factor 4 and the floor, no more
    # kd: a factor of the paper's kd0 = 0.01 kp and its floor, or a derivative time of TD_S
    assert start.kd * 4.0 + 4.0 < g1.kd <= pretrain.TD_S * g1.kp * (1 + 1e-5)  # the PLC keeps float32


@pytest.mark.timeout(300)
def test_tasks_run_on_a_local_ray_in_order() -> None:
    seen: list[int] = []
    with cluster.session(workers=1):
        out = cluster.map_tasks(abs, [-3, 2, -1], on_done=lambda i, r, n: seen.append(n))
    assert out == [3, 2, 1]
    assert seen == [1, 2, 3]
