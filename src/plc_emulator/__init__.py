"""The soft-PLC: an HC900 emulated over Modbus/TCP, running the two-tank rig (``twotank``: the
plant and the paper's cascade PID, level loop onto flow loop) at a fixed scan rate.

Layers, pure core first (in ``twotank`` and ``hc900.pid_law``), then ``image`` (register image and
write validation), ``scan`` (the engine that paces scans and applies writes), ``modbus_server``
(the only pymodbus import), ``plc`` (lifecycle), ``cli``.
"""
