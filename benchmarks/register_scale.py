"""Cost and effect of camera registration (``map --register``) on long synthetic streets.

Cameras every 10 m along straight streets, trees on both kerbs at irregular spacing (5-13
m), every tree within 25 m seen with 3 % range noise, GPS and compass noise of sigma S;
the views' places are made on the noisy poses, as ``geograph map`` makes them. Prints,
per camera count, the seconds of ``register_cameras`` and the mean error between
consecutive cameras (|error_i - error_i+1|, metres) before and after. Not a test; run:

    python benchmarks/register_scale.py --cameras 1000 10000 --sigma 5
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from geograph_cli.mapping.localize import DetectionPlaces
from geograph_cli.mapping.register import register_cameras

STREET_CAMERAS = 100  # cameras per street; streets lie 200 m apart


def streets(cameras: int, sigma: float, seed: int = 0
            ) -> tuple[DetectionPlaces, np.ndarray, np.ndarray, np.ndarray]:
    """(places on the noisy poses, detection camera (N,), true and noisy cameras (M, 2))."""
    rng = np.random.default_rng(seed)
    along = np.arange(cameras) % STREET_CAMERAS * 10.0
    street = np.arange(cameras) // STREET_CAMERAS
    true_cam = np.stack([along, street * 200.0], axis=1)
    gps = true_cam + rng.normal(0.0, sigma, size=true_cam.shape)
    turn = np.radians(rng.normal(0.0, sigma, size=cameras))
    pos, cam, image = [], [], []
    for s in range(int(street.max()) + 1):
        xs = np.cumsum(rng.uniform(5.0, 13.0, size=STREET_CAMERAS + 10)) - 30.0
        trees = np.concatenate([np.stack([xs, np.full_like(xs, s * 200.0 + 7.0)], 1),
                                np.stack([xs + rng.uniform(-3, 3, len(xs)),
                                          np.full_like(xs, s * 200.0 - 7.0)], 1)])
        for c in np.flatnonzero(street == s):
            v = trees - true_cam[c]
            v = v[np.linalg.norm(v, axis=1) < 25.0]
            v = v * (1.0 + rng.normal(0.0, 0.03, size=(len(v), 1)))
            a = turn[c]
            v = np.stack([v[:, 0] * np.cos(a) + v[:, 1] * np.sin(a),
                          -v[:, 0] * np.sin(a) + v[:, 1] * np.cos(a)], axis=1)
            pos.append(gps[c] + v)
            cam.append(np.repeat(gps[c][None], len(v), axis=0))
            image.append(np.full(len(v), c))
    pos, cam = np.concatenate(pos), np.concatenate(cam)
    bearing = np.degrees(np.arctan2(pos[:, 0] - cam[:, 0], pos[:, 1] - cam[:, 1]))
    return DetectionPlaces(pos, cam, bearing), np.concatenate(image), true_cam, gps


def neighbour_error(cam: np.ndarray, true_cam: np.ndarray) -> float:
    """Mean |error_i - error_i+1| over consecutive cameras of one street, metres."""
    err = cam - true_cam
    same = (np.arange(1, len(cam)) % STREET_CAMERAS) != 0
    return float(np.linalg.norm(err[1:] - err[:-1], axis=1)[same].mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cameras", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--sigma", type=float, default=5.0, help="GPS m and compass deg sigma")
    args = ap.parse_args()
    print("| cameras | views | seconds | ms per camera | neighbour error before → after m |")
    print("|---|---|---|---|---|")
    for n in args.cameras:
        places, image, true_cam, gps = streets(n, args.sigma)
        t0 = time.perf_counter()
        reg = register_cameras(places, image, np.zeros(len(image), np.int64), n, args.sigma,
                               args.sigma)
        seconds = time.perf_counter() - t0
        print(f"| {n:,} | {len(image):,} | {seconds:.1f} | {1000 * seconds / n:.2f} | "
              f"{neighbour_error(gps, true_cam):.2f} → "
              f"{neighbour_error(gps + reg.shift_m, true_cam):.2f} |", flush=True)


if __name__ == "__main__":
    main()
