"""``geograph demo``: a fresh synthetic city mapped and scored with the reference model
(or, with --train, synth -> prepare -> group -> train -> map -> eval)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table

from geograph_cli.cli.console import info, warn
from geograph_cli.cli.figures import haversine_plots, model_plots
from geograph_cli.cli.tables import comparison_table, map_table, methods_table, print_table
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
    train: bool = typer.Option(False, "--train",
                               help="Train a model from scratch on the city (about 9 minutes) "
                                    "instead of using the reference model."),
    model: Path = typer.Option(None, "--model",
                               help="Map with this run folder or .pt instead of the reference "
                                    "model (its input must suit 1024x512 panoramas)."),
    minutes: float = typer.Option(None, "--minutes",
                                  help="--train: training wall time in minutes (default 7; the "
                                       "other stages add about 2 minutes on 2 CPU cores)."),
    cameras: int = typer.Option(None, "--cameras",
                                help="Panoramas in the city (default 40; 64 with --train)."),
    image_size: str = typer.Option(None, "--image-size", metavar="WIDTHxHEIGHT",
                                   help="--train: panorama and model input WIDTHxHEIGHT, "
                                        "multiples of 128 (default: 512x256 panoramas, 256x128 "
                                        "model input)."),
    max_steps: int = typer.Option(None, "--max-steps",
                                  help="--train: also stop after this many steps."),
    seed: int = typer.Option(7, "--seed",
                             help="City (and training) seed; the reference model learnt on "
                                  "seed 13's city."),
    tiny: bool = typer.Option(False, "--tiny", help="--train: a tiny model (smoke tests)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty --out."),
) -> None:
    """The whole job on a fresh synthetic city, on the CPU: mapped with the packaged reference
    model and scored against the truth beside the geometry-only baseline (under 2 minutes),
    or, with --train, trained from scratch first."""
    from dataclasses import replace

    from geograph_cli.demo.run import (
        REFERENCE_CITY,
        DemoConfig,
        demo_payload,
        run_demo,
        run_demo_with_model,
    )
    from geograph_cli.model.reference import REFERENCE_MODEL

    if not train:
        given = [name for name, value in (("--minutes", minutes), ("--image-size", image_size),
                                          ("--max-steps", max_steps)) if value is not None]
        if tiny:
            given.append("--tiny")
        if given:
            raise UsageError(f"{', '.join(given)} only apply with --train")
    elif model is not None:
        raise UsageError("--model and --train cannot be combined (--train makes its own model)")
    cfg = DemoConfig(seed=seed) if train else DemoConfig(seed=seed, **REFERENCE_CITY)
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
    if not train:
        model = model if model is not None else REFERENCE_MODEL
        if not model.exists():
            raise UsageError(f"--model: {model} does not exist"
                             if model != REFERENCE_MODEL else
                             f"the reference model {model} is missing from this install: "
                             "reinstall geograph, or run geograph demo --train")
    output_dir(out, overwrite, inputs=(model,) if model is not None else ())

    result = run_demo(out, cfg, info) if train else run_demo_with_model(out, cfg, model, info)
    plots = out / "plots"
    written = haversine_plots(result.map_eval, plots) if result.map_eval else []
    written += model_plots({"ours": result.model_eval, "geometry": result.model_eval}, plots)
    payload = demo_payload(result, cfg)
    write_json(out / "eval.json", payload)
    paths = dict(result.paths)
    paths["eval.json"] = out / "eval.json"
    for p in written:
        paths[f"plot {p.stem}"] = p
    where = "the demo city's test split" if train else "the whole demo city"
    print_table(methods_table(result.summaries, None,
                              f"GeoGraph on {where} ({result.model_eval.n_scenes} scenes)"))
    if result.map_eval is not None:
        print_table(map_table(result.map_eval, f"map {result.paths['map'].name} vs the truth"))
    if len(result.map_evals) > 1:
        print_table(comparison_table(result.summaries, result.map_evals,
                                     f"GeoGraph vs geometry only on a city the model never "
                                     f"saw (seed {cfg.seed})"))
    print_table(artefacts_table(paths, result.seconds))
    ours = result.summaries["ours"]
    if train and isinstance(ours, dict) and not ours["geo_matched"] > 0:
        warn(f"after {result.train['steps']} training steps the model keeps no detection "
             "above the score threshold yet: give it more time (--minutes)")


def register(app: typer.Typer) -> None:
    app.command(
        "demo", help=demo.__doc__,
        epilog="Example: geograph demo --out demo/   (train from scratch: geograph demo --train "
               "--minutes 7)",
    )(demo)
