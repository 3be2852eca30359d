"""Latitude/longitude <-> a local metric frame, and the haversine distance.

Metric work (projection, triangulation, clustering) happens in a local east/north frame
in metres around a scene; latitude/longitude (EPSG:4326, degrees) only at the edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pyproj import Transformer

EARTH_RADIUS_M = 6_371_000.0


def haversine_m(lat1: np.ndarray | float, lon1: np.ndarray | float,
                lat2: np.ndarray | float, lon2: np.ndarray | float) -> np.ndarray:
    """Great-circle distance in metres on a sphere of radius 6,371,000 m (paper eq. 5).

    Inputs in degrees, broadcast against each other.
    """
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dphi = p2 - p1
    dlmb = np.radians(np.asarray(lon2, dtype=float) - np.asarray(lon1, dtype=float))
    a = np.sin(dphi / 2.0) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dlmb / 2.0) ** 2
    return 2.0 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


@dataclass(frozen=True)
class LocalFrame:
    """A local east/north frame in metres centred on (lat0, lon0), through pyproj.

    It is the azimuthal equidistant projection on WGS84 about the origin: distances and
    azimuths from the origin are exact, and within a few kilometres it matches a tangent
    plane to well under a millimetre per metre.
    """

    lat0: float
    lon0: float
    _fwd: Transformer = field(init=False, repr=False, compare=False)
    _inv: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not -90.0 <= self.lat0 <= 90.0 or not -180.0 <= self.lon0 <= 360.0:
            raise ValueError(f"origin out of range: lat {self.lat0}, lon {self.lon0}")
        crs = f"+proj=aeqd +lat_0={self.lat0!r} +lon_0={self.lon0!r} +datum=WGS84 +units=m"
        object.__setattr__(self, "_fwd", Transformer.from_crs("EPSG:4326", crs, always_xy=True))
        object.__setattr__(self, "_inv", Transformer.from_crs(crs, "EPSG:4326", always_xy=True))

    @classmethod
    def around(cls, lat: np.ndarray, lon: np.ndarray) -> LocalFrame:
        """A frame centred on the mean of the given points (degrees)."""
        lat = np.asarray(lat, dtype=float)
        lon = np.asarray(lon, dtype=float)
        return cls(float(np.mean(lat)), float(np.mean(lon)))

    def to_local(self, lat: np.ndarray | float, lon: np.ndarray | float
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Degrees -> (east, north) metres."""
        east, north = self._fwd.transform(np.asarray(lon, dtype=float),
                                          np.asarray(lat, dtype=float))
        return np.asarray(east), np.asarray(north)

    def to_geo(self, east: np.ndarray | float, north: np.ndarray | float
               ) -> tuple[np.ndarray, np.ndarray]:
        """(east, north) metres -> (lat, lon) degrees."""
        lon, lat = self._inv.transform(np.asarray(east, dtype=float),
                                       np.asarray(north, dtype=float))
        return np.asarray(lat), np.asarray(lon)
