"""The manual's generated reference pages: the CLI from its parsers, the configuration from its
pydantic models, the register map from the map in code.

``python -m tanklab.manual docs/reference`` (``make docs``) writes them; ``--check`` says which
are stale and exits 1, and the tests fail on a stale page the same way. A flag, a field or a tag
added in code is on its page after ``make docs``, never by hand.
"""

from __future__ import annotations

import argparse
import os
import sys
import types
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import annotated_types
from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from hc900 import builtin_map
from hc900.docs import render_markdown
from hmi_client import cli as hmi_cli
from hmi_client.config import DashboardConfig, PlcConnection
from plc_emulator import cli as plc_cli
from plc_emulator.config import EmulatorConfig
from rl_agent import cli as agent_cli
from rl_agent.config import AgentConfig
from tanklab import cli as tanklab_cli
from tanklab.lab import LabConfig
from tanklab.study import StudyConfig
from tanklab.sweep import SweepConfig

__all__ = ["CLIS", "SECTIONS", "check", "cli_page", "config_page", "pages", "write"]

# the four commands, as their entry points build them
CLIS: dict[str, Callable[[], argparse.ArgumentParser]] = {
    "plc-emulator": plc_cli.parser,
    "hmi-client": hmi_cli.parser,
    "rl-agent": agent_cli.parser,
    "tanklab": tanklab_cli.parser,
}


@dataclass(frozen=True)
class Section:
    name: str
    model: type[BaseModel]
    what: str


# every section of lab.toml, in the order the lab's parts start
SECTIONS = (
    Section("plc", EmulatorConfig, "The soft-PLC: its Modbus/TCP server, scan, loops and tank "
            "(`plc-emulator serve`; `tanklab lab` starts one)."),
    Section("hmi", PlcConnection, "Where the PLC is and how to talk to it: every `hmi-client` "
            "command, and `rl-agent`'s connection."),
    Section("dashboard", DashboardConfig, "The web HMI (`hmi-client dashboard`)."),
    Section("agent", AgentConfig, "The TD3 agent and its safety limits (`rl-agent train`)."),
    Section("lab", LabConfig, "The whole virtual lab in one command (`tanklab lab`, `make lab`)."),
    Section("reproduce", StudyConfig, "The paper's study (`tanklab reproduce`)."),
    Section("sweep", SweepConfig, "A grid of training runs, locally or on Ray (`tanklab sweep`)."),
)

