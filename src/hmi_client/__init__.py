"""The operator station: reads and writes the PLC's tags over Modbus/TCP, records process data,
runs experiments with the paper's safe-gain supervisor, and serves a live web HMI.

It talks to the PLC only over Modbus/TCP, so it works unchanged against a real HC900 (another
unit id, float format, or a custom map file). pymodbus is imported in ``modbus_client`` only.
"""
