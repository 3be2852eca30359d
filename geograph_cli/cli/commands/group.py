"""``geograph group``: scenes of nearby cameras for a prepared dataset."""

from __future__ import annotations

import statistics
from collections import Counter
from pathlib import Path

import typer
from rich.table import Table

from geograph_cli.cli.console import info, stdout
from geograph_cli.cli.validate import existing_path, positive
from geograph_cli.data.grouping import group_cameras
from geograph_cli.data.index import PreparedDataset
from geograph_cli.data.records import SceneRecord
from geograph_cli.errors import UsageError


def scene_table(added: list[SceneRecord], total: int) -> Table:
    """Scene-size statistics of the scenes just made."""
    sizes = [len(s.image_ids) for s in added]
    table = Table(title="grouped scenes")
    table.add_column("item")
    table.add_column("value", justify="right")
    table.add_row("scenes added", str(len(added)))
    table.add_row("scenes in the index", str(total))
    if sizes:
        table.add_row("images per scene (min / median / max)",
                      f"{min(sizes)} / {statistics.median(sizes):g} / {max(sizes)}")
    for size, count in sorted(Counter(sizes).items()):
        table.add_row(f"scenes of {size} image(s)", str(count))
    return table


def group(
    data: Path = typer.Argument(..., metavar="DATA",
                                help="Prepared folder (written by geograph prepare)."),
    radius: float = typer.Option(30.0, "--radius", help="Neighbour radius in metres."),
    views: int = typer.Option(4, "--views", help="Images per scene, seed included."),
    max_heading_diff: float = typer.Option(
        60.0, "--max-heading-diff",
        help="Two perspective cameras share a scene only if their headings differ this little "
             "(degrees)."),
    all_images: bool = typer.Option(False, "--all",
                                    help="Regroup every image, not only those in no scene."),
) -> None:
    """Make scenes: each image with its nearest neighbours within the radius (same split)."""
    existing_path("DATA", data)
    positive("--radius", radius)
    positive("--views", views)
    if not 0.0 <= max_heading_diff <= 180.0:
        raise UsageError(f"--max-heading-diff must lie between 0 and 180 (got {max_heading_diff})")
    dataset = PreparedDataset.open(data)
    in_scene = {i for s in dataset.scenes for i in s.image_ids}
    cameras = list(dataset.cameras.values())
    seeds = None if all_images else [c.image_id for c in cameras if c.image_id not in in_scene]
    if seeds == []:
        info("every image is already in a scene (use --all to regroup all of them)")
    scenes = []
    if seeds != []:
        scenes = group_cameras(cameras, radius_m=radius, views=views,
                               max_heading_diff_deg=max_heading_diff, seeds=seeds)
    kept_group = [] if all_images else [s for s in dataset.scenes if s.source == "group"]
    # A grouped scene identical to a scene the dataset already has adds nothing.
    existing = {frozenset(s.image_ids) for s in dataset.scenes if s.source != "group"}
    existing |= {frozenset(s.image_ids) for s in kept_group}
    added = [s for s in scenes if frozenset(s.image_ids) not in existing]
    dataset.replace_scenes(kept_group + added, source="group")
    info(f"wrote {len(added)} scene(s) to {dataset.index_path}")
    stdout.print(scene_table(added, len(dataset.scenes)))


def register(app: typer.Typer) -> None:
    app.command(
        "group", help=group.__doc__,
        epilog="Example: geograph group data/ --radius 30 --views 4",
    )(group)