WIDTH = "100"  # argparse wraps usage lines at $COLUMNS: fixed, so the page does not depend on it


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _subparsers(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def _summaries(p: argparse.ArgumentParser) -> dict[str, str]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return {c.dest: str(c.help or "") for c in a._choices_actions}
    return {}


def _commands(
    name: str, p: argparse.ArgumentParser, summary: str = ""
) -> Iterator[tuple[str, argparse.ArgumentParser, str]]:
    yield name, p, summary
    summaries = _summaries(p)
    for sub, q in _subparsers(p).items():
        yield from _commands(f"{name} {sub}", q, summaries.get(sub, ""))


def _option(a: argparse.Action, fmt: argparse.HelpFormatter) -> tuple[str, str]:
    if a.option_strings:
        names = ", ".join(f"`{o}`" for o in a.option_strings)
        if a.nargs != 0:
            metavar = fmt._format_args(a, a.dest.upper())  # the usage line's spelling
            names = names[:-1] + f" {metavar}`"
    else:
        names = f"`{fmt._metavar_formatter(a, a.dest)(1)[0]}`"
    text = fmt._expand_help(a) if a.help else ""
    return names, _cell(text)


def cli_page() -> str:
    """docs/reference/cli.md: every command and sub-command, its usage and its options."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        out = [
            "# Command line",
            "",
            "Generated from the parsers (`make docs`; a test fails when this page is stale). "
            "Every command also answers `--help` with the same text.",
            "",
        ]
        for prog, build in CLIS.items():
            for name, p, summary in _commands(prog, build()):
                if _subparsers(p) and name != prog:
                    continue  # a group (tanklab dataset): its commands follow
                if name == prog and _subparsers(p):
                    out += [f"## {name}", "", _cell(p.description or summary), ""]
                    subs = _summaries(p)
                    out += ["| command | what it does |", "|---|---|"]
                    for sub, q in _subparsers(p).items():
                        for full, leaf, s in _commands(f"{name} {sub}", q, subs.get(sub, "")):
                            if not _subparsers(leaf):
                                anchor = full.replace(" ", "-")
                                out.append(f"| [`{full}`](#{anchor}) | {_cell(s)} |")
                    out.append("")
                    continue
                fmt = p._get_formatter()
                out += [f"### {name}", ""]
                if summary or p.description:
                    out += [_cell(p.description or summary), ""]
                usage = p.format_usage().removeprefix("usage: ").rstrip()
                out += ["```text", usage, "```", ""]
                rows = [_option(a, fmt) for a in p._actions if a.help != argparse.SUPPRESS]
                rows = [r for r in rows if r[0] != "`-h`, `--help`"]
                if rows:
                    out += ["| option | meaning |", "|---|---|"]
                    out += [f"| {n} | {t} |" for n, t in rows]
                    out.append("")
        return "\n".join(out)
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old


def _type(annotation: Any) -> str:
    """A field's type as a reader writes it in TOML."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        parts = [_type(a) for a in args if a is not type(None)]
        text = " or ".join(parts)
        return f"{text} (optional)" if type(None) in args else text
    if origin is typing.Literal:
        return " \\| ".join(f'"{a}"' if isinstance(a, str) else str(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"list of {_type(args[0])}"
        return "[" + ", ".join(_type(a) for a in args) + "]"
    if origin is typing.Annotated:
        return _type(args[0])
    if isinstance(annotation, type) and issubclass(annotation, Enum):
        return " \\| ".join(f'"{m.value}"' for m in annotation)
    if annotation is Path:
        return "path"
    if isinstance(annotation, type):
        return {"str": "string", "int": "integer", "bool": "boolean"}.get(
            annotation.__name__, annotation.__name__
        )
    return str(annotation).replace("typing.", "")


def _range(info: FieldInfo) -> str:
    lo = hi = ""
    for m in info.metadata:
        if isinstance(m, annotated_types.Gt):
            lo = f"> {m.gt}"
        elif isinstance(m, annotated_types.Ge):
            lo = f"≥ {m.ge}"
        elif isinstance(m, annotated_types.Lt):
            hi = f"< {m.lt}"
        elif isinstance(m, annotated_types.Le):
            hi = f"≤ {m.le}"
    return ", ".join(x for x in (lo, hi) if x)


def _value(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, Enum):
        return f'"{v.value}"'
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, str | Path):
        return f'"{v}"'
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    return str(v)


def _fields(
    model: type[BaseModel], default: BaseModel | None, path: str, env: str
) -> Iterator[tuple[str, str, str, str, str, str]]:
    """(field, type, default, range, description, env var) of every leaf field, nested models
    dotted (``level.kp``, env ``TANKLAB_PLC_LEVEL__KP``)."""
    for name, info in model.model_fields.items():
        if default is not None:
            value = getattr(default, name)
        elif info.default is not PydanticUndefined:
            value = info.default
        elif info.default_factory is not None:
            value = info.default_factory()  # type: ignore[call-arg]
        else:
            value = PydanticUndefined
        ann = info.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            yield from _fields(
                ann,
                value if isinstance(value, BaseModel) else None,
                f"{path}{name}.",
                f"{env}{name.upper()}__",
            )
            continue
        shown = "required" if value is PydanticUndefined else _value(value)
        yield (
            f"{path}{name}",
            _type(ann),
            shown,
            _range(info),
            _cell(info.description or ""),
            f"{env}{name.upper()}",
        )


def config_page() -> str:
    """docs/reference/config.md: every field of every lab.toml section."""
    out = [
        "# Configuration",
        "",
        "Generated from the pydantic models (`make docs`; a test fails when this page is stale).",
        "",
        "Every part reads one section of the same `lab.toml` (`--config lab.toml`). A value comes",
        "from, last one winning: the default below, the file's section, the environment variable,",
        "the command's flag. A nested field is a sub-table in the file (`[plc.level]`, `kp = 2`)",
        "and takes `__` in its variable (`TANKLAB_PLC_LEVEL__KP=2`). A value outside its range,",
        "or a field the section does not have, is refused with the field named, for example",
        "`plc.scan_ms: Input should be greater than 0`.",
        "",
    ]
    for s in SECTIONS:
        out += [f"## [{s.name}]", "", s.what, ""]
        out += ["| field | type | default | range | description | environment |"]
        out += ["|---|---|---|---|---|---|"]
        prefix = f"TANKLAB_{s.name.upper()}_"
        for field, typ, default, rng, desc, env in _fields(s.model, None, "", prefix):
            out.append(f"| `{field}` | {typ} | `{default}` | {rng} | {desc} | `{env}` |")
        out.append("")
    return "\n".join(out)


def pages() -> dict[str, str]:
    """Every generated page, by its file name under docs/reference/."""
    return {
        "cli.md": cli_page(),
        "config.md": config_page(),
        "registers.md": render_markdown(builtin_map()),
    }


def write(directory: Path) -> list[Path]:
    """Write the pages; the ones whose text changed."""
    directory.mkdir(parents=True, exist_ok=True)
    changed = []
    for name, text in pages().items():
        path = directory / name
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")
            changed.append(path)
    return changed


def check(directory: Path) -> list[Path]:
    """The pages under ``directory`` that differ from what the code generates now."""
    return [
        directory / name
        for name, text in pages().items()
        if not (directory / name).exists()
        or (directory / name).read_text(encoding="utf-8") != text
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tanklab.manual", description=__doc__)
    ap.add_argument("directory", type=Path, help="where the pages go (docs/reference)")
    ap.add_argument("--check", action="store_true", help="list stale pages, exit 1 if any")
    args = ap.parse_args(argv)
    if args.check:
        stale = check(args.directory)
        for path in stale:
            print(f"stale: {path} (run `make docs`)", file=sys.stderr)
        return 1 if stale else 0
    for path in write(args.directory):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
