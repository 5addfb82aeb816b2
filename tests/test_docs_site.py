"""The documentation site builds with ``mkdocs build --strict``: no broken link, no page left
out of the navigation, no API page that fails to render."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MKDOCS = Path(sys.executable).parent / "mkdocs"


def test_site_builds_strict(tmp_path: Path) -> None:
    t0 = time.monotonic()
    r = subprocess.run(
        [str(MKDOCS), "build", "--strict", "-d", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    print(f"mkdocs build --strict: {time.monotonic() - t0:.1f} s")
    site = tmp_path / "site"
    home = (site / "index.html").read_text(encoding="utf-8")
    assert "images/dashboard.png" in home
    for page in ("tutorials/virtual-lab", "tutorials/tune-hc900", "reference/cli",
                 "reference/config", "reference/registers", "reference/api",
                 "explanation/agent", "design-notes"):  # fmt: skip
        assert (site / page / "index.html").is_file(), page
    api = (site / "reference" / "api" / "index.html").read_text(encoding="utf-8")
    assert "RegisterMap" in api and "read_export" in api  # mkdocstrings rendered the modules
    lab = (site / "tutorials" / "virtual-lab" / "index.html").read_text(encoding="utf-8")
    assert "training IAE" in lab  # the snippet of the real run's output was included


def test_a_broken_link_fails_the_build(tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text("# x\n\n[gone](nowhere.md)\n", encoding="utf-8")
    (tmp_path / "mkdocs.yml").write_text("site_name: t\nstrict: true\n", encoding="utf-8")
    r = subprocess.run([str(MKDOCS), "build", "--strict"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300, env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})  # fmt: skip
    assert r.returncode != 0
    assert "nowhere.md" in r.stderr


def test_the_readmes_links_and_pictures_exist() -> None:
    import re

    text = (ROOT / "README.md").read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", text)
    local = [t for t in targets if not t.startswith(("http://", "https://"))]
    assert len(local) > 20
    missing = [t for t in local if not (ROOT / t).exists()]
    assert missing == [], missing
    assert len(text.splitlines()) <= 150
