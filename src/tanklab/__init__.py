"""The lab as a whole: every part on one machine (``tanklab lab``), each as its own process
talking to the others only over Modbus/TCP and the data directory, as the containers do."""
