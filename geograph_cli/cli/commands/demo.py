"""``geograph demo``: synth -> prepare -> group -> train -> map -> eval on a small city."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from geograph_cli.cli.console import info, warn
from geograph_cli.cli.figures import haversine_plots, model_plots
from geograph_cli.cli.tables import map_table, methods_table, print_table
from geograph_cli.cli.validate import output_dir, parse_size, positive
from geograph_cli.errors import UsageError
from geograph_cli.export.jsonfile import write_json

TINY_MODEL = {"fpn_channels": 16, "fpn_cells": 1, "head_repeats": 1, "gnn_hidden": 16}


def artefacts_table(paths: dict[str, Path], seconds: dict[str, float]) -> Table:
    """Where every artefact was written, and the time of each stage."""
    table = Table(title="geograph demo: artefacts")
    table.add_column("artefact")
    table.add_column("path")
    for name, path in paths.items():
        table.add_row(name, str(path))
    table.add_row("time per stage", ", ".join(f"{k} {v:.0f} s" for k, v in seconds.items()))
    return table


def demo(
    out: Path = typer.Option(Path("geograph-demo"), "--out", "-o",
                             help="Folder for every artefact."),
    minutes: float = typer.Option(None, "--minutes",
                                  help="Training wall time in minutes (default 7; the "
                                       "other stages add about 2 minutes on 2 CPU cores)."),
    cameras: int = typer.Option(None, "--cameras", help="Panoramas in the city (default 64)."),
    image_size: str = typer.Option(None, "--image-size", metavar="WIDTHxHEIGHT",
                                   help="Panorama and model input WIDTHxHEIGHT, multiples of "
                                        "128 (default: 512x256 panoramas, 256x128 model "
                                        "input)."),
    max_steps: int = typer.Option(None, "--max-steps", help="Also stop after this many steps."),
    seed: int = typer.Option(7, "--seed", help="City and training seed."),
    tiny: bool = typer.Option(False, "--tiny", help="A tiny model (smoke tests)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out."),
) -> None:
    """The whole job on an embedded synthetic city, on the CPU, in a few minutes."""
    from dataclasses import replace

    from geograph_cli.demo.run import DemoConfig, demo_payload, run_demo

    cfg = DemoConfig(seed=seed)
    if minutes is not None:
        positive("--minutes", minutes)
        cfg = replace(cfg, minutes=minutes)
    if cameras is not None:
        if cameras < 8:
            raise UsageError(f"--cameras must be at least 8 for train, val and test scenes "
                             f"(got {cameras})")
        cfg = replace(cfg, cameras=cameras)
    if image_size is not None:
        h, w = parse_size(image_size)
        cfg = replace(cfg, width=w, height=h, image_size=(w, h))
    if max_steps is not None:
        positive("--max-steps", max_steps)
        cfg = replace(cfg, max_steps=max_steps)
    if tiny:
        cfg = replace(cfg, **TINY_MODEL)
    output_dir(out, overwrite)

    result = run_demo(out, cfg, info)
    plots = out / "plots"
    written = haversine_plots(result.map_eval, plots) if result.map_eval else []
    written += model_plots({"ours": result.model_eval, "geometry": result.model_eval}, plots)
    payload = demo_payload(result, cfg)
    write_json(out / "eval.json", payload)
    paths = dict(result.paths)
    paths["eval.json"] = out / "eval.json"
    for p in written:
        paths[f"plot {p.stem}"] = p
    print_table(methods_table(result.summaries, None,
                              f"GeoGraph on the demo city's test split "
                              f"({result.model_eval.n_scenes} scenes)"))
    if result.map_eval is not None:
        print_table(map_table(result.map_eval, f"map {result.paths['map'].name} vs the truth"))
    print_table(artefacts_table(paths, result.seconds))
    ours = result.summaries["ours"]
    if isinstance(ours, dict) and not ours["geo_matched"] > 0:
        warn(f"after {result.train['steps']} training steps the model keeps no detection "
             "above the score threshold yet: give it more time (--minutes)")


def register(app: typer.Typer) -> None:
    app.command(
        "demo", help=demo.__doc__,
        epilog="Example: geograph demo --out demo/ --minutes 7",
    )(demo)
