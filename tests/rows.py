"""A recorded level-loop sample for tests: a plant at rest at 60 cm on the default gains,
with the fields a test cares about given by name."""

from __future__ import annotations

from typing import Any

from hc900 import sample
from hmi_client.data import Row

_AT_REST: dict[str, Any] = {
    "wall_time": 0.0, "plc_run": 0, "scan": 0, "plant_time_s": 0.0, "episode": 1, "sp": 60.0,
    "pv": 60.0, "out": 35.0, "u_hat": 35.0, "gain": 4.0, "reset": 1.0, "rate": 0.0, "kp": 4.0,
    "ki": 0.0667, "kd": 0.0, "ktau": 0.1, "auto": 1, "flow_pv": 10.0, "pump_pct": 17.0,
    "valve_pct": 100.0, "flow_gain": 0.2, "fallbacks": 0, "missed": 0, "flags": "",
}  # fmt: skip
# a sample field no test sets (one added to hc900.sample) is 0 at rest
AT_REST = Row(**({f.name: f.kind(0) for f in sample.FIELDS} | _AT_REST))


def sample_row(**fields: Any) -> Row:
    return AT_REST.replace(**fields)
