"""Time `geograph synth`: 200 panoramas at 1664x832 (the target is under a minute).

Run: python benchmarks/synth_speed.py [--cameras 200] [--width 1664] [--height 832]
Prints the wall time and images per second; the output goes to a temporary folder.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from geograph_cli.synth import SynthConfig, generate_city


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, default=200)
    parser.add_argument("--width", type=int, default=1664)
    parser.add_argument("--height", type=int, default=832)
    parser.add_argument("--kind", default="panorama", choices=("panorama", "dashcam"))
    args = parser.parse_args()
    config = SynthConfig(kind=args.kind, cameras=args.cameras, width=args.width,
                         height=args.height, seed=1)
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        summary = generate_city(config, Path(tmp) / "city")
        seconds = time.perf_counter() - started
    print(f"{summary.images} {args.kind} images at {args.width}x{args.height}: "
          f"{seconds:.1f} s, {summary.images / seconds:.2f} images/s, "
          f"{summary.annotations} annotations")


if __name__ == "__main__":
    main()
