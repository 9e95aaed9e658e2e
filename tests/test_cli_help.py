"""Every command and subcommand answers --help: exit 0, text on stdout, no format debris."""

from __future__ import annotations

import argparse

import pytest

from emacap.cli.main import build_parser, main


def _commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = [prefix]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out += _commands(sub, (*prefix, name))
    return out


COMMANDS = _commands(build_parser())


def test_the_known_commands_are_there() -> None:
    names = {c[0] for c in COMMANDS if c}
    assert {"simulate", "info", "convert", "capture", "headcorrect", "qa", "plot", "sync"} <= names


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "emacap")
def test_help(command: tuple[str, ...], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main([*command, "--help"])
    assert e.value.code == 0
    out, err = capsys.readouterr()
    assert out.startswith("usage: emacap") and not err
    # a help string that escaped a % once too often, or a placeholder argparse left unfilled
    assert "%%" not in out and "%(" not in out


def test_building_the_command_line_imports_no_scipy() -> None:
    """``emacap --help`` and every command's start-up stay fast: registering the
    subcommands must not import scipy (it cost 1.4 s through one choices list)."""
    import subprocess
    import sys

    code = ("import sys; import emacap.cli.main as m; m.build_parser(); "
            "print(sorted(n for n in sys.modules if n.split('.')[0] == 'scipy'))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
