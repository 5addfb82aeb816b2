"""Every shell command in the manual is run, or at least parsed, by this test.

Each fenced ``sh`` block in README.md and docs/ carries a marker on the line above it:

- ``<!-- run -->``: run as written, in bash with ``-euo pipefail``, in one scratch directory per
  page (blocks of a page share it, as a reader's shell would), and must exit 0 (or the N of
  ``<!-- run: exit N -->``);
- ``<!-- serve -->``: started in the background and left running for the page's later blocks
  (a soft-PLC at ``--speed max``, a dashboard); the test waits for its port, then stops it;
  ``<!-- serve: instead -->`` stops the page's servers first (the reader's Ctrl-C);
- ``<!-- not run: WHY -->``: what cannot run here (a real HC900's address, ``docker compose``,
  a Ray cluster, a run of many minutes), said why.

The soft-PLC's and the dashboard's usual ports (5020, 8802 with TLS, 8080) become free ones, and
the environment points every command at them (``TANKLAB_PLC_PORT``, ``TANKLAB_HMI_PORT``, ...).
Every invocation of ``plc-emulator``, ``hmi-client``, ``rl-agent`` and ``tanklab`` in every
block, run or not, is also parsed by that command's own parser: a flag renamed in code fails
here even where the command cannot run.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tanklab.manual import CLIS

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
PAGES = [p for p in PAGES if "snippets" not in p.parts]
BIN = Path(sys.executable).parent
MARKER = re.compile(r"^<!-- (run(?:: exit (\d+))?|serve(?:: instead)?|not run: (.+?)) -->$")
FENCE = re.compile(r"^(\s*)```(\w*)")
BLOCK_TIMEOUT_S = 300
SERVE_WAIT_S = 60
PORTS = {"5020": "plc", "8802": "tls", "8080": "http"}


@dataclass
class Block:
    page: Path
    line: int
    kind: str  # run | serve | instead (a serve that stops the others first) | skip
    text: str
    why: str = ""
    exit_code: int = 0

    @property
    def where(self) -> str:
        return f"{self.page.relative_to(ROOT)}:{self.line}"


def blocks(page: Path) -> tuple[list[Block], list[str]]:
    """The page's shell blocks, and the places of those without a marker (or with a shell
    fence other than ``sh``)."""
    lines = page.read_text(encoding="utf-8").splitlines()
    out: list[Block] = []
    bad: list[str] = []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, lang = m.groups()
        start = i
        i += 1
        body = []
        while i < len(lines) and not lines[i].startswith(f"{indent}```"):
            body.append(lines[i][len(indent) :])
            i += 1
        i += 1
        where = f"{page.relative_to(ROOT)}:{start + 1}"
        if lang in ("bash", "shell", "console", "shell-session", "zsh"):
            bad.append(f"{where}: a ```{lang} block; shell commands go in ```sh with a marker")
            continue
        if lang != "sh":
            continue
        mark = MARKER.match(lines[start - 1].strip()) if start else None
        if mark is None:
            bad.append(f"{where}: a ```sh block without <!-- run -->, <!-- serve --> or "
                       "<!-- not run: why -->")  # fmt: skip
            continue
        word, code, why = mark.groups()
        kind = "serve" if word.startswith("serve") else "skip" if why else "run"
        kind = "instead" if word == "serve: instead" else kind
        out.append(Block(page, start + 1, kind, "\n".join(body), why or "", int(code or 0)))
    return out, bad


ALL = [b for p in PAGES for b in blocks(p)[0]]


def test_every_shell_block_is_marked() -> None:
    bad = [b for p in PAGES for b in blocks(p)[1]]
    assert bad == [], "\n".join(bad)
    assert len(ALL) > 40 and sum(b.kind != "skip" for b in ALL) > 20  # the manual, not a few


def commands(text: str) -> list[list[str]]:
    """The simple commands of a block: continuation lines joined, heredoc bodies left out,
    split at ``;``, ``&&``, ``||``, ``|``, ``&``, with leading ``VAR=value`` words and redirections
    dropped."""
    text = text.replace("\\\n", " ")
    kept: list[str] = []
    heredoc: str | None = None
    for line in text.splitlines():
        if heredoc is not None:
            if line.strip() == heredoc:
                heredoc = None
            continue
        if m := re.search(r"<<-?\s*'?\"?(\w+)", line):
            heredoc = m.group(1)
        kept.append(line)
    out: list[list[str]] = []
    for line in kept:
        lex = shlex.shlex(line, posix=True, punctuation_chars=";&|<>()")
        lex.whitespace_split = True
        lex.commenters = "#"
        cmd: list[str] = []
        skip_next = False
        for tok in lex:
            if skip_next:
                skip_next = False
                continue
            if tok in (";", "&&", "||", "|", "&", "(", ")"):
                out.append(cmd)
                cmd = []
            elif set(tok) <= set("<>&") or tok in ("2>", "2>&1"):
                skip_next = tok not in ("2>&1",)
            elif not cmd and re.match(r"^\w+=", tok):
                continue
            else:
                cmd.append(tok)
        out.append(cmd)
    return [c for c in out if c]


def ours(cmd: list[str]) -> tuple[str, list[str]] | None:
    """(program, its arguments) when ``cmd`` runs one of tanklab's four commands."""
    while cmd and cmd[0] in ("timeout", "nohup", "exec", "sudo", "env"):
        cmd = cmd[2:] if cmd[0] == "timeout" else cmd[1:]
    if cmd and Path(cmd[0]).name in CLIS:
        return Path(cmd[0]).name, cmd[1:]
    return None


