"""`tanklab sweep` on a local Ray, as a user runs it; a run gives the same numbers outside Ray."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from tanklab.sweep import RunSpec, run_one, summary
from tests.tanklab.helpers import run_tanklab

pytestmark = pytest.mark.timeout(900)


def ray_processes_gone(timeout_s: float) -> bool:
    """No ``ray::`` process left within ``timeout_s`` (a shut-down Ray's workers exit on their
    own, later on a loaded machine)."""
    deadline = time.monotonic() + timeout_s
    while True:
        left = subprocess.run(["pgrep", "-f", "ray::"], capture_output=True, text=True,
                              check=False)  # fmt: skip
        if not left.stdout.strip():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.5)

TINY = ["--episodes", "1", "--hold-s", "20", "--eval-hold-s", "20", "--settle-s", "10",
        "--condition", "nominal", "--condition", "valve50"]  # fmt: skip


def test_a_tiny_sweep_on_a_local_ray(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    r = run_tanklab("sweep", "--init-kp", "2", "--init-kp", "4", *TINY, "--out", str(out),
                    "--workers", "2", timeout=600)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    assert "2 runs on a local Ray" in r.stderr
    assert "[1/2]" in r.stderr and "[2/2]" in r.stderr and "min left" in r.stderr
    doc = json.loads((out / "sweep.json").read_text(encoding="utf-8"))
    runs: list[dict[str, Any]] = doc["runs"]
    assert [e["key"] for e in runs] == ["kp2_abs_du2_s0", "kp4_abs_du2_s0"]
    for e, kp in zip(runs, (2.0, 4.0), strict=True):
        assert e["config"]["init_kp"] == kp and e["seed"] == 0
        assert set(e["gains"]) == {"kp", "ki", "kd", "ktau"}
        assert set(e["metrics"]) == {"nominal", "valve50"}
        assert e["metrics"]["nominal"]["iae"] > 0
        assert (Path(e["data"]) / "data").is_dir()  # every run's raw data under --out/runs
    assert doc["summary"] == json.loads(json.dumps(summary(runs)))
    md = (out / "report.md").read_text(encoding="utf-8")
    assert "kp=2 abs_du2" in md and "kp=4 abs_du2" in md and "## robust" in md
    assert (out / "figures" / "sweep_iae.png").read_bytes()[:4] == b"\x89PNG"
    assert ray_processes_gone(timeout_s=60), "the local Ray's processes outlived the sweep"
    # a run is its spec: the same numbers one after another in this process, without Ray
    e = runs[1]
    spec = RunSpec.model_validate({"config": e["config"], "seed": e["seed"], **e["spec"]})
    again = run_one(spec, str(tmp_path / "again"))
    # (as JSON text: a response that never settles has st_s NaN, and NaN != NaN)
    assert json.dumps(again["gains"]) == json.dumps(e["gains"])
    assert json.dumps(again["metrics"], sort_keys=True) == json.dumps(e["metrics"], sort_keys=True)


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--condition", "windy"], "sweep.condition"),
        (["--reward", "best"], "--reward"),
        (["--seeds", "0"], "sweep.seeds"),
        (["--init-kp", "-1"], "init_kp"),
    ],
)
def test_bad_flags_name_the_field_and_start_nothing(
    tmp_path: Path, args: list[str], needle: str
) -> None:
    out = tmp_path / "never"
    r = run_tanklab("sweep", *args, "--out", str(out), timeout=60)
    assert r.returncode == 2 and needle in r.stderr, r.stderr
    assert not out.exists()


def test_a_run_spec_refuses_what_it_could_not_run() -> None:
    from pydantic import ValidationError

    from hc900 import Tuning
    from tanklab.sweep import FixedTuning, RunConfig

    simc = FixedTuning(label="SIMC Tc=20", key="simc_tc20", tuning=Tuning(kp=2.9, ki=0.024, kd=0.0))
    assert RunSpec(config=simc, seed=0, conditions=("nominal",)).key == "simc_tc20_s0"
    with pytest.raises(ValidationError, match="fixed-gains run is its evaluation"):
        RunSpec(config=simc, seed=0, conditions=())
    with pytest.raises(ValidationError, match="not windy"):
        RunSpec(config=RunConfig(init_kp=4.0), seed=0, conditions=("nominal", "windy"))
    assert RunSpec(config=RunConfig(init_kp=4.0), seed=0, conditions=()).conditions == ()
    with pytest.raises(ValidationError, match="key"):
        FixedTuning(label="x", key="has space", tuning=Tuning(kp=1, ki=0, kd=0))
    # an entry's config comes back as its kind
    again = RunSpec.model_validate({"config": simc.model_dump(), "seed": 0})
    assert isinstance(again.config, FixedTuning) and again.config == simc
