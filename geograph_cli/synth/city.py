"""The synthetic city: streets, camera poses along them, and the objects beside them.

Everything lives in one local east/north frame in metres (geograph_cli.geometry.LocalFrame
around the origin). Streets are straight or circular arcs, each in its own 500 m cell so
no street sees another's objects. Cameras drive in the right-hand lane, 8-12 m apart;
their heading is the street's direction. Trees stand in the strip beside each curb in runs
of one species and size (as planted on real streets); signs (dashcam) stand at the curb;
building facades line both sides further out.

Objects are billboards: a list of flat polygons in (u, z) metres, u sideways from the
object's axis (the billboard turns to face each camera), z up from the ground. Every
object's lowest point is its ground point (u = 0, z = 0), so the ground point projects to
the bottom centre of the object's silhouette.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from geograph_cli.data.records import NO_INSTANCE
from geograph_cli.synth.config import DASHCAM, PANORAMA, SynthConfig

LANE_OFFSET_M = 1.8  # camera to the right of the centre line (driving on the right)
ROAD_HALF_WIDTH_M = 5.0
CURB_WIDTH_M = 0.25
PAVEMENT_EDGE_M = 9.5
TREE_OFFSET_M = 6.4  # trees in the parkway strip between curb and walk
SIGN_OFFSET_M = 5.6
STREET_MARGIN_M = 40.0  # street (and its objects) beyond the first and last camera
CELL_M = 500.0
CELLS_PER_ROW = 5
MAX_TURN_RAD = 2.5
RESERVED_NO_INSTANCE_KEY = 99  # the COCO variant's "no instance" key is never an id

BGR = tuple[int, int, int]


@dataclass(frozen=True)
class Street:
    """A street centre line of constant curvature (0 = straight).

    Arc length s in metres from the start; heading(s) = heading0 + curvature * s (radians
    internally, degrees clockwise from north outside); curvature > 0 turns right.
    """

    street_id: int
    start_east: float
    start_north: float
    heading0_deg: float
    length_m: float
    curvature: float

    @property
    def is_straight(self) -> bool:
        return abs(self.curvature) < 1e-9

    def _theta(self, s: np.ndarray) -> np.ndarray:
        return math.radians(self.heading0_deg) + self.curvature * np.asarray(s, dtype=float)

    def heading_deg(self, s: np.ndarray | float) -> np.ndarray:
        """Direction of travel at s, degrees clockwise from north in [0, 360)."""
        return np.degrees(self._theta(s)) % 360.0

    def point(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Centre-line point at arc length s -> (east, north) metres."""
        s = np.asarray(s, dtype=float)
        t0 = math.radians(self.heading0_deg)
        if self.is_straight:
            return self.start_east + s * math.sin(t0), self.start_north + s * math.cos(t0)
        t = self._theta(s)
        k = self.curvature
        return (self.start_east + (math.cos(t0) - np.cos(t)) / k,
                self.start_north + (np.sin(t) - math.sin(t0)) / k)

    def right(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Unit vector to the right of the direction of travel -> (east, north)."""
        t = self._theta(s)
        return np.cos(t), -np.sin(t)

    def offset_point(self, s: np.ndarray | float, lateral: np.ndarray | float
                     ) -> tuple[np.ndarray, np.ndarray]:
        """The point `lateral` metres to the right of the centre line at s."""
        e, n = self.point(s)
        re, rn = self.right(s)
        return e + lateral * re, n + lateral * rn

    def to_street(self, east: np.ndarray, north: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(east, north) metres -> (s along the centre line, lateral offset, right positive).

        For arcs the circle is continued past the street ends.
        """
        if self.is_straight:
            t0 = math.radians(self.heading0_deg)
            de, dn = east - self.start_east, north - self.start_north
            return de * math.sin(t0) + dn * math.cos(t0), de * math.cos(t0) - dn * math.sin(t0)
        k = self.curvature
        t0 = math.radians(self.heading0_deg)
        ce, cn = self.start_east + math.cos(t0) / k, self.start_north - math.sin(t0) / k
        ve, vn = east - ce, north - cn
        theta = np.arctan2(k * vn, -k * ve)
        # angles are taken about the street's middle, so s is right along the whole street
        # (and half a circle beyond its middle either way)
        t_mid = t0 + k * self.length_m / 2.0
        dtheta = (theta - t_mid + math.pi) % (2.0 * math.pi) - math.pi
        radius = 1.0 / abs(k)
        return (self.length_m / 2.0 + dtheta / k,
                math.copysign(1.0, k) * (radius - np.hypot(ve, vn)))


@dataclass(frozen=True)
class Part:
    """One flat polygon of a billboard object.

    points: (K, 2) float, (u sideways, z up) in metres; colour: BGR; solid: whether it is
    part of the object's silhouette (enters the id buffer), else decoration drawn inside it.
    """

    points: np.ndarray
    colour: BGR
    solid: bool = True


@dataclass
class CityObject:
    """A tree or a sign at a true ground position (east, north) metres.

    annotated: of the class the images are annotated with (listed in truth/objects.csv);
    labelled: carries an instance id (False for distractors and scenery);
    kind_detail: tree species or sign shape; height_m: top of the object above ground.
    """

    object_id: int
    class_name: str
    east: float
    north: float
    street_id: int
    kind_detail: str
    height_m: float
    parts: list[Part]
    annotated: bool = True
    labelled: bool = True
    instance_id: int = NO_INSTANCE


@dataclass(frozen=True)
class CameraPose:
    """One camera: true pose (what the image is rendered from) and the noisy metadata."""

    index: int
    image_id: str
    street_id: int
    s_m: float
    east: float
    north: float
    heading_deg: float
    noisy_east: float
    noisy_north: float
    noisy_heading_deg: float
    split: str
    scene_id: int


@dataclass
class Facades:
    """Building facade quads of one street: (M, 4, 3) corners (east, north, up) metres.

    colours (M, 3) BGR; order_bias (M,) metres subtracted from the distance used for the
    painter's order, so windows are drawn just after the wall piece they sit on.
    """

    quads: np.ndarray
    colours: np.ndarray
    order_bias: np.ndarray


@dataclass
class City:
    """Streets, cameras, objects and facades in one local frame (metres)."""

    streets: list[Street]
    cameras: list[CameraPose]
    objects: list[CityObject]
    facades: dict[int, Facades] = field(default_factory=dict)

    def objects_on(self, street_id: int) -> list[CityObject]:
        return [o for o in self.objects if o.street_id == street_id]


# -- object shapes ----------------------------------------------------------------------

TREE_SPECIES = ("palm", "oak", "cypress", "jacaranda", "sycamore")


def _ellipse(cu: float, cz: float, ru: float, rz: float, n: int = 24,
             lumps: np.ndarray | None = None) -> np.ndarray:
    """An ellipse polygon (n, 2) in (u, z) metres; lumps (n,) scale the radius per vertex."""
    t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    r = np.ones(n) if lumps is None else lumps
    return np.stack([cu + ru * r * np.cos(t), cz + rz * r * np.sin(t)], axis=1)


def _trunk(radius_bottom: float, radius_top: float, top: float) -> np.ndarray:
    """A trunk polygon whose lowest vertex is the ground point (0, 0)."""
    return np.array([[-radius_bottom, 0.0], [0.0, 0.0], [radius_bottom, 0.0],
                     [radius_top, top], [-radius_top, top]])


def _jitter(colour: BGR, rng: np.random.Generator, amount: int = 12) -> BGR:
    c = np.clip(np.asarray(colour) + rng.integers(-amount, amount + 1, 3), 0, 255)
    return int(c[0]), int(c[1]), int(c[2])


def _shade(colour: BGR, delta: int) -> BGR:
    c = np.clip(np.asarray(colour) + delta, 0, 255)
    return int(c[0]), int(c[1]), int(c[2])


def _canopy(cz: float, ru: float, rz: float, colour: BGR, rng: np.random.Generator,
            lumpiness: float) -> list[Part]:
    """A canopy silhouette plus leaf clusters drawn strictly inside it.

    A cluster is the canopy ellipse scaled by k and moved by at most (1 - k) of its radii
    in normalised coordinates, which keeps it inside the (unlumped, lumps >= 1) outline.
    """
    n = 28
    lumps = 1.0 + lumpiness * rng.random(n)
    parts = [Part(_ellipse(0.0, cz, ru, rz, n, lumps), colour)]
    for _ in range(5):
        k = rng.uniform(0.25, 0.45)
        ang = rng.uniform(0.0, 2.0 * math.pi)
        rad = rng.uniform(0.0, 1.0 - k)
        parts.append(Part(_ellipse(ru * rad * math.cos(ang), cz + rz * rad * math.sin(ang),
                                   ru * k, rz * k, 14),
                          _shade(colour, int(rng.integers(-30, 31))), solid=False))
    return parts


def tree_parts(species: str, scale: float, rng: np.random.Generator) -> tuple[list[Part], float]:
    """Parts of a tree of the given species and size factor -> (parts, height in metres)."""
    s = scale
    if species == "palm":
        top = 10.5 * s
        fronds = 11
        t = np.linspace(0.0, 2.0 * math.pi, 2 * fronds, endpoint=False)
        r = np.where(np.arange(2 * fronds) % 2 == 0, 2.4 * s, 0.7 * s)
        crown = np.stack([r * np.cos(t), top + 0.55 * r * np.sin(t) - 0.3 * s], axis=1)
        green = _jitter((55, 125, 85), rng)
        parts = [Part(_trunk(0.32 * s, 0.22 * s, top), _jitter((95, 120, 140), rng)),
                 Part(crown, green),
                 Part(_ellipse(0.0, top - 0.3 * s, 0.5 * s, 0.3 * s, 12), _shade(green, -35),
                      solid=False)]
        return parts, top + 1.0 * s
    if species == "oak":
        cz, ru, rz = 5.2 * s, 3.8 * s, 2.7 * s
        parts = [Part(_trunk(0.35 * s, 0.28 * s, cz), _jitter((50, 70, 95), rng))]
        parts += _canopy(cz, ru, rz, _jitter((40, 95, 45), rng), rng, 0.12)
        return parts, cz + rz
    if species == "cypress":
        cz, ru, rz = 5.3 * s, 1.1 * s, 4.6 * s
        parts = [Part(_trunk(0.2 * s, 0.18 * s, 1.2 * s), _jitter((45, 65, 85), rng))]
        parts += _canopy(cz, ru, rz, _jitter((35, 75, 30), rng), rng, 0.05)
        return parts, cz + rz
    if species == "jacaranda":
        cz, ru, rz = 5.0 * s, 3.3 * s, 1.9 * s
        parts = [Part(_trunk(0.24 * s, 0.18 * s, cz), _jitter((70, 85, 100), rng))]
        parts += _canopy(cz, ru, rz, _jitter((200, 125, 160), rng, 16), rng, 0.1)
        return parts, cz + rz
    if species == "sycamore":
        cz, ru, rz = 7.5 * s, 3.0 * s, 3.4 * s
        parts = [Part(_trunk(0.3 * s, 0.22 * s, cz - 1.0 * s), _jitter((195, 205, 205), rng))]
        parts += _canopy(cz, ru, rz, _jitter((90, 175, 125), rng), rng, 0.2)
        return parts, cz + rz
    raise ValueError(f"unknown tree species {species!r}")


SIGN_SHAPES = ("stop", "speed", "warning", "info", "diamond")


def _regular_polygon(n: int, radius: float, cz: float, phase: float) -> np.ndarray:
    t = phase + np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    return np.stack([radius * np.cos(t), cz + radius * np.sin(t)], axis=1)


def sign_parts(shape: str, plate_m: float, pole_m: float) -> tuple[list[Part], float]:
    """Parts of a sign on a pole: plate size and pole height in metres -> (parts, height)."""
    pole = Part(_trunk(0.04, 0.04, pole_m + 0.2), (150, 150, 150))
    r = plate_m / 2.0
    cz = pole_m + r
    white, red = (235, 235, 235), (40, 30, 200)
    if shape == "stop":
        outer = _regular_polygon(8, r / math.cos(math.pi / 8), cz, math.pi / 8)
        inner = [Part(_regular_polygon(8, 0.85 * r / math.cos(math.pi / 8), cz, math.pi / 8),
                      (45, 35, 190), solid=False),
                 Part(np.array([[-0.5 * r, cz - 0.1 * r], [0.5 * r, cz - 0.1 * r],
                                [0.5 * r, cz + 0.1 * r], [-0.5 * r, cz + 0.1 * r]]),
                      white, solid=False)]
        return [pole, Part(outer, red), *inner], cz + r
    if shape == "speed":
        return [pole, Part(_ellipse(0.0, cz, r, r, 24), red),
                Part(_ellipse(0.0, cz, 0.75 * r, 0.75 * r, 24), white, solid=False)], cz + r
    if shape == "warning":
        outer = _regular_polygon(3, r * 1.15, cz, math.pi / 2)
        inner = _regular_polygon(3, r * 0.75, cz, math.pi / 2)
        return [pole, Part(outer, red), Part(inner, white, solid=False)], cz + 1.15 * r
    if shape == "info":
        box = np.array([[-r, cz - 0.7 * r], [r, cz - 0.7 * r], [r, cz + 0.7 * r],
                        [-r, cz + 0.7 * r]])
        stripe = np.array([[-0.8 * r, cz - 0.1 * r], [0.8 * r, cz - 0.1 * r],
                           [0.8 * r, cz + 0.1 * r], [-0.8 * r, cz + 0.1 * r]])
        return [pole, Part(box, (150, 80, 20)), Part(stripe, (230, 230, 230), solid=False)], \
            cz + 0.7 * r
    if shape == "diamond":
        outer = _regular_polygon(4, r * 1.2, cz, 0.0)
        inner = _regular_polygon(4, r * 1.0, cz, 0.0)
        return [pole, Part(outer, (20, 20, 20)), Part(inner, (30, 200, 240), solid=False)], \
            cz + 1.2 * r
    raise ValueError(f"unknown sign shape {shape!r}")


# -- layout -----------------------------------------------------------------------------


def split_scenes(n_cameras: int, scene_size: int, val_fraction: float, test_fraction: float
                 ) -> list[tuple[str, int]]:
    """Scenes in street order as (split, camera count): train, then val, then test blocks.

    Contiguous blocks keep neighbouring views in one split; streets never cross a split
    boundary (see build_city), so no object is seen from two splits.
    """
    n_scenes = math.ceil(n_cameras / scene_size)
    n_test = min(n_scenes, round(test_fraction * n_scenes))
    n_val = min(n_scenes - n_test, round(val_fraction * n_scenes))
    splits = ["train"] * (n_scenes - n_val - n_test) + ["val"] * n_val + ["test"] * n_test
    sizes = [scene_size] * n_scenes
    sizes[-1] = n_cameras - scene_size * (n_scenes - 1)
    return list(zip(splits, sizes, strict=True))


def _street_groups(scenes: list[tuple[str, int]], per_street: int, scene_size: int
                   ) -> list[list[int]]:
    """Scene indices grouped into streets: one split per street, <= per_street cameras."""
    max_scenes = max(1, per_street // scene_size)
    groups: list[list[int]] = []
    for i, (split, _) in enumerate(scenes):
        if groups and scenes[groups[-1][0]][0] == split and len(groups[-1]) < max_scenes:
            groups[-1].append(i)
        else:
            groups.append([i])
    return groups


def _make_street(street_id: int, n_streets: int, length: float, rng: np.random.Generator
                 ) -> Street:
    """Straight (even ids) or curved (odd ids) street centred in its own cell.

    Cells are CELL_M apart, CELLS_PER_ROW to a row, the grid centred on the frame origin.
    """
    heading0 = float(rng.uniform(0.0, 360.0))
    curvature = 0.0
    if street_id % 2 == 1:
        # a radius of 70-140 m, but the street turns by MAX_TURN_RAD at most
        radius = max(float(rng.uniform(70.0, 140.0)), length / MAX_TURN_RAD)
        curvature = float(rng.choice([-1.0, 1.0])) / radius
    probe = Street(street_id, 0.0, 0.0, heading0, length, curvature)
    mid_e, mid_n = probe.point(length / 2.0)
    col, row = street_id % CELLS_PER_ROW, street_id // CELLS_PER_ROW
    n_cols = min(n_streets, CELLS_PER_ROW)
    n_rows = math.ceil(n_streets / CELLS_PER_ROW)
    cell_e = (col - (n_cols - 1) / 2.0) * CELL_M
    cell_n = ((n_rows - 1) / 2.0 - row) * CELL_M
    return Street(street_id, float(cell_e - mid_e), float(cell_n - mid_n), heading0, length,
                  curvature)


def _curb_runs(length: float, mean_spacing: float, rng: np.random.Generator
               ) -> list[tuple[float, int]]:
    """Tree positions along one curb -> [(s metres, run index)].

    Runs of about 5 trees share species, size and spacing; a driveway-like gap separates runs.
    """
    out: list[tuple[float, int]] = []
    s = float(rng.uniform(0.0, mean_spacing))
    run = 0
    while s < length:
        spacing = mean_spacing * rng.uniform(0.85, 1.15)
        run_len = int(rng.geometric(0.2))
        for _ in range(run_len):
            if s >= length:
                break
            out.append((s, run))
            s += spacing * rng.uniform(0.93, 1.07)
        s += float(rng.uniform(0.0, mean_spacing))
        run += 1
    return out


def _trees_along(street: Street, config: SynthConfig, first_id: int,
                 rng: np.random.Generator, annotated: bool) -> list[CityObject]:
    objects: list[CityObject] = []
    mean_spacing = 10.0 / config.tree_density
    for side in (1.0, -1.0):
        run_props: dict[int, tuple[str, float]] = {}
        for s, run in _curb_runs(street.length_m, mean_spacing, rng):
            if run not in run_props:
                run_props[run] = (str(rng.choice(TREE_SPECIES)), float(rng.uniform(0.75, 1.25)))
            species, scale = run_props[run]
            parts, height = tree_parts(species, scale * rng.normal(1.0, 0.04), rng)
            lateral = side * (TREE_OFFSET_M + rng.uniform(-0.3, 0.3))
            e, n = street.offset_point(s, lateral)
            objects.append(CityObject(first_id + len(objects), "tree", float(e), float(n),
                                      street.street_id, species, float(height), parts,
                                      annotated=annotated, labelled=annotated))
    return objects


def _signs_along(street: Street, config: SynthConfig, first_id: int,
                 rng: np.random.Generator) -> list[CityObject]:
    objects: list[CityObject] = []
    rate = config.sign_density / 100.0
    for side in (1.0, -1.0):
        s = float(rng.exponential(1.0 / rate))
        while s < street.length_m:
            shape = str(rng.choice(SIGN_SHAPES))
            parts, height = sign_parts(shape, float(rng.uniform(0.6, 0.9)),
                                       float(rng.uniform(2.0, 2.6)))
            e, n = street.offset_point(s, side * (SIGN_OFFSET_M + rng.uniform(-0.15, 0.15)))
            objects.append(CityObject(first_id + len(objects), "sign", float(e), float(n),
                                      street.street_id, shape, float(height), parts))
            s += 8.0 + float(rng.exponential(1.0 / rate))
    return objects


FACADE_COLOURS: tuple[BGR, ...] = ((170, 200, 225), (215, 220, 225), (95, 120, 180),
                                   (150, 150, 150), (150, 215, 230), (185, 180, 165))


def _facades_along(street: Street, rng: np.random.Generator, piece_m: float = 3.0) -> Facades:
    """Building walls both sides, cut into pieces of piece_m metres (drawn as flat quads)."""
    quads: list[np.ndarray] = []
    colours: list[BGR] = []
    bias: list[float] = []
    for side in (1.0, -1.0):
        s = -float(rng.uniform(0.0, 10.0))
        while s < street.length_m + STREET_MARGIN_M:
            width = float(rng.uniform(8.0, 26.0))
            setback = side * float(rng.uniform(11.0, 16.0))
            height = float(rng.uniform(5.0, 16.0))
            wall = _jitter(FACADE_COLOURS[int(rng.integers(len(FACADE_COLOURS)))], rng, 10)
            glass = _jitter((95, 80, 70), rng, 15)
            floors = max(1, int(height // 3.2))
            n_pieces = max(1, int(round(width / piece_m)))
            edges = s + np.linspace(0.0, width, n_pieces + 1)
            for a, b in zip(edges[:-1], edges[1:], strict=True):
                ea, na = street.offset_point(a, setback)
                eb, nb = street.offset_point(b, setback)
                quads.append(np.array([[ea, na, 0.0], [eb, nb, 0.0], [eb, nb, height],
                                       [ea, na, height]]))
                colours.append(wall)
                bias.append(0.0)
                inset = 0.25 * (b - a)
                for f in range(floors):
                    wa, wb = a + inset, b - inset
                    z0, z1 = f * 3.2 + 1.0, f * 3.2 + 2.4
                    if z1 > height - 0.3:
                        break
                    ea, na = street.offset_point(wa, setback)
                    eb, nb = street.offset_point(wb, setback)
                    quads.append(np.array([[ea, na, z0], [eb, nb, z0], [eb, nb, z1],
                                           [ea, na, z1]]))
                    colours.append(glass)
                    bias.append(0.01 * (f + 1))
            s += width + float(rng.uniform(0.0, 7.0))
    return Facades(np.asarray(quads), np.asarray(colours, dtype=np.int32),
                   np.asarray(bias))


def _heading_noise(rng: np.random.Generator, sigma: float) -> float:
    return float(rng.normal(0.0, sigma)) if sigma > 0 else 0.0


def build_city(config: SynthConfig) -> City:
    """Lay out streets, cameras and objects for the config (deterministic in config.seed)."""
    seq = np.random.SeedSequence(config.seed)
    layout_rng, object_rng, noise_rng, label_rng = (np.random.default_rng(s)
                                                    for s in seq.spawn(4))
    scenes = split_scenes(config.cameras, config.scene_size, config.val_fraction,
                          config.test_fraction)
    groups = _street_groups(scenes, config.cameras_per_street, config.scene_size)
    streets: list[Street] = []
    cameras: list[CameraPose] = []
    objects: list[CityObject] = []
    facades: dict[int, Facades] = {}
    prefix = "syn" if config.kind == PANORAMA else "f"
    for street_id, scene_ids in enumerate(groups):
        n_cams = sum(scenes[i][1] for i in scene_ids)
        gaps = layout_rng.uniform(8.0, 12.0, max(n_cams - 1, 0))
        cam_s = STREET_MARGIN_M + np.concatenate([[0.0], np.cumsum(gaps)])
        street = _make_street(street_id, len(groups), float(cam_s[-1] + STREET_MARGIN_M),
                              layout_rng)
        streets.append(street)
        scene_of_cam = [i for i in scene_ids for _ in range(scenes[i][1])]
        headings = street.heading_deg(cam_s)
        ce, cn = street.offset_point(cam_s, LANE_OFFSET_M)
        for j in range(n_cams):
            index = len(cameras)
            de, dn = noise_rng.normal(0.0, 1.0, 2) * config.gps_noise_m
            noisy_heading = (headings[j] + _heading_noise(noise_rng, config.heading_noise_deg))
            image_id = f"{prefix}{index:05d}_z2" if config.kind == PANORAMA else \
                f"{prefix}{index + 1:06d}"
            cameras.append(CameraPose(index, image_id, street_id, float(cam_s[j]), float(ce[j]),
                                      float(cn[j]), float(headings[j]), float(ce[j] + de),
                                      float(cn[j] + dn), float(noisy_heading % 360.0),
                                      scenes[scene_of_cam[j]][0], scene_of_cam[j] + 1))
        trees = _trees_along(street, config, len(objects), object_rng,
                             annotated=config.kind == PANORAMA)
        objects += trees
        if config.kind == DASHCAM:
            objects += _signs_along(street, config, len(objects), object_rng)
        facades[street_id] = _facades_along(street, object_rng)
    _assign_labels(objects, config.distractor_fraction, label_rng)
    return City(streets, cameras, objects, facades)


def _assign_labels(objects: list[CityObject], distractor_fraction: float,
                   rng: np.random.Generator) -> None:
    """Mark round(fraction * n) annotated objects as distractors; number the rest 1, 2, ...

    Instance ids skip 99, the COCO variant's "no instance" key.
    """
    annotated = [o for o in objects if o.annotated]
    n_distract = round(distractor_fraction * len(annotated))
    distract = set(rng.choice(len(annotated), size=n_distract, replace=False).tolist())
    next_id = 1
    for i, obj in enumerate(annotated):
        if i in distract:
            obj.labelled = False
            continue
        if next_id == RESERVED_NO_INSTANCE_KEY:
            next_id += 1
        obj.instance_id = next_id
        next_id += 1
