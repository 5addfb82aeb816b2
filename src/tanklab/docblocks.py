"""The manual's shell blocks: found, parsed, run, and their shown output brought up to date.

Each fenced ``sh`` block in README.md and docs/ carries a marker on the line above it:

- ``<!-- run -->``: run as written, in bash with ``-euo pipefail``, in one scratch directory per
  page (the blocks of a page share it, as a reader's shell would), and must exit 0 (or the N of
  ``<!-- run: exit N -->``);
- ``<!-- serve -->``: started in the background and left running for the page's later blocks
  (a soft-PLC at ``--speed max``, a dashboard); the runner waits for its port, and stops it at
  the page's end. ``<!-- serve: instead -->`` stops the page's servers first (the reader's
  Ctrl-C);
- ``<!-- not run: WHY -->``: what cannot run here (a real HC900's address, ``docker compose``,
  a Ray cluster, a run of many minutes), said why.

The soft-PLC's and the dashboard's usual ports (5020, 8802 with TLS, 8080) become free ones in
what is run, and the environment points every command at them (``TANKLAB_PLC_PORT``,
``TANKLAB_HMI_PORT``, ...); in what is shown they are the usual ones again. A ``text`` block
right after a run block is that block's shown output: :func:`refresh` rewrites it from a run
(``make pictures``). ``tests/test_docs_commands.py`` runs every page, and parses every invocation
of tanklab's four commands with its own parser.
"""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from tanklab.parts import free_port

__all__ = ["Block", "BlockFailed", "blocks", "commands", "ours", "refresh", "run_page"]

MARKER = re.compile(r"^<!-- (run(?:: exit (\d+))?|serve(?:: instead)?|not run: (.+?)) -->$")
FENCE = re.compile(r"^(\s*)```(\w*)")
SHELLS = ("bash", "shell", "console", "shell-session", "zsh")
PROGRAMS = ("plc-emulator", "hmi-client", "rl-agent", "tanklab")
PORTS = {"5020": "plc", "8802": "tls", "8080": "http"}
BLOCK_TIMEOUT_S = 300
SERVE_WAIT_S = 60
# what a page refers to from the repository, linked into its scratch directory
LINKED = ("examples", "docker-compose.yml", "Dockerfile")
SHOWN_LINES = 24  # a refreshed output keeps its first and last lines, this many in all


@dataclass
class Block:
    """One ``sh`` block: where it is, its marker's kind and its text."""

    page: Path
    line: int  # the fence's line, 1-based
    kind: str  # run | serve | instead (a serve that stops the others first) | skip
    text: str
    why: str = ""
    exit_code: int = 0
    output: tuple[int, int] | None = field(default=None, repr=False)  # shown output's lines

    def where(self, root: Path) -> str:
        page = self.page.relative_to(root) if self.page.is_relative_to(root) else self.page
        return f"{page}:{self.line}"


class BlockFailed(AssertionError):
    """A run block that exited otherwise than its marker says, or a server that never listened."""


def blocks(page: Path) -> tuple[list[Block], list[str]]:
    """The page's ``sh`` blocks, and the problems: a block without a marker, a shell fence
    other than ``sh`` (which would escape the test)."""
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
        where = f"{page.name}:{start + 1}"
        if lang in SHELLS:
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
        kind = "skip" if why else "instead" if word == "serve: instead" else (
            "serve" if word == "serve" else "run")  # fmt: skip
        block = Block(page, start + 1, kind, "\n".join(body), why or "", int(code or 0))
        # the shown output: a ```text block after at most one blank line
        j = i + 1 if i < len(lines) and not lines[i].strip() else i
        if kind == "run" and j < len(lines) and lines[j].strip() == "```text":
            k = j + 1
            while k < len(lines) and lines[k].strip() != "```":
                k += 1
            if not any("--8<--" in ln for ln in lines[j + 1 : k]):  # a snippet: its own maker
                block.output = (j + 1, k)  # 0-based: the output's first line, the fence after
        out.append(block)
    return out, bad


def commands(text: str) -> list[list[str]]:
    """The simple commands of a block: continuation lines joined, heredoc bodies left out,
    split at ``;``, ``&&``, ``||``, ``|``, ``&``, with leading ``VAR=value`` words and
    redirections dropped."""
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
            elif tok in (";", "&&", "||", "|", "&", "(", ")"):
                out.append(cmd)
                cmd = []
            elif set(tok) <= set("<>&"):
                skip_next = True  # the redirection's target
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
    if cmd and Path(cmd[0]).name in PROGRAMS:
        return Path(cmd[0]).name, cmd[1:]
    return None


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _stop(servers: list[subprocess.Popen[bytes]]) -> None:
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
    servers.clear()


