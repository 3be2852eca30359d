"""Camera registration before association: each camera's GPS offset and compass error
estimated from how its views' ground places fall on its neighbours'.

Under large GPS noise (several metres, degrees of heading) the per-view places of one
tree seen from two cameras are further apart than neighbouring trees, and the first
association round joins the wrong views. The views of a camera move together with its
pose, though: shifted by the camera's GPS error and turned by its compass error. So each
camera is moved, over a grid of offsets within ``span_sigmas`` GPS sigmas and turns within
``turn_sigmas`` compass sigmas, to where its views best fall on the places its neighbours
(cameras within ``radius_m``) see: the score of a pose is the sum over its views of
log(floor + sum of Gaussian kernels to the neighbours' same-class places), minus the GPS
and compass priors. The log lets every view count once, whatever crowds it lands on.
A few Jacobi sweeps (every camera against the neighbours' previous poses), then the mean
shift and turn are taken out: the GPS mean is the map's anchor, registration only moves
cameras relative to each other. The result seeds association's first round; refinement
still starts from the GPS poses.

Positions are (east, north) metres in the map frame; turns are degrees clockwise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from geograph_cli.mapping.localize import DetectionPlaces, turned
from geograph_cli.mapping.windows import detections_by_camera


@dataclass(frozen=True)
class RegisterOptions:
    """radius_m: neighbours of a camera (metres); kernel_m: the Gaussian kernel's sigma
    (metres); floor: the kernel sum a view's log starts from (a view on no neighbour's
    place costs log(floor)); span_sigmas / turn_sigmas: the search's half-widths in GPS
    and compass sigmas; turns: headings tried per camera (odd, centred on the compass);
    sweeps: Jacobi sweeps; fine_steps: the translation grid refined around the best pose
    at a quarter of the coarse step, this many steps each way."""

    radius_m: float = 30.0
    kernel_m: float = 2.0
    floor: float = 0.05
    span_sigmas: float = 3.0
    turn_sigmas: float = 2.0
    turns: int = 9
    sweeps: int = 2
    fine_steps: int = 4


@dataclass
class Registration:
    """Per camera (M,): shift (M, 2) metres and turn (M,) degrees from its GPS pose, and
    whether it had neighbours' places to register on."""

    shift_m: np.ndarray
    turn_deg: np.ndarray
    registered: np.ndarray

    def places(self, places: DetectionPlaces, det_image: np.ndarray) -> DetectionPlaces:
        """The detections' places (N rows) under the registered poses."""
        return places.moved(self.shift_m[det_image], self.turn_deg[det_image])


def _view_scores(own: np.ndarray, own_label: np.ndarray, others: np.ndarray,
                 other_label: np.ndarray, xs: np.ndarray, ys: np.ndarray, kernel_m: float,
                 floor: float) -> np.ndarray:
    """(len(xs), len(ys)) the sum over own views (n, 2) of log(floor + sum of kernels to
    the same-class places of others (q, 2)), the views shifted by every (x, y) offset.

    The 2-D Gaussian is separable, so one view's kernel sum over the grid is one matrix
    product of its x and y factors.
    """
    total = np.zeros((len(xs), len(ys)))
    reach = 3.0 * kernel_m
    for p, label in zip(own, own_label, strict=True):
        d = others[other_label == label] - p
        near = ((d[:, 0] > xs[0] - reach) & (d[:, 0] < xs[-1] + reach)
                & (d[:, 1] > ys[0] - reach) & (d[:, 1] < ys[-1] + reach))
        d = d[near]
        if len(d):
            gx = np.exp(-0.5 * ((xs[:, None] - d[None, :, 0]) / kernel_m) ** 2)
            gy = np.exp(-0.5 * ((ys[:, None] - d[None, :, 1]) / kernel_m) ** 2)
            total += np.log(floor + gx @ gy.T)
        else:
            total += np.log(floor)
    return total


