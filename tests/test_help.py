"""The flags every command shares say the same thing in each command's --help."""

from __future__ import annotations

import argparse
import re

import pytest

from hmi_client import cli as hmi_cli
from plc_emulator import cli as plc_cli
from rl_agent import cli as agent_cli
from tanklab import cli as tanklab_cli


def sub(p: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a.choices[name]  # type: ignore[no-any-return]
    raise KeyError(name)


COMMANDS = {
    "plc-emulator serve": sub(plc_cli.parser(), "serve"),
    "hmi-client read": sub(hmi_cli.parser(), "read"),
    "rl-agent train": sub(agent_cli.parser(), "train"),
    "tanklab lab": sub(tanklab_cli.parser(), "lab"),
    "tanklab reproduce": sub(tanklab_cli.parser(), "reproduce"),
    "tanklab sweep": sub(tanklab_cli.parser(), "sweep"),
}


def helps(flag: str) -> dict[str, str]:
    """The help of ``flag`` in each command that has it (the top parser's too: hmi-client)."""
    out = {}
    for name, p in COMMANDS.items():
        parents = [p] if not name.startswith("hmi-client") else [p, hmi_cli.parser()]
        for q in parents:
            for a in q._actions:
                if flag in a.option_strings and a.help not in (None, argparse.SUPPRESS):
                    out[name] = str(a.help) % {}
    return out


def without_default(text: str) -> str:
    return re.sub(r" \(default [^)]*\)", "", text)


def test_every_command_reads_its_config_sections_in_the_same_words() -> None:
    h = helps("--config")
    assert set(h) == set(COMMANDS)
    for name, text in h.items():
        assert re.match(
            r"lab\.toml; its \[\w+\]( and \[\w+\])* sections? \(env TANKLAB_\w+_\*(, TANKLAB_\w+_\*)*"
            r" overrides it\)", text), (name, text)  # fmt: skip


@pytest.mark.parametrize("flag", ["--speed", "--float-format", "--noise-cm", "--port", "--host"])
def test_a_shared_flag_says_the_same_in_each_command(flag: str) -> None:
    h = helps(flag)
    assert len(h) >= 2, h
    if flag in ("--port", "--host"):  # the server listens, the clients connect: two wordings
        h = {k: v for k, v in h.items() if not k.startswith("plc-emulator")}
    assert len({without_default(v) for v in h.values()}) == 1, h


def test_every_flag_with_a_default_states_it() -> None:
    for name, p in COMMANDS.items():
        for a in p._actions:
            if a.option_strings and a.help and a.default not in (None, False, argparse.SUPPRESS):
                assert "default" in str(a.help), (name, a.option_strings)
