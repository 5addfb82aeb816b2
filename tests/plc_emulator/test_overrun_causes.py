"""bench.overrun_probe's reading of the kernel's trace: each marked overrun put down to a cause."""

from __future__ import annotations

from bench.overrun_probe import causes, parse_trace

PLC = "          python-100    [000] {flags} {t:.6f}: {what}"
IDLE = "          <idle>-0      [000] {flags} {t:.6f}: {what}"
SLEEP = "sched_switch: prev_comm=python prev_pid=100 prev_prio=49 prev_state=S ==> next_comm=swapper/0 next_pid=0 next_prio=120"
WAKE = "sched_switch: prev_comm=swapper/0 prev_pid=0 prev_prio=120 prev_state=R ==> next_comm=python next_pid=100 next_prio=49"
TIMER = "local_timer_entry: vector=236"


def mark(t: float, n: int, late_ms: float) -> str:
    return PLC.format(flags="...1.", t=t, what=f"tracing_mark_write: tanklab overrun {n} late_ms={late_ms:.3f}")


def trace(*lines: str) -> str:
    return "# tracer: nop\n#\n" + "\n".join(lines) + "\n"


def test_each_marked_overrun_gets_the_cause_the_trace_shows() -> None:
    text = trace(
        # 1: asleep from 10.000, the timer fires 5 ms later on an idle CPU
        PLC.format(flags="d..2.", t=10.000, what=SLEEP),
        IDLE.format(flags="d.h1.", t=10.005, what=TIMER),
        IDLE.format(flags="d..2.", t=10.00501, what=WAKE),
        mark(10.0051, 1, 3.0),
        # 2: running from 20.000, nothing at all in the guest for 4 ms
        IDLE.format(flags="d..2.", t=20.000, what=WAKE),
        mark(20.004, 2, 3.0),
        # 3: preempted by a kernel worker
        PLC.format(flags="d..2.", t=30.000, what="sched_switch: prev_comm=python prev_pid=100 prev_prio=49 prev_state=R ==> next_comm=kworker/0:1 next_pid=55 next_prio=120"),
        "     kworker/0:1-55     [000] d..2. 30.003000: sched_switch: prev_comm=kworker/0:1 prev_pid=55 prev_prio=120 prev_state=I ==> next_comm=python next_pid=100 next_prio=49",
        mark(30.0031, 3, 2.5),
        # 4: the disk's interrupt
        PLC.format(flags="d.h..", t=40.001, what="irq_handler_entry: irq=36 name=virtio1-req.0"),
        mark(40.003, 4, 2.5),
        # 5: events every 0.5 ms: nothing explains it
        *(PLC.format(flags="d.h..", t=50.0 + k * 0.0005, what=TIMER) for k in range(8)),
        mark(50.004, 5, 2.5),
    )
    got = causes(parse_trace(text), period_s=0.002)
    assert got == {
        "asleep, woken late (the hypervisor ran the idle CPU late)": 1,
        "running, no guest event for most of the delay (the hypervisor)": 1,
        "another task ran on the PLC's CPU (kworker/0:1)": 1,
        "a device interrupt": 1,
        "unexplained": 1,
    }


def test_a_trace_without_marks_has_no_causes() -> None:
    text = trace(PLC.format(flags="d..2.", t=1.0, what=SLEEP), IDLE.format(flags="d..2.", t=1.001, what=WAKE))
    assert parse_trace(text)[0].pid == 100
    assert sum(causes(parse_trace(text), period_s=0.002).values()) == 0
