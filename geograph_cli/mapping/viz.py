"""``geograph map --viz``: one JPEG per scene, its views with boxes coloured by map object."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from geograph_cli.errors import DataError
from geograph_cli.mapping.associate import scene_detections
from geograph_cli.mapping.result import MapResult

Issue = Callable[[str], None]


def write_map_viz(result: MapResult, scenes: Sequence[Sequence[int]], names: Sequence[str],
                  out_dir: Path, issue: Issue | None = None,
                  max_pixels: int | None = None) -> int:
    """One JPEG per scene: its views with boxes coloured by map object id. Returns count."""
    from geograph_cli.data.images import read_image_rgb
    from geograph_cli.export.viz import draw_view, safe_name, scene_sheet, write_jpeg

    out_dir.mkdir(parents=True, exist_ok=True)
    per_scene = scene_detections(scenes, result.table.image)
    written = 0
    for members, name, dets in zip(scenes, names, per_scene, strict=True):
        views = []
        for i in members:
            if not result.ok_image[i]:
                continue
            try:
                rgb = read_image_rgb(result.images.paths[i], max_pixels)
            except DataError as exc:
                if issue:
                    issue(str(exc))
                continue
            mine = dets[result.table.image[dets] == i]
            views.append(draw_view(rgb, result.table.boxes_image[mine], result.labels[mine],
                                   result.images.ids[i]))
        if views:
            write_jpeg(out_dir / f"{safe_name(name)}.jpg", scene_sheet(views))
            written += 1
    return written
