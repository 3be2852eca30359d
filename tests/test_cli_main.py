"""The entry point: version, help with examples, one-line errors with the right exit codes."""

from __future__ import annotations

import pytest

from geograph_cli import __version__
from geograph_cli.cli.main import COMMANDS


def test_version(cli) -> None:
    res = cli("--version")
    assert res.code == 0 and res.stdout.strip() == f"geograph {__version__}"


def test_every_command_has_help_with_an_example(cli) -> None:
    assert set(COMMANDS) >= {"synth", "prepare", "group", "train", "triangulate"}
    for name in COMMANDS:
        res = cli(name, "--help")
        assert res.code == 0, name
        assert "Example" in res.stdout, name


def test_unknown_command_is_a_usage_error(cli) -> None:
    res = cli("bogus")
    assert res.code == 2
    assert res.stderr.strip().splitlines() == [
        "geograph: error: No such command 'bogus'. (see 'geograph --help')"]


@pytest.mark.parametrize("args", [["synth"], ["synth", "out", "--cameras", "many"]])
def test_parse_errors_are_one_line(cli, args) -> None:
    res = cli(*args)
    assert res.code == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("geograph synth: error:")
