"""The paper's agent: TD3 whose actor is the PID itself and whose critic is a GRU.

It learns from the HMI's recorded process data and writes the tuned gains back to the PLC's
registers through the HMI's tag client (never pymodbus directly), so the product of training
is a set of gains a PLC can run.

    networks   PidActor (the incremental PID as a torch module), GruCritic, TwinCritic
    rewards    the paper's four costs, by name
    td3        losses and the update as pure functions over a batch
    replay     (s, u, r, s') from process data; a ring buffer
    trainer    the loop through the lab: wait for an episode, update, write gains, checkpoint
    context, meta, pretrain   the pretrained context agent (issue 31)
    offline    a tuning proposed from the plant's history alone (``rl-agent offline``)
    dataset    recorded episodes as a Minari dataset, and back
    cli        ``rl-agent train``, ``pretrain``, ``offline``
"""
