"""Run every benchmark in turn (not part of the test suite): `make bench`."""

from __future__ import annotations

import sys

from bench import modbus_fuzz, modbus_throughput, recorder, scan_fidelity, sim_speed


def main() -> int:
    results = [
        sim_speed.main([]),
        modbus_throughput.main([]),
        scan_fidelity.main([]),
        recorder.main([]),
        modbus_fuzz.main([]),
    ]
    return 0 if all(r == 0 for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