INVOCATIONS = [
    pytest.param(b, prog, args, id=f"{b.where} {prog} {' '.join(args)[:50]}")
    for b in ALL
    for c in commands(b.text)
    if (found := ours(c)) is not None
    for prog, args in [found]
]


@pytest.mark.parametrize(("block", "prog", "args"), INVOCATIONS)
def test_every_command_in_the_docs_parses(block: Block, prog: str, args: list[str]) -> None:
    err = io.StringIO()
    code: int | str | None = 0
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            CLIS[prog]().parse_args(args)
        except SystemExit as exc:  # --help exits 0; a bad flag 2
            code = exc.code
    assert code == 0, f"{block.where}: `{prog} {shlex.join(args)}`: {err.getvalue()}"


def test_the_parse_check_finds_a_renamed_flag() -> None:
    b = Block(ROOT / "README.md", 1, "skip", "hmi-client --velocity 3 read loop1.pv  # no such")
    ((prog, args),) = [ours(c) for c in commands(b.text)]  # type: ignore[misc]
    with pytest.raises(SystemExit) as exc, contextlib.redirect_stderr(io.StringIO()):
        CLIS[prog]().parse_args(args)
    assert exc.value.code == 2
    assert commands("a=1 tanklab lab --out x && cat <<'EOF' > f\nrl-agent nope\nEOF\n") == [
        ["tanklab", "lab", "--out", "x"], ["cat"]]  # fmt: skip


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def stop(servers: list[subprocess.Popen[bytes]]) -> None:
    """Ctrl-C to each server's process group; SIGKILL after 15 s."""
    for proc in servers:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGINT)
    for proc in servers:
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=15)


RUN_PAGES = sorted({b.page for b in ALL if b.kind != "skip"})


@pytest.mark.timeout(1200)
@pytest.mark.parametrize("page", RUN_PAGES, ids=[str(p.relative_to(ROOT)) for p in RUN_PAGES])
def test_the_page_runs(page: Path, tmp_path: Path) -> None:
    ports = {name: free_port() for name in PORTS.values()}
    env = {
        **os.environ,
        "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}",
        "TANKLAB_PLC_PORT": str(ports["plc"]),
        "TANKLAB_HMI_PORT": str(ports["plc"]),
        "TANKLAB_DASHBOARD_HTTP_PORT": str(ports["http"]),
        "TANKLAB_LAB_HTTP_PORT": str(ports["http"]),
        "COLUMNS": "100",
    }
    for name in ("examples", "docker-compose.yml", "Dockerfile"):  # what a page refers to
        (tmp_path / name).symlink_to(ROOT / name)
    servers: list[subprocess.Popen[bytes]] = []
    t0 = time.monotonic()
    try:
        for b in (b for b in ALL if b.page == page and b.kind != "skip"):
            text = b.text
            for usual, name in PORTS.items():
                text = re.sub(rf"\b{usual}\b", str(ports[name]), text)
            if b.kind == "instead":
                stop(servers)
                servers.clear()
            if b.kind in ("serve", "instead"):
                log = (tmp_path / f"serve-{b.line}.log").open("wb")
                proc = subprocess.Popen(["bash", "-c", f"exec {text.strip()}"], cwd=tmp_path,
                                        env=env, stdout=log, stderr=subprocess.STDOUT,
                                        start_new_session=True)  # fmt: skip
                servers.append(proc)
                port = ports["http"] if "dashboard" in text else ports["tls"] if (
                    "--tls-cert" in text) else ports["plc"]  # fmt: skip
                deadline = time.monotonic() + SERVE_WAIT_S
                while not listening(port):
                    assert proc.poll() is None, f"{b.where}: exited {proc.returncode}: " + (
                        tmp_path / f"serve-{b.line}.log").read_text()  # fmt: skip
                    assert time.monotonic() < deadline, f"{b.where}: nothing on {port}"
                    time.sleep(0.1)
                continue
            r = subprocess.run(["bash", "-euo", "pipefail", "-c", text], cwd=tmp_path, env=env,
                               capture_output=True, text=True, timeout=BLOCK_TIMEOUT_S,
                               stdin=subprocess.DEVNULL)  # fmt: skip
            assert r.returncode == b.exit_code, (
                f"{b.where}: exit {r.returncode}, expected {b.exit_code}\n--- block ---\n{text}"
                f"\n--- stdout ---\n{r.stdout[-3000:]}\n--- stderr ---\n{r.stderr[-3000:]}"
            )
    finally:
        stop(servers)
    print(f"{page.relative_to(ROOT)}: {time.monotonic() - t0:.1f} s")
