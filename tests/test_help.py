"""Every help screen tells the truth: flags take no value, choices are listed and checked,
arguments are named as the README names them, and every command has -q/-v."""

from __future__ import annotations

from typing import get_args

import pytest
import typer

from geograph_cli.cli import options
from geograph_cli.cli.main import COMMANDS, app

# Options whose values are a fixed set: their type column must list the choices.
CHOICE_OPTIONS = {"--stage", "--preset", "--metadata", "--edge-head", "--cluster", "--format",
                  "--kind", "--association", "--edge-aggregate", "--object-score", "--edges"}
# Commands that write an output named by an option: they take -o for it.
OUT_COMMANDS = {"prepare", "train", "map", "triangulate", "demo"}


def _click_command(name: str):  # type: ignore[no-untyped-def]
    group = typer.main.get_command(app)
    return group, group.commands[name]  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", ["", *COMMANDS])
def test_help_screen_has_no_false_placeholders(cli, monkeypatch, name) -> None:
    monkeypatch.setenv("COLUMNS", "200")  # one line per option: nothing wraps mid-token
    res = cli(*([name] if name else []), "--help")
    assert res.code == 0, res.stderr
    text = res.stdout
    assert "Usage: geograph" in text
    assert "<bool>" not in text, text
    assert "{" not in text and "}" not in text, text
    assert "<list" not in text, text
    if name:
        assert "--quiet" in text and "-q" in text and "--verbose" in text, text


@pytest.mark.parametrize("name", COMMANDS)
def test_choice_options_list_their_values(name) -> None:
    _, command = _click_command(name)
    ctx = typer.Context(command, info_name=name)
    for param in command.get_params(ctx):
        opts = set(getattr(param, "opts", []))
        if opts & CHOICE_OPTIONS:
            shown = param.display_type_rich(ctx)
            assert shown and "|" in shown and "<str>" not in shown, (name, param.opts, shown)
        if "--device" in opts:
            assert param.metavar == "auto|cpu|cuda|cuda:N|mps"


@pytest.mark.parametrize("name", sorted(OUT_COMMANDS))
def test_commands_that_write_take_dash_o(name) -> None:
    _, command = _click_command(name)
    outs = [p for p in command.params if "--out" in getattr(p, "opts", [])]
    assert outs and "-o" in outs[0].opts, name


def test_the_cli_spelling_of_library_choices_matches_the_library() -> None:
    from geograph_cli.clustering.scene import CLUSTER_METHODS
    from geograph_cli.mapping.associate import EDGE_SOURCES
    from geograph_cli.mapping.options import ASSOCIATIONS, OBJECT_SCORES
    from geograph_cli.mapping.windows import EDGE_AGGREGATIONS
    from geograph_cli.model.backends import BACKENDS
    from geograph_cli.model.config import PRESETS
    from geograph_cli.model.gnn import EDGE_HEADS
    from geograph_cli.model.metadata import METADATA_KINDS

    pairs = [(options.Cluster, CLUSTER_METHODS), (options.EdgeSource, EDGE_SOURCES),
             (options.Association, ASSOCIATIONS), (options.ObjectScore, OBJECT_SCORES),
             (options.EdgeAggregate, EDGE_AGGREGATIONS), (options.EdgeHead, EDGE_HEADS),
             (options.Metadata, METADATA_KINDS), (options.Preset, PRESETS),
             (options.Backend, BACKENDS)]
    for literal, values in pairs:
        assert set(get_args(literal)) == set(values), (literal, values)
    # The default of each comes first where the library says so.
    assert get_args(options.Cluster)[0] == CLUSTER_METHODS[0]


@pytest.mark.parametrize(
    ("args", "message"),
    [(["map", "x", "--cluster", "kmeans"], "--cluster"),
     (["map", "x", "--device", "tpu"], "--device 'tpu'"),
     (["map", "x", "--device", "cuda:one"], "cuda:N"),
     (["train", "--data", "x", "--stage", "gnn"], "--stage"),
     (["prepare", "x", "-o", "y", "--format", "voc"], "--format"),
     (["synth", "x", "--kind", "drone"], "--kind"),
     (["eval", "--data", "x", "--device", "gpu"], "--device"),
     (["group", "x", "-q", "-v"], "-q/--quiet and -v/--verbose")],
)
def test_refused_choices_are_one_line_exit_2(cli, args, message) -> None:
    res = cli(*args)
    assert res.code == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], res.stderr
    assert "Value error" not in lines[0]


def test_completion_is_offered(cli, monkeypatch) -> None:
    monkeypatch.setenv("COLUMNS", "200")
    res = cli("--help")
    assert "--install-completion" in res.stdout and "--show-completion" in res.stdout


def test_help_loads_no_torch() -> None:
    """--help answers at once: no command module imports torch at import time (a fresh
    interpreter, since this one has torch loaded already)."""
    import subprocess
    import sys

    code = ("import sys\nfrom geograph_cli.cli.main import run\n"
            "try:\n    run(['map', '--help'])\nexcept SystemExit:\n    pass\n"
            "print('torch' in sys.modules, file=sys.stderr)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=False)
    assert res.stderr.strip().splitlines()[-1] == "False", res.stderr
