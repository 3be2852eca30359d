"""Peak memory of ``geograph map`` over a large input: RSS must stay flat as images grow.

Builds a folder of N images (default 10,000) as symbolic links to a few small synthetic
panoramas (256x128), each with its own pose in a sidecar CSV: a grid of long streets, 9 m
between cameras. Maps it with a small random-weights model (BiFPN 16x1, 128x256 input;
memory, not accuracy, is measured) in a subprocess and samples the RSS of the whole process
tree (main process + DataLoader workers) every half second, together with the number of
images whose detections are already stored in OUT.partial (chunks of 256 images).

    python benchmarks/map_memory.py --images 10000
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

PAGE = os.sysconf("SC_PAGE_SIZE")


def tree_rss_bytes(root_pid: int) -> int:
    """Resident memory of root_pid and all its descendants (Linux /proc), bytes."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            statm = Path(f"/proc/{entry}/statm").read_text().split()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry))
        rss[int(entry)] = int(statm[1]) * PAGE
    total, todo = 0, [root_pid]
    while todo:
        pid = todo.pop()
        total += rss.get(pid, 0)
        todo.extend(children.get(pid, []))
    return total


def make_inputs(root: Path, n_images: int) -> Path:
    """Synthetic panoramas, N links to them and a poses.csv along a grid of streets."""
    geograph = [sys.executable, "-m", "geograph_cli"]
    subprocess.run([*geograph, "synth", str(root / "world"), "--cameras", "16", "--width",
                    "256", "--height", "128", "--seed", "2"], check=True, capture_output=True)
    sources = sorted((root / "world" / "Images").glob("*.jpg"))
    folder = root / "photos"
    folder.mkdir()
    per_street = 100
    lat0, lon0 = 34.10, -118.20
    dlat = 9.0 / 111_195.0  # 9 m along a north-south street
    dlon = 60.0 / (111_195.0 * math.cos(math.radians(lat0)))  # streets 60 m apart
    with (folder / "poses.csv").open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["image", "lat", "lon", "heading", "camera"])
        for i in range(n_images):
            name = f"img{i:06d}.jpg"
            os.symlink(sources[i % len(sources)], folder / name)
            street, k = divmod(i, per_street)
            writer.writerow([name, f"{lat0 + k * dlat:.8f}", f"{lon0 + street * dlon:.8f}",
                             "0.0", "equirectangular"])
    return folder


def make_checkpoint(path: Path) -> None:
    import torch

    from geograph_cli.model.checkpoint import Checkpoint, save_checkpoint
    from geograph_cli.model.config import detector_preset
    from geograph_cli.model.geograph import GeoGraphConfig, GeoGraphModel

    torch.manual_seed(0)
    det = replace(detector_preset("cpu", num_classes=1, image_size=(128, 256)),
                  fpn_channels=16, fpn_cells=1, head_repeats=1, pretrained=False,
                  nms_pre_topk=100, nms_max_detections=8)
    config = GeoGraphConfig(detector=det, gnn_hidden=16)
    save_checkpoint(path, Checkpoint("geograph", config.to_dict(),
                                     GeoGraphModel(config).state_dict(), classes=["tree"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=10_000)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="map_memory.") as tmp:
        root = Path(tmp)
        folder = make_inputs(root, args.images)
        make_checkpoint(root / "model.pt")
        out = root / "map.gpkg"
        cmd = [sys.executable, "-m", "geograph_cli", "map", str(folder), "--model",
               str(root / "model.pt"), "--out", str(out), "--score-thr", "0.005",
               "--batch-size", str(args.batch_size), "--workers", str(args.workers)]
        start = time.perf_counter()
        with open(root / "stdout.txt", "w") as so, open(root / "stderr.txt", "w") as se:
            proc = subprocess.Popen(cmd, stdout=so, stderr=se)
            samples: list[tuple[float, int, int]] = []  # (seconds, images stored, rss)
            chunks = root / "map.gpkg.partial" / "detections"
            while proc.poll() is None:
                stored = len(list(chunks.glob("*.npz"))) * 256 if chunks.is_dir() else 0
                samples.append((time.perf_counter() - start, min(stored, args.images),
                                tree_rss_bytes(proc.pid)))
                time.sleep(0.5)
        wall = time.perf_counter() - start
        if proc.returncode != 0:
            sys.exit((root / "stderr.txt").read_text()[-2000:])
        summary = (root / "stdout.txt").read_text()
    peak = max(s[2] for s in samples)
    print(f"{args.images} images 256x128 (model input 256x128), batch {args.batch_size}, "
          f"{args.workers} worker(s): {wall:.0f} s, {args.images / wall:.1f} img/s")
    print(f"peak RSS of the process tree: {peak / 2**30:.2f} GiB")
    print("images stored -> RSS (GiB) at that point")
    for mark in (1000, 2500, 5000, 7500, 10_000):
        if mark > args.images:
            break
        at = [s for s in samples if s[1] >= mark]
        if at:
            print(f"  {mark:>6} -> {at[0][2] / 2**30:.2f}")
    print(f"  end (merge + write) -> max {max(s[2] for s in samples[-10:]) / 2**30:.2f}")
    print(summary)


if __name__ == "__main__":
    main()
