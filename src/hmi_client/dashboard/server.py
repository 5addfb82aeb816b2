"""The dashboard's server: polls the PLC through the tag client, streams it to the page.

    GET  /              the page (faceplates, trends, controls)
    GET  /api/tags      the tags the page shows, with units, ranges and access
    GET  /api/state     connection state, latest values and the trend history
    GET  /api/stream    server-sent events: one JSON snapshot each poll
    POST /api/write     {"values": {"loop1.wsp": 62}} or {"gains": {"kp": 3, "ki": 0.05, "kd": 0}}
                        -> 200 {"ok": true, "written": {...}}; 400 for a value the map refuses
                        (nothing sent), 409 when the PLC refuses (with its exception code),
                        503 when the PLC is unreachable

Who may do what is ``access.Access``: a write needs the run's token as a Bearer header, the
dashboard's own Origin and a JSON body (401, 403, 415 otherwise; 403 on a read-only
dashboard); reads need the token too when the dashboard is bound off loopback. Every write
request, answered or refused, is a line of the audit log (``audit.AuditLog``).

Everything goes through ``TagClient``: the same checks as the CLI, and no pymodbus here.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections import deque
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import structlog
import uvicorn
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from hc900 import LEVEL, Tuning
from hmi_client.dashboard.access import Access, Refusal, new_token
from hmi_client.dashboard.audit import AuditEntry, AuditLog
from hmi_client.errors import PlcError, RequestRefused, TagError
from hmi_client.tags import TagClient

log = structlog.get_logger("hmi_client")
STATIC = Path(__file__).with_name("static")
WATCHED = (
    "plant.time_s", "loop1.pv", "loop1.wsp", "loop1.out", "loop1.gain", "loop1.reset", "loop1.rate",
    "loop1.auto", "loop1.out_lo", "loop1.out_hi", "loop2.pv", "loop2.wsp", "loop2.out", "loop2.gain",
    "loop2.reset", "loop2.rate", "loop2.auto", "plant.level_cm", "plant.inflow_lpm", "plant.outflow_lpm",
    "plant.pump_pct", "plant.outflow_valve_pct", "lab.episode", "lab.fallback_count", "lab.speed",
)  # fmt: skip
TREND = ("plant.time_s", "loop1.pv", "loop1.wsp", "loop1.out", "loop2.out", "loop1.gain", "loop1.reset",
         "loop1.rate", "lab.episode")  # fmt: skip


class LiveState:
    """The latest values and a bounded trend history, kept by one polling task."""

    def __init__(self, plc: TagClient, *, poll_hz: float = 5.0, history: int = 3000) -> None:
        self.plc = plc
        self.tags = tuple(t for t in WATCHED if t in plc.map)
        self.poll_s = 1.0 / poll_hz
        self.values: dict[str, float] = {}
        self.history: deque[list[float]] = deque(maxlen=history)
        self.connected = False
        self.last_ok = 0.0
        self.error = ""
        self.changed = asyncio.Condition()
        self.seq = 0

    def snapshot(self) -> dict[str, Any]:
        age = time.time() - self.last_ok if self.last_ok else None
        return {
            "seq": self.seq,
            "connected": self.connected,
            "age_s": age,
            "error": self.error,
            "values": self.values,
            "wall_time": time.time(),
        }

    async def run(self, stop: asyncio.Event) -> None:
        delay = self.plc.conn.backoff_s
        while not stop.is_set():
            try:
                if not self.connected:
                    await self.plc.connect()
                    self.connected, self.error, delay = True, "", self.plc.conn.backoff_s
                self.values = await self.plc.read(*self.tags)
                self.last_ok = time.time()
                t = self.values.get("plant.time_s", self.last_ok)
                if not self.history or t != self.history[-1][0]:
                    self.history.append([t, *(self.values.get(k, float("nan")) for k in TREND[1:])])
                wait = self.poll_s
            except PlcError as exc:
                self.connected, self.error = False, str(exc)
                await self.plc.close()
                wait, delay = delay, min(max(delay * 2, 0.1), self.plc.conn.backoff_max_s)
            self.seq += 1
            async with self.changed:
                self.changed.notify_all()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=wait)


def parse_write(body: object, plc: TagClient) -> dict[str, float]:
    """The register values a write request asks for; ``TagError`` for a body that is not one."""
    if not isinstance(body, dict):
        raise TagError("the body must be a JSON object")
    if "gains" in body:
        g = body["gains"]
        if not isinstance(g, dict):
            raise TagError("gains must be an object with kp, ki, kd")
        try:
            gains = Tuning(kp=float(g["kp"]), ki=float(g["ki"]), kd=float(g["kd"]))
            return LEVEL.tuning_values(plc.tuning_for(gains))
        except (KeyError, TypeError, ValueError) as exc:
            raise TagError(f"gains: {exc}") from None
    raw = body.get("values")
    if not isinstance(raw, dict) or not raw:
        raise TagError("values must be an object of tag: number")
    try:
        return {str(k): float(v) for k, v in raw.items()}
    except (TypeError, ValueError) as exc:
        raise TagError(f"values: {exc}") from None


MAX_BODY = 64 * 1024


async def _body(request: Request) -> bytes | None:
    """The request's body, or None when it is longer than ``MAX_BODY``."""
    out = bytearray()
    async for chunk in request.stream():
        out += chunk
        if len(out) > MAX_BODY:
            return None
    return bytes(out)


