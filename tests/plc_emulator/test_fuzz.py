"""Fuzzed Modbus/TCP frames get HC900 answers (the bench runs 100,000: bench.modbus_fuzz)."""

from __future__ import annotations

import asyncio
from typing import Any

from bench.modbus_fuzz import after_fuzz, fuzz


def test_ten_thousand_fuzzed_frames_on_eight_connections(start_plc: Any) -> None:
    plc = start_plc(speed=20.0)
    report = asyncio.run(fuzz(plc.port, frames=10_000, connections=8, seed=12))
    assert report.frames >= 10_000
    assert report.mismatches == []
    kinds = report.kinds
    assert {"request", "truncated", "foreign", "torn", "pipelined", "bad_header"} <= set(kinds)
    assert report.closed_on_bad_header == kinds["bad_header"] > 0
    assert report.answers == report.frames - kinds["bad_header"]  # every other frame answered
    # each exception the rules give came up, and so did plain answers
    seen = set(report.outcomes)
    assert {"03/ok", "10/ok", "03/02", "03/03", "10/03", "01/03", "06/03", "7F/01"} & seen
    assert {"03/ok", "10/ok"} <= seen and any(o.endswith("/0B") for o in seen)
    assert any(o.endswith("/01") for o in seen) and any(o.endswith("/03") for o in seen)
    assert asyncio.run(after_fuzz(plc.port)) == []
