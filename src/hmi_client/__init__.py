"""The operator station: reads and writes the PLC's tags over Modbus/TCP, records process data,
runs experiments with the paper's safe-gain supervisor, and serves a live web HMI.

It talks to the PLC only over Modbus/TCP, so it works unchanged against a real HC900 (another
unit id, float format, or a custom map file). pymodbus is imported in ``modbus_client`` only.

    tags, modbus_client   the tag client (typed reads and writes) over one pymodbus adapter
    clock                 the PLC's level-loop samples as a clock (pace, lockstep, heartbeat)
    recorder, data        process data: the sample log, append-only CSV, events.jsonl
    historian             a plant's history (recordings, historians' CSV exports), screened
    proposal              the offline proposal document (rl-agent offline; write --from)
    experiments/          schema, presets, supervisor (pure), runner (one session), procedures
    episodes              the episode protocol with an agent (hello/ready, episode_end, ack)
    analysis/             FOPDT fit, SIMC, relay rules, metrics, sensitivity, gain search
    cli, cli_study        ``hmi-client``; dashboard/ the web HMI
"""
