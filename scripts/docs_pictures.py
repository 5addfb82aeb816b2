"""Make the manual's pictures and shown output from real runs (``make pictures``).

Each step runs the real thing and writes what the manual shows:

- ``lab``: ``tanklab lab`` with ``make lab``'s arguments (on a free dashboard port), the
  dashboard opened in headless Chromium while the agent trains: ``docs/images/dashboard.png``,
  and the lab's printed output, trimmed, in ``docs/snippets/lab.txt``;
- ``study``: ``tanklab reproduce`` (about 18 min on 2 cores; ``--study DIR`` takes a run that
  already finished instead): its evaluation, step-test and learning-curve figures in
  ``docs/images/``, its verdict in ``docs/snippets/verdict.md``;
- ``outputs``: every page's run blocks run as the docs test runs them
  (``tanklab.docblocks``), and the output shown after each block rewritten from that run;
- ``site``: ``mkdocs build --strict`` and the built home page opened in Chromium:
  ``out/docs/site-home.png``.

    .venv/bin/python scripts/docs_pictures.py                 # all four
    .venv/bin/python scripts/docs_pictures.py lab site
    .venv/bin/python scripts/docs_pictures.py study --study out/reproduce
"""

from __future__ import annotations

import argparse
import os
import re
import secrets
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
IMAGES = ROOT / "docs" / "images"
SNIPPETS = ROOT / "docs" / "snippets"
OUT = ROOT / "out" / "docs"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
# make lab's job (Makefile), here on a free dashboard port and its own directory
LAB_ARGS = ["lab", "--speed", "50", "--episodes", "12", "--overwrite"]
SHOT_AFTER_EPISODE = 6  # the trend then holds several training steps


def chromium() -> str:
    path = shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        sys.exit("docs_pictures: chromium is missing (make system-deps)")
    return path


def trim(lines: list[str], head: int, tail: int) -> list[str]:
    """The first ``head`` and last ``tail`` lines, with a marker where lines were left out."""
    if len(lines) <= head + tail + 1:
        return lines
    return [*lines[:head], f"  ... ({len(lines) - head - tail} lines)", *lines[-tail:]]


def lab() -> None:
    from playwright.sync_api import expect, sync_playwright

    from tanklab.parts import free_port

    out = OUT / "lab"
    token = secrets.token_urlsafe(16)
    env = {**os.environ, "TANKLAB_DASHBOARD_TOKEN": token}
    cmd = [str(BIN / "tanklab"), *LAB_ARGS, "--out", str(out), "--http-port", str(free_port())]
    print("docs_pictures:", " ".join(cmd[1:]), flush=True)
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []
    url: list[str] = []
    episodes = threading.Semaphore(0)

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            line = line.rstrip("\n")
            print(line, flush=True)
            lines.append(line.replace(token, "…"))
            if m := re.search(r"dashboard (http://\S+)", line):
                url.append(m.group(1))
            if re.match(r"\s+episode\s+\d+/", line):
                episodes.release()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        for _ in range(SHOT_AFTER_EPISODE):
            if not episodes.acquire(timeout=300):
                sys.exit("docs_pictures: the lab printed no episode in 5 min")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium(), args=CHROMIUM_ARGS)
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 950})
                page.goto(url[0])
                expect(page.get_by_test_id("conn")).to_have_text("PLC online", timeout=15_000)
                page.wait_for_timeout(4000)  # a few polls onto the trend
                IMAGES.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(IMAGES / "dashboard.png"), full_page=True)
            finally:
                browser.close()
        print(f"docs_pictures: wrote {IMAGES / 'dashboard.png'}", flush=True)
        if proc.wait(timeout=1800) != 0:
            sys.exit(f"docs_pictures: tanklab lab exited with {proc.returncode}")
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=60)
    reader.join(timeout=10)
    shown = [re.sub(r"/tmp\S*|" + re.escape(str(ROOT)) + "/", "", ln) for ln in lines]
    SNIPPETS.mkdir(parents=True, exist_ok=True)
    (SNIPPETS / "lab.txt").write_text("\n".join(trim(shown, 6, 12)) + "\n", encoding="utf-8")
    print(f"docs_pictures: wrote {SNIPPETS / 'lab.txt'}", flush=True)


def study(run: Path | None) -> None:
    if run is None:
        run = OUT / "study"
        cmd = [str(BIN / "tanklab"), "reproduce", "--out", str(run), "--overwrite"]
        print("docs_pictures:", " ".join(cmd[1:]), flush=True)
        subprocess.run(cmd, check=True, timeout=7200)
    figures = run / "figures"
    IMAGES.mkdir(parents=True, exist_ok=True)
    for name in ("evaluation", "step_test", "learning_curve", "gains"):
        shutil.copyfile(figures / f"{name}.png", IMAGES / f"study-{name}.png")
    report = (run / "report.md").read_text(encoding="utf-8")
    m = re.search(r"^## Verdict.*?$\n(.*?)(?=^## )", report, re.S | re.M)
    if m is None:
        sys.exit(f"docs_pictures: no verdict in {run / 'report.md'}")
    head = report.splitlines()[2]  # the line that says how long the study took
    SNIPPETS.mkdir(parents=True, exist_ok=True)
    (SNIPPETS / "verdict.md").write_text(f"{head}\n\n{m.group(1).strip()}\n", encoding="utf-8")
    print(f"docs_pictures: wrote the study's figures and {SNIPPETS / 'verdict.md'}", flush=True)


def outputs(pages: list[Path]) -> None:
    import tempfile

    from tanklab import docblocks

    for page in pages or sorted((ROOT / "docs").rglob("*.md")):
        page = page.resolve()
        if "snippets" in page.parts:
            continue
        with tempfile.TemporaryDirectory(prefix="tanklab-docs-") as work:
            shown = {b.line: out for b, out in docblocks.run_page(page, ROOT, Path(work), BIN)
                     if b.output is not None}  # fmt: skip
        if shown and docblocks.refresh(page, shown):
            print(f"docs_pictures: refreshed {len(shown)} outputs in {page.relative_to(ROOT)}",
                  flush=True)  # fmt: skip


def site() -> None:
    from playwright.sync_api import sync_playwright

    built = OUT / "site"
    subprocess.run([str(BIN / "mkdocs"), "build", "--strict", "-q", "-d", str(built)], check=True,
                   cwd=ROOT, timeout=600)  # fmt: skip
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium(), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.goto((built / "index.html").as_uri())
            page.wait_for_timeout(1000)
            page.screenshot(path=str(OUT / "site-home.png"), full_page=False)
        finally:
            browser.close()
    print(f"docs_pictures: wrote {OUT / 'site-home.png'}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("steps", nargs="*", choices=["lab", "study", "outputs", "site"], default=[])
    ap.add_argument("--study", type=Path, help="a finished tanklab reproduce run to take")
    ap.add_argument("--page", type=Path, action="append", default=[],
                    help="outputs: only this page (repeatable; default every page)")  # fmt: skip
    args = ap.parse_args()
    t0 = time.monotonic()
    for step in args.steps or ["lab", "study", "outputs", "site"]:
        if step == "lab":
            lab()
        elif step == "study":
            study(args.study)
        elif step == "outputs":
            outputs(args.page)
        else:
            site()
    print(f"docs_pictures: done in {time.monotonic() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
