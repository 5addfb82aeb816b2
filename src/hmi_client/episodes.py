"""The episode protocol between the HMI, which runs episodes, and an agent, which answers them.

Both sides own only their half; this module owns the whole, so that the two halves cannot drift:

1. **Readiness is a handshake.** An HMI whose schedule waits for an agent's gains writes a fresh
   number to ``lab.agent_hello`` and waits until ``lab.agent_ready`` holds the same number. An
   agent that sees a hello it has not answered writes the gains it wants in force, then
   ``lab.agent_ack`` (the last episode it has answered in this data directory; 0 for none), and
   only then ``lab.agent_ready``. A stale ``lab.agent_ready`` or ``lab.agent_ack`` left by an
   earlier session cannot pass for an answer: the hello is new, and the agent's answer rewrites
   the ack. Start-up order does not matter, and nothing sleeps a fixed time.
2. **Episodes.** The HMI appends ``episode_end`` (with ``training``, ``fallback``) to
   ``events.jsonl`` once an episode's samples are recorded and any fallback has settled. The
   agent reads the log with a cursor (:class:`EventReader`), learns from each finished training
   episode it has not answered, writes its gains, then ``lab.agent_ack = episode``. The HMI
   holds the next episode until ``lab.agent_ack >= episode`` (:meth:`HmiLink.await_ack`).
3. **Restarts pair up.** A restarted agent resumes from its checkpoint and answers the HMI's
   hello again. A restarted HMI (``resume``) reads ``events.jsonl`` (:func:`resume_point`): it
   skips the episodes its schedule already finished, numbers new episodes after every id the
   log has seen (an episode cut off mid-way is never confused with its re-run), marks each cut
   episode ``episode_discarded``, says hello, and waits for the agent's answer to the last
   finished training episode before the next one. A resumed schedule with nothing left to run
   ends at once when that episode is answered already: an agent that has answered every episode
   may have exited (compose's does), and there is nothing to say hello for. A cut episode has no ``episode_end``, so
   no agent learns from it and no count includes it; the schedule runs it again under a new id.
4. **A PLC restart cuts what is running.** The HMI's sample clock sees the scan counter go back
   (``PlcRestarted``), also while it waits for the agent; the run stops there, and the resumed
   run starts over on the new PLC: hello (the agent writes its gains into the fresh PLC), then
   the cut episode again.

Episode ids are unique within a data directory; the agent's checkpoint and the HMI's log both
key on them.
"""

from __future__ import annotations

import asyncio
import json
import secrets
import time
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hmi_client import data
from hmi_client.tags import TagClient

EXPERIMENT_START = "experiment_start"
EPISODE_START = "episode_start"
EPISODE_END = "episode_end"
EPISODE_DISCARDED = (
    "episode_discarded"  # cut by a crash: not counted, learned from or rerun as itself
)
WAITING_FOR_GAINS = "waiting_for_gains"
GAINS_RECEIVED = "gains_received"
GAINS_TIMEOUT = "gains_timeout"

ACK = "lab.agent_ack"
HELLO = "lab.agent_hello"
READY = "lab.agent_ready"
TAGS = (ACK, HELLO, READY)

_POLL_S = 0.05


class EventReader:
    """``events.jsonl`` read incrementally: each :meth:`new` returns only what was appended
    since the last (whole lines only: a line being written is read once it is complete)."""

    def __init__(self, directory: Path) -> None:
        self.path = directory / data.EVENTS
        self.offset = 0

    def new(self) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        lines, self.offset = data.complete_lines(self.path, self.offset)
        return [json.loads(line) for line in lines if line.strip()]


@dataclass(frozen=True)
class Finished:
    """A training episode the HMI finished: what an agent answers."""

    episode: int
    fallback: str  # why the HMI fell back to the safe gains in it ('' if it did not)


def finished_training(events: Iterable[dict[str, Any]]) -> list[Finished]:
    return [
        Finished(int(e["episode"]), e.get("fallback") or "")
        for e in events
        if e["event"] == EPISODE_END and e.get("training")
    ]


@dataclass(frozen=True)
class ResumePoint:
    """Where a restarted HMI's schedule continues."""

    done: int  # episodes of the schedule already finished
    next_episode: int  # id of the next episode (after every id in the log)
    last_training: int  # id of the last finished training episode (0 if none)
    cut: tuple[
        int, ...
    ] = ()  # episodes started and never finished (cut by a crash), not yet discarded


