"""``geograph view``: a map file -> one self-contained HTML page to open in a browser."""

from __future__ import annotations

from pathlib import Path

import typer

from geograph_cli.cli.console import info, warn
from geograph_cli.cli.validate import existing_path, output_file
from geograph_cli.errors import UsageError

PAGE_SUFFIXES = (".html", ".htm")


def view_command(
    map_file: Path = typer.Argument(..., metavar="MAP",
                                    help="Map written by geograph map (.gpkg, or .geojson, "
                                         ".fgb, .csv, .kml with its per-layer files)."),
    out: Path = typer.Option(None, "--out", "-o",
                             help="HTML page to write (default: MAP with .html)."),
    tiles: str = typer.Option(None, "--tiles",
                              help="Basemap: an XYZ tile URL template, zoom, x and y in "
                                   "braces, as in docs/view.md (default: none; the page then loads "
                                   "nothing from the network)."),
    attribution: str = typer.Option(None, "--attribution",
                                    help="Credit line of the basemap, shown as plain text "
                                         "(default: its host)."),
    thumbnails: int = typer.Option(3, "--thumbnails",
                                   help="Image crops per object, best detections first "
                                        "(0: none)."),
    images: Path = typer.Option(None, "--images",
                                help="Folder to look for photos the map's paths no longer "
                                     "reach: matched on the longest part of their recorded "
                                     "path (or image id) it holds; a name two photos share "
                                     "is refused."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing page."),
) -> None:
    """Write a map as one HTML page (Leaflet embedded): objects coloured by score, cameras,
    and on a click an object's rays and image crops. Opens without a server or internet."""
    existing_path("MAP", map_file)
    out = out if out is not None else map_file.with_suffix(".html")
    if out.suffix.lower() not in PAGE_SUFFIXES:
        raise UsageError(f"--out {out}: the page must end in .html (got "
                         f"{out.suffix or 'no suffix'})")
    if thumbnails < 0:
        raise UsageError(f"--thumbnails must not be negative (got {thumbnails})")
    if images is not None:
        existing_path("--images", images)
        if not images.is_dir():
            raise UsageError(f"--images {images} is not a folder")
    output_file(out, overwrite)

    from geograph_cli.export.html import check_tiles
    from geograph_cli.export.vector import check_suffix
    from geograph_cli.viewing.page import ViewOptions, view_map

    check_suffix(map_file, "MAP")
    check_tiles(tiles)
    # Messages name files and values from the map: info and warn show them as text.
    result = view_map(map_file, out, ViewOptions(tiles=tiles, attribution=attribution,
                                                 thumbnails=thumbnails, images=images),
                      warn)
    info(f"wrote {result.path}: {result.objects} objects, {result.cameras} cameras, "
         f"{result.rays} rays, {result.thumbnails} image crops")


def register(app: typer.Typer) -> None:
    app.command(
        "view", help=view_command.__doc__,
        epilog="Example: geograph view trees.gpkg -o trees.html --images photos/",
    )(view_command)
