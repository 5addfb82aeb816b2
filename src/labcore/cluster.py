"""Ray, in one place: a session on a local Ray or a cluster, and a map of tasks over it.

``tanklab sweep`` and ``rl-agent pretrain`` both run their work here. ``session(address=None,
workers=N)`` starts a local Ray with N CPUs (``ray start --head`` is not needed), or joins the
cluster at ``address``; ``workers=0`` without an address runs every task in this process, in
order (no Ray at all: for tests and for a machine without it). Ray's usage statistics stay off:
these machines are often offline.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

T = TypeVar("T")
R = TypeVar("R")

_STATE: dict[str, bool] = {"ray": False}


def _call(fn: Callable[[T], R], job: T) -> R:
    """A task: ``fn`` (any picklable callable, a partial too) of ``job``."""
    return fn(job)


class ClusterError(RuntimeError):
    """The Ray cluster at an address could not be joined; the message says why, in one line."""


def _why(address: str, exc: BaseException) -> str:
    if type(exc).__name__ == "AuthenticationError" or "InvalidAuthToken" in str(exc):
        return (
            f"the Ray cluster at {address} refused this client: it wants the cluster's token. "
            "Copy ~/.ray/auth_token from the head (ray get-auth-token there) to this machine, "
            "or set RAY_AUTH_TOKEN to it (or RAY_AUTH_TOKEN_PATH to a file holding it)"
        )
    first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return f"cannot join the Ray cluster at {address}: {first}"


@contextlib.contextmanager
def session(*, address: str | None = None, workers: int | None = None) -> Iterator[None]:
    """Ray for the tasks of this block (none with ``workers=0`` and no ``address``)."""
    if address is None and workers == 0:
        yield
        return
    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # offline machines: no prompt, no call
    kw: dict[str, Any] = {"address": address} if address else {"num_cpus": workers}
    try:
        ray.init(include_dashboard=False, log_to_driver=False, **kw)
    except ConnectionError as exc:  # ray.exceptions.AuthenticationError is one
        if address is None:
            raise
        raise ClusterError(_why(address, exc)) from None
    _STATE["ray"] = True
    try:
        yield
    finally:
        _STATE["ray"] = False
        ray.shutdown()


def map_tasks(
    fn: Callable[[T], R],
    jobs: Sequence[T],
    *,
    on_done: Callable[[int, R, int], None] | None = None,
) -> list[R]:
    """``fn`` of every job, as Ray tasks of one CPU each inside a :func:`session` (else in this
    process); the results in the order of ``jobs``. ``on_done(index, result, done so far)``
    as each ends, in the order they end."""
    results: list[R | None] = [None] * len(jobs)
    if not _STATE["ray"]:
        for i, job in enumerate(jobs):
            results[i] = r = fn(job)
            if on_done is not None:
                on_done(i, r, i + 1)
        return [r for r in results if r is not None]
    import ray

    task: Any = ray.remote(num_cpus=1)(_call)
    pending = {task.remote(fn, job): i for i, job in enumerate(jobs)}
    done = 0
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        i = pending.pop(ready[0])
        results[i] = r = ray.get(ready[0])
        done += 1
        if on_done is not None:
            on_done(i, r, done)
    return [r for r in results if r is not None]
