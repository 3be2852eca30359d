"""What every command shares: the help-screen fixes, -q/-v, and the common options.

``GeoCommand`` / ``GeoGroup`` are the click command classes of every ``geograph`` command
(cli.main sets them): flags show no value placeholder (Typer writes ``<bool>``), the
usage line names a required argument ``SRC`` rather than ``{SRC}``, and every command
takes ``-q/--quiet`` and ``-v/--verbose``. ``DeviceOption`` / ``AmpOption`` are the options
several commands declare alike; the Literal types below are the fixed choices.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import typer
from typer.core import TyperCommand, TyperGroup

from geograph_cli.cli import console
from geograph_cli.errors import UsageError
from geograph_cli.runtime import DEVICE_CHOICES, check_device_name


def _flags_without_placeholder(params: list[Any]) -> list[Any]:
    """Flags take no value: blank their type column (Typer shows '<bool>')."""
    for param in params:
        if getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""
    return params


def _bare_usage(pieces: list[str]) -> list[str]:
    """'{SRC}' -> 'SRC' on the usage line (Typer marks required arguments with braces)."""
    return [p[1:-1] if p.startswith("{") and p.endswith("}") else p for p in pieces]


def _set_quiet(ctx: typer.Context, value: bool) -> None:
    if value:
        if console.verbosity() == console.VERBOSE:
            raise UsageError("-q/--quiet and -v/--verbose cannot be combined")
        console.set_verbosity(console.QUIET)


def _set_verbose(ctx: typer.Context, value: bool) -> None:
    if value:
        if console.verbosity() == console.QUIET:
            raise UsageError("-q/--quiet and -v/--verbose cannot be combined")
        console.set_verbosity(console.VERBOSE)


def _verbosity_params() -> list[Any]:
    """-q/--quiet and -v/--verbose as click parameters, built by Typer from a signature."""
    holder = typer.Typer(add_completion=False)

    @holder.command()
    def _params(
        quiet: bool = typer.Option(
            False, "--quiet", "-q", callback=_set_quiet, expose_value=False, is_eager=True,
            help="Only errors on stderr (the data on stdout stays)."),
        verbose: bool = typer.Option(
            False, "--verbose", "-v", callback=_set_verbose, expose_value=False,
            is_eager=True, help="More detail on stderr (e.g. per-stage timings)."),
    ) -> None:
        pass

    return list(typer.main.get_command(holder).params)


class GeoCommand(TyperCommand):
    """A geograph subcommand: -q/-v added, honest placeholders (see the module notes)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        taken = {opt for p in self.params for opt in getattr(p, "opts", [])}
        self.params.extend(p for p in _verbosity_params() if not set(p.opts) & taken)

    def get_params(self, ctx: Any) -> list[Any]:
        return _flags_without_placeholder(super().get_params(ctx))

    def collect_usage_pieces(self, ctx: Any) -> list[str]:
        return _bare_usage(super().collect_usage_pieces(ctx))


class GeoGroup(TyperGroup):
    """The ``geograph`` group: honest placeholders for its own options too."""

    def get_params(self, ctx: Any) -> list[Any]:
        return _flags_without_placeholder(super().get_params(ctx))


def _device_callback(value: str | None) -> str | None:
    """--device spelled as runtime.DEVICE_CHOICES says (lower-cased), else UsageError: one
    line, exit 2. Whether this machine has the device is asked when the command runs."""
    return None if value is None else check_device_name(value)


DeviceOption = Annotated[str, typer.Option(
    "--device", metavar=DEVICE_CHOICES, callback=_device_callback,
    help="Where the model runs: auto (CUDA when present, else the CPU), cpu, cuda, cuda:N "
         "(GPU N) or mps (Apple).")]
AmpOption = Annotated[bool, typer.Option(
    "--amp/--no-amp", help="Mixed precision on CUDA (bfloat16 where the GPU has it, else "
                           "float16); ignored, with a note, on other devices.")]


# Options with a fixed set of values, as Literal types: Typer shows them as 'a|b|c' and
# refuses any other value (a one-line error, exit 2). The values of the torch-side
# modules are spelled here so that --help loads no torch; tests/test_help.py checks that
# they equal the library's tuples.
Cluster = Literal["cannot_link", "cc"]                   # clustering.scene.CLUSTER_METHODS
Metadata = Literal["relative", "paper", "none"]          # model.metadata.METADATA_KINDS
EdgeHead = Literal["distance", "bilinear", "paper"]      # model.gnn.EDGE_HEADS
Association = Literal["windows", "scenes"]               # mapping.options.ASSOCIATIONS
ObjectScore = Literal["evidence", "detections"]          # mapping.options.OBJECT_SCORES
EdgeAggregate = Literal["mean", "max"]                   # mapping.windows.EDGE_AGGREGATIONS
EdgeSource = Literal["gnn", "geometry", "mean", "max"]   # mapping.associate.EDGE_SOURCES
Stage = Literal["all", "detector", "association"]  # training.tasks.TRAIN_STAGES
Backend = Literal["auto", "torch", "onnxruntime", "openvino"]  # model.backends.BACKENDS
Preset = Literal["cpu", "d0", "d1", "d2", "d3", "d4", "d5", "d6", "d7"]  # model.config.PRESETS
