"""Contact sheets for labelling and checking boxes on real photos.

    python tools/label_sheet.py grid  IMG [IMG ...] -o sheet.png
    python tools/label_sheet.py boxes IMG [IMG ...] --labels part.csv \
        --root datasets/real/images -o sheet.png

``grid`` lays up to four images out two by two, each at its own pixel scale, with a grid line
every 50 px labelled in image pixels, so a box can be read off in the image's coordinates.
``boxes`` draws the boxes of a label CSV (header ``image,class,xmin,ymin,xmax,ymax,difficult``;
``image`` relative to ``--root``; pixels of the original image) on the same layout, each box
with its row number, dashed where ``difficult`` is 1, so a labeller can check every box by eye.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from PIL import Image, ImageDraw

COLOURS = {"tree": (40, 220, 40), "sign": (255, 60, 60), "pole": (60, 160, 255)}
GRID_PX = 50
MAX_SIDE_PX = 640  # larger photos are shown scaled down; the grid labels stay in image pixels


def _tile(path: Path) -> tuple[Image.Image, float]:
    image = Image.open(path).convert("RGB")
    scale = min(1.0, MAX_SIDE_PX / max(image.size))
    if scale < 1.0:
        image = image.resize((round(image.width * scale), round(image.height * scale)))
    return image, scale


def _grid(draw: ImageDraw.ImageDraw, ox: int, oy: int, size: tuple[int, int], scale: float) -> None:
    step = GRID_PX if scale == 1.0 else max(GRID_PX, round(GRID_PX / scale / 50) * 50)
    for v in range(0, round(size[0] / scale) + 1, step):
        x = ox + round(v * scale)
        draw.line([(x, oy), (x, oy + size[1])], fill=(255, 255, 0), width=1)
        draw.text((x + 2, oy + 2), str(v), fill=(255, 255, 0))
    for v in range(0, round(size[1] / scale) + 1, step):
        y = oy + round(v * scale)
        draw.line([(ox, y), (ox + size[0], y)], fill=(0, 255, 255), width=1)
        draw.text((ox + 2, y + 2), str(v), fill=(0, 255, 255))


def _read_labels(path: Path) -> list[dict[str, str]]:
    with path.open(newline="", encoding="utf-8") as handle:
        return list(csv.DictReader(handle))


def sheet(images: list[Path], labels: list[dict[str, str]] | None, root: Path | None,
          grid: bool) -> Image.Image:
    """Up to four images two by two (each cell the largest image's size), annotated."""
    tiles = [_tile(p) for p in images[:4]]
    cell_w = max(t.width for t, _ in tiles)
    cell_h = max(t.height for t, _ in tiles) + 14
    cols = 1 if len(tiles) == 1 else 2
    rows = (len(tiles) + cols - 1) // cols
    out = Image.new("RGB", (cell_w * cols, cell_h * rows), (30, 30, 30))
    draw = ImageDraw.Draw(out)
    for k, ((tile, scale), path) in enumerate(zip(tiles, images, strict=False)):
        ox, oy = (k % cols) * cell_w, (k // cols) * cell_h
        out.paste(tile, (ox, oy + 14))
        name = path.relative_to(root).as_posix() if root else path.name
        draw.text((ox + 2, oy + 1), name, fill=(255, 255, 255))
        if grid:
            _grid(draw, ox, oy + 14, tile.size, scale)
        for row_number, row in enumerate(labels or [], start=2):
            if root is None or row["image"] != path.relative_to(root).as_posix():
                continue
            box = [float(row[c]) * scale for c in ("xmin", "ymin", "xmax", "ymax")]
            colour = COLOURS.get(row["class"], (255, 255, 255))
            x0, y0, x1, y1 = ox + box[0], oy + 14 + box[1], ox + box[2], oy + 14 + box[3]
            width = 1 if row.get("difficult", "0") == "1" else 2
            draw.rectangle([x0, y0, x1, y1], outline=colour, width=width)
            draw.text((x0 + 2, y0 + 2), str(row_number), fill=colour)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mode", choices=["grid", "boxes"])
    parser.add_argument("images", nargs="+", type=Path)
    parser.add_argument("--labels", type=Path)
    parser.add_argument("--root", type=Path)
    parser.add_argument("-o", "--out", type=Path, required=True)
    args = parser.parse_args()
    if args.mode == "boxes" and (args.labels is None or args.root is None):
        parser.error("boxes needs --labels and --root")
    labels = _read_labels(args.labels) if args.labels else None
    root = args.root.resolve() if args.root else None
    images = [p.resolve() for p in args.images]
    sheet(images, labels, root, grid=args.mode == "grid").save(args.out)


if __name__ == "__main__":
    main()
