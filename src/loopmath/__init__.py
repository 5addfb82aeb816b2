"""The control math of one loop, as pure functions with units (as python-control's are).

- ``fopdt``: FOPDT and second-lag models and their fits to step data;
- ``tuning_rules``: SIMC; ``relay``: the limit cycle and the relay rules (Accutune's kind);
- ``closed_loop``: the PID law on a model, its step response and overshoot (its sample loop
  in ``sampled``, compiled by numba in ``jit``, which also owns the law's compiled form);
- ``sensitivity``: the maximum sensitivity Ms;
- ``metrics``: the paper's metrics of a step response;
- ``gain_search``: Bayesian optimisation of PID gains; ``oracle``: the best PID's direct search;
- ``identify``: the loop's model from closed-loop operating data (no step test).

It imports nothing of the project but ``hc900`` (the PID law and the gains' units): the soft-PLC,
the HMI, the agent and the study all take their control math from here.
"""