def resume_point(directory: Path, name: str) -> ResumePoint:
    """The schedule ``name``'s progress in ``directory``'s log: episodes finished since its last
    fresh (not resumed) start."""
    path = directory / data.EVENTS
    events = data.read_events(directory) if path.exists() else []
    done = 0
    last_training = 0
    highest = 0
    mine = False
    open_: dict[int, None] = {}  # started, not ended, not discarded (in order)
    for e in events:
        kind = e["event"]
        if "episode" in e and isinstance(e["episode"], int):
            highest = max(highest, e["episode"])
        if kind == EXPERIMENT_START:
            mine = e.get("name") == name
            if mine and not e.get("resumed"):
                done, last_training = 0, 0
                open_.clear()
        elif kind == EPISODE_START and mine:
            open_[int(e["episode"])] = None
        elif kind == EPISODE_DISCARDED:
            open_.pop(int(e["episode"]), None)
        elif kind == EPISODE_END and mine:
            open_.pop(int(e["episode"]), None)
            done += 1
            if e.get("training"):
                last_training = int(e["episode"])
    return ResumePoint(done, highest + 1, last_training, tuple(open_))


Guard = Callable[[], Awaitable[None]]


async def _until(
    check: Callable[[], Awaitable[bool]],
    timeout_s: float,
    stop: asyncio.Event | None,
    poll_s: float = _POLL_S,
    guard: Guard | None = None,
) -> bool:
    """True once ``check`` holds; False at the timeout or when ``stop`` is set. ``guard``
    runs before each check and may raise (``SampleClock.same_plc``: the PLC restarted)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if guard is not None:
            await guard()
        if await check():
            return True
        if (stop is not None and stop.is_set()) or time.monotonic() > deadline:
            return False
        await asyncio.sleep(poll_s)


class HmiLink:
    """The HMI's half: say hello, wait for an episode's acknowledgement."""

    def __init__(self, plc: TagClient, guard: Guard | None = None) -> None:
        self.plc = plc
        self.guard = guard  # raises while waiting if the PLC restarted under the wait

    def missing(self) -> list[str]:
        """The protocol's tags the PLC's map lacks (a real HC900 must be configured with them)."""
        return [t for t in TAGS if t not in self.plc.map]

    async def hello(self, timeout_s: float, stop: asyncio.Event | None = None) -> bool:
        """A fresh hello; True once an agent has answered it (its gains are in force)."""
        nonce = secrets.randbelow(2**31 - 1) + 1
        await self.plc.write({HELLO: nonce})

        async def answered() -> bool:
            return int((await self.plc.read(READY))[READY]) == nonce

        return await _until(answered, timeout_s, stop, guard=self.guard)

    async def await_ack(
        self, episode: int, timeout_s: float, stop: asyncio.Event | None = None
    ) -> bool:
        """True once the agent has answered ``episode`` (``lab.agent_ack >= episode``)."""

        return await _until(lambda: self.answered(episode), timeout_s, stop, guard=self.guard)

    async def answered(self, episode: int) -> bool:
        """Whether an agent has answered ``episode`` on this PLC (``lab.agent_ack >= episode``;
        episode ids are unique within a data directory, and a restarted PLC holds 0)."""
        return int((await self.plc.read(ACK))[ACK]) >= episode


class AgentLink:
    """The agent's half: finished episodes from the log, hellos and acknowledgements."""

    def __init__(self, plc: TagClient, directory: Path) -> None:
        self.plc = plc
        self.events = EventReader(directory)
        self.answered_hello = 0
        self._finished: list[Finished] = []

    def finished_after(self, episode: int) -> list[Finished]:
        """Finished training episodes with ids above ``episode``, oldest first."""
        self._finished += finished_training(self.events.new())
        self._finished = [f for f in self._finished if f.episode > episode]
        return sorted(set(self._finished), key=lambda f: f.episode)

    async def hello_to_answer(self) -> int | None:
        """A hello this agent has not answered (None if there is none, or no protocol tags)."""
        if HELLO not in self.plc.map:
            return None
        hello = int((await self.plc.read(HELLO))[HELLO])
        return hello if hello and hello != self.answered_hello else None

    async def answer_hello(self, hello: int, last_episode: int) -> None:
        """Call once the gains wanted in force are written: acknowledge, then say ready."""
        await self.plc.write({ACK: last_episode})
        await self.plc.write({READY: hello})
        self.answered_hello = hello

    async def ack(self, episode: int) -> None:
        await self.plc.write({ACK: episode})