def _best_pose(cam: np.ndarray, vectors: np.ndarray, labels: np.ndarray,
               others: np.ndarray, other_labels: np.ndarray, sigma_gps_m: float,
               sigma_heading_deg: float, options: RegisterOptions
               ) -> tuple[np.ndarray, float]:
    """The (shift (2,), turn) of one camera that maximises its views' score on the
    neighbours' places plus the priors: a coarse grid, then a finer one around the best."""
    span = options.span_sigmas * sigma_gps_m
    step = options.kernel_m / 2.0
    grid = np.arange(-span, span + 1e-9, step)
    turns = np.linspace(-options.turn_sigmas, options.turn_sigmas, options.turns) \
        * sigma_heading_deg

    def score(xs: np.ndarray, ys: np.ndarray, turn: float) -> np.ndarray:
        own = cam + turned(vectors, turn)
        s = _view_scores(own, labels, others, other_labels, xs, ys, options.kernel_m,
                         options.floor)
        prior = (xs[:, None] ** 2 + ys[None, :] ** 2) / (2.0 * sigma_gps_m ** 2)
        return s - prior - 0.5 * (turn / sigma_heading_deg) ** 2

    best = (-np.inf, np.zeros(2), 0.0)
    for turn in turns:
        s = score(grid, grid, float(turn))
        i, j = np.unravel_index(int(np.argmax(s)), s.shape)
        if s[i, j] > best[0]:
            best = (float(s[i, j]), np.array([grid[i], grid[j]]), float(turn))
    _, at, turn = best
    fine = np.arange(-options.fine_steps, options.fine_steps + 1) * step / 4.0
    xs, ys = at[0] + fine, at[1] + fine
    s = score(xs, ys, turn)
    i, j = np.unravel_index(int(np.argmax(s)), s.shape)
    return np.array([xs[i], ys[j]]), turn


def register_cameras(places: DetectionPlaces, det_image: np.ndarray, det_label: np.ndarray,
                     num_cameras: int, sigma_gps_m: float, sigma_heading_deg: float,
                     options: RegisterOptions | None = None,
                     usable: np.ndarray | None = None) -> Registration:
    """Every camera's registration (see the module notes).

    places: the detections' places on the GPS poses (N rows); det_image (N,) camera index,
    det_label (N,) class; usable (M,) cameras that take part (None: all). A camera with
    no views, or no neighbour with views, keeps its GPS pose.
    """
    options = options or RegisterOptions()
    det_image = np.asarray(det_image, dtype=np.int64)
    det_label = np.asarray(det_label)
    shift = np.zeros((num_cameras, 2))
    turn = np.zeros(num_cameras)
    registered = np.zeros(num_cameras, dtype=bool)
    if len(det_image) == 0:
        return Registration(shift, turn, registered)
    cam_pos = np.zeros((num_cameras, 2))
    cam_pos[det_image] = places.cam
    views = detections_by_camera(det_image, num_cameras)
    has = np.array([len(v) > 0 for v in views])
    if usable is not None:
        has &= np.asarray(usable, dtype=bool)
    seeing = np.flatnonzero(has)
    tree = cKDTree(cam_pos[seeing])
    neighbours = [seeing[np.asarray(n, dtype=np.int64)]
                  for n in tree.query_ball_point(cam_pos[seeing], options.radius_m)]
    vectors = places.pos - places.cam
    for _ in range(options.sweeps):
        now = places.moved(shift[det_image], turn[det_image]).pos
        new_shift, new_turn = shift.copy(), turn.copy()
        for c, near in zip(seeing.tolist(), neighbours, strict=True):
            near = near[near != c]
            if len(near) == 0:
                continue
            theirs = np.concatenate([views[k] for k in near])
            mine = views[c]
            new_shift[c], new_turn[c] = _best_pose(
                cam_pos[c], vectors[mine], det_label[mine], now[theirs], det_label[theirs],
                sigma_gps_m, sigma_heading_deg, options)
            registered[c] = True
        shift, turn = new_shift, new_turn
        if registered.any():
            shift[registered] -= shift[registered].mean(axis=0)
            turn[registered] -= turn[registered].mean()
    return Registration(shift, turn, registered)
