"""Demo of the soft-PLC: start `plc-emulator serve` as its own process, poll it over Modbus/TCP,
step the level setpoint 60 -> 65 cm and print live level and flow. Ends by itself (about 30 s).

This is a stand-in for `tanklab lab` until the HMI and the agent exist.
"""

from __future__ import annotations

import signal
import socket
import struct
import subprocess
import sys
import time

from pymodbus.client import ModbusTcpClient

SPEED = 20.0
RUN_PLANT_S = 600.0
STEP_AT_S = 60.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _f32(words: list[int]) -> float:
    return float(struct.unpack(">f", struct.pack(">HH", *words))[0])


def main() -> int:
    port = _free_port()
    plc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "plc_emulator.cli",
            "serve",
            "--port",
            str(port),
            "--speed",
            str(SPEED),
            "--seed",
            "1",
            "--log-level",
            "warning",
        ],
    )
    client = ModbusTcpClient("127.0.0.1", port=port, timeout=2)
    try:
        for _ in range(100):
            if client.connect():
                break
            time.sleep(0.1)
        else:
            print("demo: the emulator did not start", file=sys.stderr)
            return 1
        print(
            f"soft-PLC on 127.0.0.1:{port}, speed {SPEED:g}x; "
            f"level loop SP 60 cm, step to 65 cm at t={STEP_AT_S:g} s"
        )
        print(
            f"{'plant t [s]':>11} {'SP [cm]':>8} {'level [cm]':>10} {'flow SP [%]':>11} "
            f"{'inflow [L/min]':>14} {'pump [%]':>8}"
        )
        stepped = False
        next_print = 0.0
        while True:
            t = _f32(client.read_holding_registers(0x18C0, count=2, device_id=1).registers)
            loop1 = client.read_holding_registers(0x0040, count=8, device_id=1).registers
            loop2 = client.read_holding_registers(0x0140, count=2, device_id=1).registers
            pump = _f32(client.read_holding_registers(0x18CA, count=2, device_id=1).registers)
            pv, wsp, out = _f32(loop1[0:2]), _f32(loop1[4:6]), _f32(loop1[6:8])
            if t >= next_print:
                print(
                    f"{t:11.1f} {wsp:8.2f} {pv:10.3f} {out:11.2f} {_f32(loop2):14.3f} {pump:8.2f}",
                    flush=True,
                )
                next_print += 20.0
            if not stepped and t >= STEP_AT_S:
                client.write_registers(
                    0x0044, list(struct.unpack(">HH", struct.pack(">f", 65.0))), device_id=1
                )
                stepped = True
            if t >= RUN_PLANT_S:
                break
            time.sleep(0.05)
    finally:
        client.close()
        plc.send_signal(signal.SIGTERM)
        rc = plc.wait(timeout=10)
    return 0 if rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