def build_app(
    plc: TagClient, state: LiveState, access: Access, audit: AuditLog | None = None
) -> Starlette:
    def refused(r: Refusal) -> Response:
        return JSONResponse({"ok": False, "error": r.reason}, status_code=r.status)

    def guard_read(request: Request) -> Response | None:
        r = access.check_read(request.headers, request.query_params)
        return None if r is None else refused(r)

    async def index(_: Request) -> Response:
        return FileResponse(STATIC / "index.html", headers={"Referrer-Policy": "no-referrer"})

    async def tags(request: Request) -> Response:
        if (no := guard_read(request)) is not None:
            return no
        out = []
        for name in state.tags:
            t = plc.map[name]
            out.append(
                {
                    "name": name,
                    "unit": t.unit,
                    "access": t.access.value,
                    "description": t.description,
                    "range": [t.lo if t.lo > -1e300 else None, t.hi if t.hi < 1e300 else None],
                }
            )
        return JSONResponse({"tags": out, "trend": list(TREND), "read_only": access.read_only})

    async def api_state(request: Request) -> Response:
        if (no := guard_read(request)) is not None:
            return no
        return JSONResponse(
            {**state.snapshot(), "history": list(state.history), "read_only": access.read_only}
        )

    async def stream(request: Request) -> Response:
        if (no := guard_read(request)) is not None:
            return no

        async def events() -> AsyncIterator[str]:
            seen = -1
            while not await request.is_disconnected():
                async with state.changed:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(state.changed.wait(), timeout=2.0)
                if state.seq != seen:
                    seen = state.seq
                    yield f"data: {json.dumps(state.snapshot())}\n\n"
                else:
                    yield ": keep-alive\n\n"

        return StreamingResponse(
            events(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    async def write(request: Request) -> Response:
        client = f"{request.client.host}:{request.client.port}" if request.client else "?"
        raw = await _body(request)
        try:  # parsed once: what the request asks is audited whether or not it is refused
            body, is_json = (json.loads(raw), True) if raw is not None else (None, False)
        except ValueError:
            body, is_json = None, False
        try:
            asked, bad = parse_write(body, plc), None
        except TagError as exc:
            asked, bad = {}, exc

        def answer(status: int, body: dict[str, Any], old: dict[str, float | None]) -> Response:
            if audit is not None:
                audit.record(
                    AuditEntry(
                        client=client,
                        new=asked,
                        old=old,
                        outcome="written" if status == 200 else "refused",
                        status=status,
                        reason=str(body.get("error", "")),
                        origin=request.headers.get("origin"),
                    )
                )
            return JSONResponse(body, status_code=status)

        polled: dict[str, float | None] = {k: state.values.get(k) for k in asked}
        if (r := access.check_write(request.headers, request.url.scheme)) is not None:
            log.warning("dashboard_write_refused", client=client, status=r.status, reason=r.reason)
            return answer(r.status, {"ok": False, "error": r.reason}, polled)
        if raw is None:
            return answer(413, {"ok": False, "error": f"the body is over {MAX_BODY} bytes"}, polled)
        if not is_json:
            return answer(400, {"ok": False, "error": "the body is not JSON"}, polled)
        if bad is not None:
            return answer(400, {"ok": False, "error": f"{bad} (nothing was sent)"}, polled)
        values = asked
        try:
            plc.check_write(values)
            old: dict[str, float | None] = dict(await plc.read(*values))
            await plc.write(values)
        except TagError as exc:
            return answer(400, {"ok": False, "error": f"{exc} (nothing was sent)"}, polled)
        except RequestRefused as exc:
            return answer(409, {"ok": False, "error": str(exc), "code": exc.code}, polled)
        except PlcError as exc:
            return answer(503, {"ok": False, "error": str(exc)}, polled)
        log.info(
            "dashboard_write", client=client, **{k.replace(".", "_"): v for k, v in values.items()}
        )
        return answer(200, {"ok": True, "written": values}, old)

    return Starlette(routes=[
        Route("/", index), Route("/api/tags", tags), Route("/api/state", api_state),
        Route("/api/stream", stream), Route("/api/write", write, methods=["POST"]),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ])  # fmt: skip


class _Server(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self) -> Any:
        # The lab's CLIs own SIGINT/SIGTERM and stop every part in order.
        yield


class Dashboard:
    """The dashboard as one object: ``async with Dashboard(plc, port=0) as d: print(d.url)``.

    ``token`` is the one writes need (a random one when None); ``url`` carries it, as the
    address to open. ``audit_log`` is where every write request is recorded (None: nowhere, for
    tests that do not look). ``plc.conn.read_only`` makes the whole dashboard read-only."""

    def __init__(
        self,
        plc: TagClient,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        poll_hz: float = 5.0,
        token: str | None = None,
        audit_log: Path | None = None,
        allowed_origins: tuple[str, ...] = (),
        private_reads: bool = False,
    ) -> None:
        self.plc = plc
        self.token = token or new_token()
        self.access = Access.for_bind(
            self.token,
            host,
            read_only=plc.conn.read_only,
            private_reads=private_reads,
            origins=allowed_origins,
        )
        self.audit = AuditLog(audit_log) if audit_log is not None else None
        self.state = LiveState(plc, poll_hz=poll_hz)
        self.app = build_app(plc, self.state, self.access, self.audit)
        self._server = uvicorn.Server(
            uvicorn.Config(
                self.app,
                host=host,
                port=port,
                log_level="warning",
                lifespan="off",
                timeout_graceful_shutdown=1,
            )
        )
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task[Any]] = []
        self.host = host
        self.port = port

    @property
    def base_url(self) -> str:
        """The page's address; for a wildcard bind, the loopback one (it reaches it too)."""
        host = {"0.0.0.0": "127.0.0.1", "::": "::1", "": "127.0.0.1"}.get(self.host, self.host)
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/"

    @property
    def url(self) -> str:
        """The address to open: the page with its token, as Jupyter prints it."""
        return f"{self.base_url}?token={self.token}"

    async def start(self) -> None:
        self._tasks.append(asyncio.create_task(self.state.run(self._stop), name="dashboard-poll"))
        self._tasks.append(asyncio.create_task(self._server.serve(), name="dashboard-http"))
        for _ in range(200):
            if self._server.started:
                break
            if self._tasks[1].done():
                await self.close()
                raise OSError(f"dashboard could not listen on {self.host}:{self.port}")
            await asyncio.sleep(0.025)
        sock = self._server.servers[0].sockets[0]
        self.port = int(sock.getsockname()[1])
        log.info("dashboard_started", url=self.base_url, read_only=self.access.read_only)

    async def wait(self) -> None:
        await asyncio.gather(*self._tasks)

    async def close(self) -> None:
        self._stop.set()
        self._server.should_exit = True
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, SystemExit):
                await asyncio.wait_for(t, timeout=5)
        self._tasks.clear()
        await self.plc.close()
        if self.audit is not None:
            self.audit.close()

    async def __aenter__(self) -> Dashboard:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
