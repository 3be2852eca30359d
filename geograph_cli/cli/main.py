"""The ``geograph`` entry point.

Each subcommand lives in its own module under ``geograph_cli.cli.commands`` and exposes
``register(app)``; this module finds them, and turns user errors into one-line messages
with exit code 2 (usage) or 1 (data or run failure) instead of tracebacks.
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from collections.abc import Sequence
from typing import Any

import typer
from typer.exceptions import TyperException

from geograph_cli import __version__
from geograph_cli.cli import commands, console
from geograph_cli.cli.invocation import set_command_line
from geograph_cli.cli.options import GeoCommand, GeoGroup
from geograph_cli.errors import GeoGraphError
from geograph_cli.files import environment_error

# The order commands are listed in `geograph --help`: the order of the workflow.
WORKFLOW_ORDER = ("synth", "prepare", "group", "train", "map", "eval", "view", "triangulate",
                  "demo")



class _App(typer.Typer):
    """typer.Typer whose commands are GeoCommands (cli.options: -q/-v, honest help)."""

    def command(self, *args: Any, **kwargs: Any) -> Any:
        kwargs.setdefault("cls", GeoCommand)
        return super().command(*args, **kwargs)


app = _App(
    name="geograph",
    cls=GeoGroup,
    help=(
        "Map urban objects (trees, signs, poles) from street-level images with coarse poses.\n\n"
        "Example: geograph synth world/ --cameras 40 --seed 7"
    ),
    no_args_is_help=True,
    add_completion=True,
    pretty_exceptions_enable=False,
    rich_markup_mode="rich",
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"geograph {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version_callback, is_eager=True, help="Print the version."
    ),
) -> None:
    """GeoGraph command line."""


def _command_module_names() -> list[str]:
    names = [m.name for m in pkgutil.iter_modules(commands.__path__) if not m.name.startswith("_")]
    rank = {name: i for i, name in enumerate(WORKFLOW_ORDER)}
    return sorted(names, key=lambda n: (rank.get(n, len(rank)), n))


COMMANDS = _command_module_names()
for _name in COMMANDS:
    importlib.import_module(f"{commands.__name__}.{_name}").register(app)


def _command_path(argv: Sequence[str]) -> str:
    """'geograph CMD' for a known subcommand, else 'geograph' (for messages and hints)."""
    sub = next((a for a in argv if not a.startswith("-")), None)
    return f"geograph {sub}" if sub in COMMANDS else "geograph"


def run(argv: Sequence[str] | None = None) -> None:
    """Run the CLI and exit with its status; user errors become one line on stderr."""
    args = list(sys.argv[1:] if argv is None else argv)
    where = _command_path(args)
    console.set_verbosity(console.NORMAL)  # -q / -v hold for one command (tests run many)
    try:
        set_command_line(args)  # for the provenance a command records (map's meta)
        result = app(args=args, prog_name="geograph", standalone_mode=False)
    except TyperException as exc:
        # Typer's own parse errors (exit code 2) and typer.BadParameter from a command.
        hint = f" (see '{where} --help')" if exc.exit_code == 2 else ""
        # Typer words a refused Literal choice "Value error, 'x' is not one of ...".
        message = exc.format_message().replace("Value error, ", "")
        print(f"{where}: error: {message}{hint}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except typer.Abort:
        print(f"{where}: interrupted", file=sys.stderr)
        sys.exit(130)
    except GeoGraphError as exc:
        print(f"{where}: error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        print(f"{where}: interrupted", file=sys.stderr)
        sys.exit(130)
    except OSError as exc:
        # The disk full or a name too long where no writer turned it into a RunError:
        # still the machine's problem, not a bug (any other OSError keeps its traceback).
        line = environment_error(exc)
        if line is None:
            raise
        print(f"{where}: error: {line}", file=sys.stderr)
        sys.exit(1)
    sys.exit(result if isinstance(result, int) else 0)


if __name__ == "__main__":
    run()
