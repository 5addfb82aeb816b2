"""Every shell command in the manual is run, or at least parsed, by this test.

How blocks are marked and run is ``tanklab.docblocks``. Here every page with run blocks is run
against its own soft-PLC (its serve blocks) at ``--speed max``, each block with a timeout, and
every invocation of ``plc-emulator``, ``hmi-client``, ``rl-agent`` and ``tanklab`` in every
block, run or not, is parsed by that command's own parser: a flag renamed in code fails here
even where the command cannot run (a real HC900, docker compose, a Ray cluster).
"""

from __future__ import annotations

import contextlib
import io
import shlex
import sys
import time
from pathlib import Path

import pytest

from tanklab import docblocks
from tanklab.docblocks import Block, BlockFailed, blocks, commands, ours
from tanklab.manual import CLIS

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
PAGES = [p for p in PAGES if "snippets" not in p.parts]
BIN = Path(sys.executable).parent
ALL = [b for p in PAGES for b in blocks(p)[0]]


def test_every_shell_block_is_marked() -> None:
    bad = [b for p in PAGES for b in blocks(p)[1]]
    assert bad == [], "\n".join(bad)
    assert len(ALL) > 40 and sum(b.kind != "skip" for b in ALL) > 20  # the manual, not a few
    assert set(CLIS) == set(docblocks.PROGRAMS)


def test_markers_and_shown_outputs_are_found(tmp_path: Path) -> None:
    page = tmp_path / "p.md"
    page.write_text(
        "<!-- run -->\n```sh\necho hi\n```\n\n```text\nold\n```\n"
        "<!-- not run: a real HC900 -->\n```sh\nhmi-client --host 192.0.2.10 read loop1.pv\n```\n"
        "```sh\necho unmarked\n```\n```bash\necho bash\n```\n",
        encoding="utf-8",
    )
    found, bad = blocks(page)
    assert [(b.kind, b.why) for b in found] == [("run", ""), ("skip", "a real HC900")]
    assert found[0].output == (6, 7)  # 0-based: the line after ```text, the closing fence
    assert len(bad) == 2 and "without" in bad[0] and "```bash" in bad[1]
    assert docblocks.refresh(page, {2: "new\n"})
    assert "```text\nnew\n```" in page.read_text(encoding="utf-8")
    assert not docblocks.refresh(page, {2: "new\n"})  # up to date: not rewritten


INVOCATIONS = [
    pytest.param(b, prog, args, id=f"{b.where(ROOT)} {prog} {' '.join(args)[:50]}")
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
    assert code == 0, f"{block.where(ROOT)}: `{prog} {shlex.join(args)}`: {err.getvalue()}"


def test_the_parse_check_finds_a_renamed_flag() -> None:
    ((prog, args),) = [ours(c) for c in commands("hmi-client --velocity 3 read loop1.pv")]  # type: ignore[misc]
    with pytest.raises(SystemExit) as exc, contextlib.redirect_stderr(io.StringIO()):
        CLIS[prog]().parse_args(args)
    assert exc.value.code == 2
    assert commands("a=1 tanklab lab --out x && cat <<'EOF' > f\nrl-agent nope\nEOF\n") == [
        ["tanklab", "lab", "--out", "x"], ["cat"]]  # fmt: skip


RUN_PAGES = sorted({b.page for b in ALL if b.kind != "skip"})


@pytest.mark.timeout(1200)
@pytest.mark.parametrize("page", RUN_PAGES, ids=[str(p.relative_to(ROOT)) for p in RUN_PAGES])
def test_the_page_runs(page: Path, tmp_path: Path) -> None:
    t0 = time.monotonic()
    try:
        ran = list(docblocks.run_page(page, ROOT, tmp_path, BIN))
    except BlockFailed as exc:
        pytest.fail(str(exc), pytrace=False)
    assert ran, page
    print(f"{page.relative_to(ROOT)}: {len(ran)} blocks in {time.monotonic() - t0:.1f} s")


def test_a_failing_block_fails_the_page(tmp_path: Path) -> None:
    page = tmp_path / "p.md"
    page.write_text("<!-- run -->\n```sh\nhmi-client --velocity 3 read loop1.pv\n```\n",
                    encoding="utf-8")  # fmt: skip
    work = tmp_path / "w"
    work.mkdir()
    with pytest.raises(BlockFailed, match="exit 2, expected 0"):
        list(docblocks.run_page(page, ROOT, work, BIN))
