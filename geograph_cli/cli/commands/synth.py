"""`geograph synth OUT`: write a synthetic city with full ground truth."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Literal

import typer

from geograph_cli.cli import validate
from geograph_cli.cli.console import info
from geograph_cli.cli.progress import count_bar
from geograph_cli.errors import UsageError
from geograph_cli.synth import KINDS, PANORAMA, SynthConfig, generate_city
from geograph_cli.synth.config import DEFAULT_SIZES

EPILOG = (
    "Example: geograph synth world/ --cameras 40 --seed 7\n\n"
    "Dashcam frames with traffic signs: geograph synth signs/ --kind dashcam --fov 90"
)


def parse_origin(text: str) -> tuple[float, float]:
    """'LAT,LON' in degrees -> (lat, lon); UsageError naming --origin otherwise."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        lat, lon = float(parts[0]), float(parts[1])
    except ValueError:
        raise UsageError(f"--origin must be LAT,LON in degrees (got {text!r})") from None
    if not (math.isfinite(lat) and math.isfinite(lon) and -90.0 <= lat <= 90.0
            and -180.0 <= lon <= 180.0):
        raise UsageError(f"--origin {text!r} is out of range (lat in [-90, 90], lon in "
                         "[-180, 180])")
    return lat, lon


def synth(
    out: Path = typer.Argument(..., metavar="OUT",
                               help="Output folder (must be absent or empty)."),
    kind: Literal[KINDS] = typer.Option(PANORAMA, "--kind",  # type: ignore[valid-type]
                             help="panorama (360°, class tree, VOC layout) or dashcam "
                                  "(class sign, COCO layout)."),
    cameras: int = typer.Option(40, "--cameras", help="Number of camera positions (images)."),
    width: int | None = typer.Option(None, "--width",
                                     help="Image width in pixels (default 1664 for panoramas, "
                                          "1280 for dashcam)."),
    height: int | None = typer.Option(None, "--height",
                                      help="Image height in pixels (default 832 for panoramas, "
                                           "720 for dashcam)."),
    fov: float = typer.Option(90.0, "--fov", help="Dashcam horizontal field of view, degrees."),
    seed: int = typer.Option(0, "--seed", help="Random seed: same seed, same bytes."),
    gps_noise: float = typer.Option(2.0, "--gps-noise",
                                    help="Sigma (m) of the noise on east and north of each "
                                         "written camera position."),
    heading_noise: float = typer.Option(2.0, "--heading-noise",
                                        help="Sigma (degrees) of the noise on written headings."),
    density: float = typer.Option(1.0, "--density", help="Trees per 10 m of curb (each side)."),
    sign_density: float = typer.Option(4.0, "--sign-density",
                                       help="Signs per 100 m of curb (each side; dashcam)."),
    distractors: float = typer.Option(0.1, "--distractors",
                                      help="Fraction of objects annotated without an instance "
                                           "id."),
    val_fraction: float = typer.Option(0.1, "--val-fraction", help="Fraction of scenes in val."),
    test_fraction: float = typer.Option(0.1, "--test-fraction",
                                        help="Fraction of scenes in test."),
    origin: str = typer.Option("34.1478,-118.1445", "--origin", metavar="LAT,LON",
                               help="LAT,LON of the city centre (default Pasadena)."),
    quality: int = typer.Option(92, "--quality", help="JPEG quality, 1-100."),
    max_range: float = typer.Option(70.0, "--max-range",
                                    help="Objects farther than this from a camera (metres) are "
                                         "not drawn in its view."),
    street_cameras: int = typer.Option(
        24, "--street-cameras",
        help="Cameras along each street (one drive); no two streets see a common object."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace a non-empty OUT."),
) -> None:
    """Write a synthetic city: images from true poses, annotations with noisy poses, truth."""
    validate.positive("--cameras", cameras)
    default_w, default_h = DEFAULT_SIZES[kind]
    width = default_w if width is None else width
    height = default_h if height is None else height
    validate.positive("--width", width)
    validate.positive("--height", height)
    if not 0.0 < fov < 180.0:
        raise UsageError(f"--fov must lie strictly between 0 and 180 degrees (got {fov})")
    validate.non_negative("--gps-noise", gps_noise)
    validate.non_negative("--heading-noise", heading_noise)
    validate.positive("--density", density)
    validate.positive("--sign-density", sign_density)
    validate.fraction("--distractors", distractors)
    validate.fraction("--val-fraction", val_fraction)
    validate.fraction("--test-fraction", test_fraction)
    if val_fraction + test_fraction > 1.0:
        raise UsageError(f"--val-fraction + --test-fraction must not exceed 1 "
                         f"(got {val_fraction + test_fraction:g})")
    if not 1 <= quality <= 100:
        raise UsageError(f"--quality must lie between 1 and 100 (got {quality})")
    validate.positive("--max-range", max_range)
    if street_cameras < SynthConfig.scene_size:
        raise UsageError(f"--street-cameras must be at least {SynthConfig.scene_size}, one "
                         f"scene (got {street_cameras})")
    lat_lon = parse_origin(origin)
    if not overwrite:
        validate.output_dir(out, overwrite=False)
    elif out.exists() and not out.is_dir():
        raise UsageError(f"{out} exists and is not a folder")
    config = SynthConfig(kind=kind, cameras=cameras, width=width, height=height, hfov_deg=fov,
                         seed=seed, gps_noise_m=gps_noise, heading_noise_deg=heading_noise,
                         tree_density=density, sign_density=sign_density,
                         distractor_fraction=distractors, val_fraction=val_fraction,
                         test_fraction=test_fraction, origin=lat_lon, jpeg_quality=quality,
                         max_range_m=max_range, cameras_per_street=street_cameras)
    with count_bar("synth", total=cameras, eta=True) as update:
        summary = generate_city(config, out, update, overwrite=overwrite)
    splits = ", ".join(f"{k} {v}" for k, v in summary.split_images.items())
    info(f"wrote {summary.out_dir}: {summary.images} images ({splits}), {summary.objects} "
         f"objects, {summary.annotations} annotations in {summary.seconds:.1f} s")


def register(app: typer.Typer) -> None:
    """Add `synth` to the geograph CLI."""
    app.command("synth", help="Write a synthetic city (images, annotations, ground truth).",
                epilog=EPILOG)(synth)
