"""Every registered subcommand imports, builds its parser and has a run function (pip's test)."""

from __future__ import annotations

import importlib

import pytest

from cmda import cli
from cmda.commands import COMMANDS


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_command_module_has_the_interface(name):
    mod = importlib.import_module(COMMANDS[name].module)
    assert callable(mod.add_arguments) and callable(mod.run)
    parser, got = cli.command_parser(name)
    assert got is mod and parser.prog == f"cmda {name}"


def test_unknown_command_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["no-such-command"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_a_cli_error_is_one_line_and_exit_code_2(capsys, tmp_path):
    rc = cli.main(["check", str(tmp_path / "missing.yaml")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("cmda: missing.yaml: ")
