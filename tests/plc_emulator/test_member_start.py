"""A family member served by ``plc-emulator serve --plant`` starts on, and falls back to, a
tuning from its own step test (SIMC Tc = 2 theta) that settles; the paper's kp = 4, what it
started on before, does not settle on the members with the longest sample lines."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import pytest

from hc900 import paper_start
from hmi_client.config import PlcConnection
from hmi_client.experiments import evaluate
from hmi_client.tags import TagClient
from plc_emulator.config import EmulatorConfig
from twotank import batch, best, family
from twotank.tank import Tank

# the two members of `family --sample 8 --seed 1` with the longest transport delays (14.3 s
# and 13.7 s: the one the issue saw sit 9.5 cm off its setpoint is the first)
SLOWEST = sorted(family.sample(8, 1), key=lambda t: -t.dead_time_s)[:2]


def test_the_papers_rig_keeps_the_papers_start_and_a_member_gets_its_own() -> None:
    assert EmulatorConfig().level.kp == 4.0 and EmulatorConfig().safe.kp == 4.0
    assert EmulatorConfig(plant=Tank(valve_pct=50.0)).level.kp == 4.0  # a condition, not a rig
    member = SLOWEST[0]
    cfg = EmulatorConfig(plant=member)
    want = best.safe_start(member)
    assert (cfg.level.kp, cfg.level.ki, cfg.level.kd) == pytest.approx((want.kp, want.ki, want.kd))
    assert cfg.safe.kp == pytest.approx(want.kp)
    # an explicit tuning is the user's
    assert EmulatorConfig(
        plant=member, level={"kp": 1.5, "ki": 0.01, "kd": 0.0, "dt_s": 1.0}
    ).level.kp == 1.5


@pytest.mark.parametrize("member", SLOWEST, ids=lambda t: f"delay-{t.dead_time_s:.1f}s")
def test_a_served_member_settles_on_the_tuning_it_starts_on(
    plc_process: Any, tmp_path: Path, member: Tank
) -> None:
    quiet = best.quiet(member)
    path = tmp_path / "member.toml"
    path.write_text(quiet.as_toml(), encoding="utf-8")
    plc = plc_process("--speed", "max", "--start-held", "--plant", str(path))
    conn = PlcConnection(port=plc.port, timeout_s=5.0)

    async def run() -> tuple[Any, dict[str, float]]:
        async with TagClient(conn) as tags:
            safe = await tags.read("loop1.gain", "loop1.safe_gain")
        ev = await evaluate(conn, None, tmp_path / "ev", hold_s=900.0,
                            setpoints=quiet.evaluation_setpoints)  # fmt: skip
        return ev, safe

    ev, safe = asyncio.run(asyncio.wait_for(run(), timeout=240))
    start = best.safe_start(member)
    assert safe["loop1.gain"] == pytest.approx(start.kp, rel=1e-6)
    assert safe["loop1.safe_gain"] == pytest.approx(start.kp, rel=1e-6)
    assert len(ev.steps) == 4
    for step in ev.steps.values():
        assert math.isfinite(step.st_s) and step.st_s < 900.0  # within 5 % of the step, for good
        assert step.os_pct < 25.0
    # the paper's start on the same member does not settle: it is what the member had before
    (kp4,) = batch.evaluate([quiet], [paper_start(4.0)], hold_s=900.0)
    assert any(not math.isfinite(s.st_s) for s in kp4.steps) or kp4.os_pct > 50.0


def test_the_safe_gains_are_a_tuning_whose_law_is_the_loops() -> None:
    from pydantic import ValidationError

    from hc900 import Tuning

    cfg = EmulatorConfig(safe={"kp": 3.0, "ki": 0.01, "kd": 0.0})
    assert isinstance(cfg.safe, Tuning) and isinstance(cfg.level, Tuning)
    assert cfg.safe.to_hc900().reset == pytest.approx(0.2)
    with pytest.raises(ValidationError, match=r"safe\.ktau"):
        EmulatorConfig(safe={"kp": 3.0, "ki": 0.01, "kd": 0.0, "ktau": 0.5})
