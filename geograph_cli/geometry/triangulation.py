"""Least-squares intersection of bearing rays in the local metric frame.

Each view contributes a ray from its camera (east, north) along an azimuth (degrees
clockwise from north). The point minimising the weighted sum of squared perpendicular
distances to the rays solves a 2 x 2 linear system. Each ray's perpendicular error is
modelled as range * bearing sigma, so the weights depend on the solution; two
reweighting passes settle them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Triangulation:
    """A triangulated point in metres with its uncertainty.

    east, north: position; covariance: 2 x 2 in m^2; uncertainty_m: the RMS radial error
    sqrt(trace(covariance)); rms_residual_m: RMS perpendicular distance to the rays;
    ok: False when the rays are near parallel or the point lies behind a camera.
    """

    east: float
    north: float
    covariance: np.ndarray
    uncertainty_m: float
    rms_residual_m: float
    n_rays: int
    ok: bool


def triangulate_rays(origins: np.ndarray, azimuths_deg: np.ndarray,
                     bearing_sigma_deg: float = 1.0, min_angle_deg: float = 2.0,
                     min_range_m: float = 0.5) -> Triangulation:
    """Intersect rays from origins (N, 2) metres along azimuths (N,) degrees.

    bearing_sigma_deg is the assumed 1-sigma bearing error. The result is flagged not ok
    when fewer than two rays are given, when no two rays differ by min_angle_deg, or
    when the point lies within min_range_m of, or behind, any camera.
    With more than two rays the covariance is scaled by the reduced chi-square when
    the rays disagree more than the bearing sigma explains.
    """
    origins = np.asarray(origins, dtype=float).reshape(-1, 2)
    az = np.radians(np.asarray(azimuths_deg, dtype=float).reshape(-1))
    n = len(az)
    if n != len(origins):
        raise ValueError(f"{len(origins)} origins but {n} azimuths")
    nan = Triangulation(np.nan, np.nan, np.full((2, 2), np.nan), np.inf, np.nan, n, False)
    if n < 2:
        return nan
    u = np.stack([np.sin(az), np.cos(az)], axis=1)  # unit ray directions (east, north)
    spread = np.degrees(np.arccos(np.clip(np.abs(u @ u.T), 0.0, 1.0)))
    if spread.max() < min_angle_deg:
        return nan
    # Projectors onto each ray's normal: P_i = I - u_i u_i^T.
    proj = np.eye(2)[None] - u[:, :, None] * u[:, None, :]
    sigma = np.radians(bearing_sigma_deg)
    weights = np.ones(n)
    point = np.zeros(2)
    for _ in range(3):
        a = np.einsum("n,nij->ij", weights, proj)
        b = np.einsum("n,nij,nj->i", weights, proj, origins)
        if np.linalg.cond(a) > 1e8:
            return nan
        point = np.linalg.solve(a, b)
        ranges = np.maximum(np.einsum("ni,ni->n", point[None] - origins, u), min_range_m)
        weights = 1.0 / (ranges * sigma) ** 2
    along = np.einsum("ni,ni->n", point[None] - origins, u)
    resid = np.einsum("nij,nj->ni", proj, point[None] - origins)
    perp = np.linalg.norm(resid, axis=1)
    cov = np.linalg.inv(np.einsum("n,nij->ij", weights, proj))
    if n > 2:
        chi2 = float(np.sum(weights * perp**2)) / (n - 2)
        cov = cov * max(1.0, chi2)
    ok = bool(np.all(along > min_range_m))
    return Triangulation(float(point[0]), float(point[1]), cov,
                         float(np.sqrt(np.trace(cov))), float(np.sqrt(np.mean(perp**2))),
                         n, ok)