def run_page(
    page: Path, root: Path, workdir: Path, bin_dir: Path
) -> Iterator[tuple[Block, str]]:
    """Run the page's run and serve blocks in order, in ``workdir``, with ``bin_dir`` first on
    PATH; yield each run block with its output (stdout, then stderr; the usual ports put back).
    Raises :class:`BlockFailed` at the first block that fails."""
    ports = {name: free_port() for name in PORTS.values()}
    env = {
        **os.environ,
        "PATH": f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}",
        "TANKLAB_PLC_PORT": str(ports["plc"]),
        "TANKLAB_HMI_PORT": str(ports["plc"]),
        "TANKLAB_DASHBOARD_HTTP_PORT": str(ports["http"]),
        "TANKLAB_LAB_HTTP_PORT": str(ports["http"]),
        "COLUMNS": "100",
        "NO_COLOR": "1",
    }
    for name in LINKED:
        if not (workdir / name).exists():
            (workdir / name).symlink_to(root / name)
    servers: list[subprocess.Popen[bytes]] = []
    try:
        for b in (b for b in blocks(page)[0] if b.kind != "skip"):
            text = b.text
            for usual, name in PORTS.items():
                text = re.sub(rf"\b{usual}\b", str(ports[name]), text)
            if b.kind == "instead":
                _stop(servers)
            if b.kind in ("serve", "instead"):
                log_path = workdir / f"serve-{b.line}.log"
                with log_path.open("wb") as log:
                    proc = subprocess.Popen(["bash", "-c", f"exec {text.strip()}"],
                                            cwd=workdir, env=env, stdout=log,
                                            stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
                servers.append(proc)
                port = ports["http"] if "dashboard" in text else ports["tls"] if (
                    "--tls-cert" in text) else ports["plc"]  # fmt: skip
                deadline = time.monotonic() + SERVE_WAIT_S
                while not _listening(port):
                    if proc.poll() is not None:
                        raise BlockFailed(f"{b.where(root)}: exited {proc.returncode}:\n"
                                          + log_path.read_text(errors="replace"))  # fmt: skip
                    if time.monotonic() > deadline:
                        raise BlockFailed(f"{b.where(root)}: nothing listens on {port}")
                    time.sleep(0.1)
                continue
            # stderr into stdout, in the order a terminal shows them
            r = subprocess.run(["bash", "-euo", "pipefail", "-c", text], cwd=workdir, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               timeout=BLOCK_TIMEOUT_S, stdin=subprocess.DEVNULL)  # fmt: skip
            if r.returncode != b.exit_code:
                raise BlockFailed(
                    f"{b.where(root)}: exit {r.returncode}, expected {b.exit_code}\n"
                    f"--- block ---\n{text}\n--- output ---\n{r.stdout[-6000:]}"
                )
            yield b, _shown(r.stdout, ports, workdir)
    finally:
        _stop(servers)


def _shown(out: str, ports: dict[str, int], workdir: Path) -> str:
    """A block's output as the page shows it: the usual ports, no scratch paths, no tokens."""
    for usual, name in PORTS.items():
        out = re.sub(rf"\b{ports[name]}\b", usual, out)
    out = re.sub(r"token=[\w-]+", "token=...", out)
    return out.replace(str(workdir) + "/", "").replace(str(workdir), ".")


def trim(text: str, lines: int = SHOWN_LINES) -> list[str]:
    """At most ``lines`` lines: the first and the last ones, and how many were left out."""
    rows = text.rstrip("\n").splitlines()
    if len(rows) <= lines:
        return rows
    head = lines // 3
    tail = lines - head - 1
    return [*rows[:head], f"... ({len(rows) - head - tail} lines)", *rows[-tail:]]


def refresh(page: Path, outputs: dict[int, str]) -> bool:
    """Rewrite the page's shown outputs (the ``text`` block after each run block) with
    ``outputs`` (by the block's line), trimmed; whether the page changed."""
    lines = page.read_text(encoding="utf-8").splitlines()
    spans = sorted(
        (b.output, outputs[b.line]) for b in blocks(page)[0]
        if b.output is not None and b.line in outputs
    )  # fmt: skip
    new = list(lines)
    for (start, end), text in reversed(spans):
        new[start:end] = trim(text) or ["(no output)"]
    if new == lines:
        return False
    page.write_text("\n".join(new) + "\n", encoding="utf-8")
    return True
