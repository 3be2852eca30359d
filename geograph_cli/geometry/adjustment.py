"""Joint refinement of camera positions, camera headings and object positions.

A small bundle adjustment on bearings, in the local east/north frame (metres). Unknowns:
per camera an (east, north) offset from its GPS position and a heading offset (degrees,
clockwise); per object its (east, north). Residuals, each divided by its sigma:

- bearing: the azimuth from (GPS + offset) to the object minus (measured bearing +
  heading offset), wrapped to [-180, 180) degrees, over the observation's sigma;
- range (optional, per observation): distance to the object minus the measured range,
  over ``range_sigma_frac * range``;
- priors: each camera offset component over ``sigma_gps_m``, each heading offset over
  ``sigma_heading_deg``.

The robust loss (Huber or Cauchy, scale 1 on the normalised residuals) applies to the
bearing and range residuals only; the priors stay quadratic, so a camera's GPS prior is not
softened once it moves past one sigma. Each connected block of cameras (cameras linked
through objects that two or more cameras see) is solved on its own with an analytic
sparse Jacobian: damped Gauss-Newton (IRLS weights) with the objects eliminated (Schur
complement) and a sparse LU of the reduced camera matrix brings it near the minimum, and
``scipy.optimize.least_squares`` (method 'trf', LSMR, the robust loss) finishes, in
variables whitened by the same factorisation. The cost grows with the number of
observations (and the fill of the reduced camera matrix), not with its square.

Object uncertainty: the object's 2x2 block of inv(J^T J) of its block (at the solution,
outliers left out, no robust weights): exact for blocks of up to
``dense_covariance_max_cameras`` cameras, a sampled estimate of the camera term for larger
ones (UNC_* codes say which). Objects seen by one camera get their own 2x2 information with
the camera fixed plus that camera's prior spread (conservative).

What bearings can and cannot tell: they fix the cameras and objects up to a similarity
(a common translation, rotation and scale; rotation because every heading is free, scale
because bearings have no unit). Only the GPS and heading priors (and range priors for the
scale) fix those four directions, so a common error of all cameras stays in the result.

Objects seen by one camera only carry no information about it; they are not in the solve
and move rigidly with their camera (its shift, and a rotation about it by its heading
shift). Cameras that see no object seen by another camera stay at their GPS.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import LinearOperator, splu, spsolve_triangular

DEG = 180.0 / np.pi
LOSSES = ("huber", "cauchy", "linear")

# uncertainty_method codes, one per object
UNC_NONE = 0  # not observed, or bearing-only from one camera: uncertainty is inf
UNC_DENSE = 1  # exact 2x2 block of inv(J^T J) of its block (dense Schur complement)
UNC_SAMPLED = 2  # exact own term + sampled camera term (large blocks)
UNC_CAMERA_FIXED = 3  # one camera: own 2x2 information, plus that camera's GPS prior


@dataclass(frozen=True)
class RefineSettings:
    """Settings of :func:`refine_cameras`.

    sigma_gps_m: prior sigma of each camera offset component (m); sigma_heading_deg: prior
    sigma of the heading offset (deg); range_sigma_frac: range prior sigma as a fraction of
    the range; loss: 'huber', 'cauchy' or 'linear' on the normalised observation residuals;
    outlier_gate: observations whose |bearing residual| exceeds this many sigma are flagged;
    second_solve: solve again without the flagged observations; max_iterations: function
    evaluations per least-squares solve; dense_covariance_max_cameras: blocks with at most
    this many cameras get the exact object covariance, larger ones a sampled estimate with
    covariance_samples draws (seeded by seed); jacobian: 'analytic' (default) or '2-point'
    (finite differences over the same sparsity pattern, jac_sparsity; slower, for checks);
    anneal_scale: f_scale of the first of two robust passes (<= 1: one pass); lsmr_tol: atol
    and btol of the LSMR trust-region solves; ftol: relative cost tolerance (least_squares
    and Gauss-Newton); warm_start: damped Gauss-Newton passes with direct sparse solves
    before least_squares finishes (see _Block.solve), stopping when a step gains less than
    warm_start_ftol of the cost; max_object_step_m: the longest step an object may take in
    one Gauss-Newton iteration.
    """

    sigma_gps_m: float = 2.0
    sigma_heading_deg: float = 2.0
    range_sigma_frac: float = 0.3
    loss: str = "huber"
    outlier_gate: float = 3.0
    second_solve: bool = True
    max_iterations: int = 50
    dense_covariance_max_cameras: int = 600
    covariance_samples: int = 64
    seed: int = 0
    jacobian: str = "analytic"
    anneal_scale: float = 10.0
    lsmr_tol: float = 1e-8
    ftol: float = 1e-6
    warm_start: bool = True
    warm_start_ftol: float = 1e-4
    max_object_step_m: float = 5.0

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, not {self.loss!r}")
        for name in ("sigma_gps_m", "sigma_heading_deg", "range_sigma_frac", "outlier_gate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if self.jacobian not in ("analytic", "2-point"):
            raise ValueError("jacobian must be 'analytic' or '2-point'")
        if self.max_iterations < 1:
            raise ValueError("max_iterations must be at least 1")


@dataclass
class Refinement:
    """The result of :func:`refine_cameras`.

    camera_shift_m (C, 2): refined minus GPS position (east, north, m);
    heading_shift_deg (C,): heading offset (deg, clockwise), added to every bearing of the
    camera; object_positions (K, 2) m; uncertainty_m (K,): 1-sigma radial error
    sqrt(trace(cov)) of each object (inf where undetermined), computed as
    uncertainty_method (K,) says (UNC_* codes); residual_sigma (N,): each observation's
    bearing residual in sigmas at the solution; range_residual_sigma (N,): the same for the
    range prior (NaN without one); outlier (N,): beyond the gate after the first solve
    (left out of the second); camera_constrained (C,): the camera was in a solved block;
    n_moved_beyond_4sigma: cameras whose shift exceeds 4 * sigma_gps_m (a warning count);
    n_blocks: solved blocks; n_evaluations: residual evaluations over all solves;
    cost_first, cost_final: 0.5 * sum of robust losses of the blocks after each solve.
    """

    camera_shift_m: np.ndarray
    heading_shift_deg: np.ndarray
    object_positions: np.ndarray
    uncertainty_m: np.ndarray
    uncertainty_method: np.ndarray
    residual_sigma: np.ndarray
    range_residual_sigma: np.ndarray
    outlier: np.ndarray
    camera_constrained: np.ndarray
    n_moved_beyond_4sigma: int
    n_blocks: int
    n_evaluations: int
    cost_first: float = 0.0
    cost_final: float = 0.0
    gps_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def camera_positions(self) -> np.ndarray:
        """Refined camera positions (C, 2) m: GPS + shift."""
        return self.gps_m + self.camera_shift_m


def bearing_deg(origin: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Azimuths (degrees clockwise from north, [0, 360)) from origin to target, (..., 2) m."""
    d = np.asarray(target, dtype=float) - np.asarray(origin, dtype=float)
    return np.degrees(np.arctan2(d[..., 0], d[..., 1])) % 360.0


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def _rotate(v: np.ndarray, delta_deg: np.ndarray) -> np.ndarray:
    """Rotate vectors (M, 2) clockwise by delta (M,) degrees, so their azimuth grows by it."""
    t = np.radians(delta_deg)
    c, s = np.cos(t), np.sin(t)
    return np.stack([v[:, 0] * c + v[:, 1] * s, -v[:, 0] * s + v[:, 1] * c], axis=1)


def _robust(kind: str, n_robust: int):
    """A least_squares loss callable: `kind` on the first n_robust residuals, linear after.

    It returns rho'' = 0: trf then models the Hessian as J^T diag(rho') J (as IRLS does)
    with the exact gradient. With the true rho'' (scipy's built-in losses) the rows beyond
    1 sigma get a zero weight floored at 1e-16 and their residuals a factor 1e8, which
    stalls LSMR (hundreds of evaluations instead of tens on the benchmark).
    """

    def loss(z: np.ndarray) -> np.ndarray:
        rho = np.empty((3, z.size))
        rho[0] = z
        rho[1] = 1.0
        rho[2] = 0.0
        zr = z[:n_robust]
        if kind == "huber":
            big = zr > 1.0
            sq = np.sqrt(zr[big])
            rho[0, :n_robust][big] = 2.0 * sq - 1.0
            rho[1, :n_robust][big] = 1.0 / sq
        elif kind == "cauchy":
            rho[0, :n_robust] = np.log1p(zr)
            rho[1, :n_robust] = 1.0 / (1.0 + zr)
        return rho

    return loss


def _robust_cost(loss: Callable, r: np.ndarray, f_scale: float) -> float:
    """0.5 * f_scale^2 * sum(rho((r / f_scale)^2)): least_squares' cost of residuals r."""
    return 0.5 * f_scale**2 * float(np.sum(loss((r / f_scale) ** 2)[0]))


# Levenberg damping tried in turn until the reduced camera matrix factors as SPD.
SCHUR_DAMPING = (0.0, 1e-10, 1e-8, 1e-6, 1e-4, 1e-2)


def _factor(s: sp.csc_matrix):
    """Sparse LU of a symmetric positive definite matrix, symmetric ordering, no pivoting.

    (SuperLU's default partial pivoting with MMD on A^T + A takes 50 s on the 30,000
    unknowns of the 10,000-camera benchmark, this 1.3 s.)
    """
    return splu(s, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True})


class _Block:
    """One connected block: Cb cameras, Kb objects, Nb bearing and Nr range observations.

    Parameters x = [3 per camera: d_east, d_north (m), delta (deg)] + [2 per object (m)].
    Residual rows: Nb bearings, Nr ranges, 3 * Cb priors.
    """

    def __init__(self, gps: np.ndarray, cam: np.ndarray, obj: np.ndarray,
                 bearing: np.ndarray, sigma: np.ndarray, rng: np.ndarray, n_cam: int,
                 n_obj: int, settings: RefineSettings) -> None:
        self.gps, self.cam, self.obj = gps, cam, obj
        self.bearing, self.sigma = bearing, sigma
        self.n_cam, self.n_obj = n_cam, n_obj
        self.n_par = 3 * n_cam + 2 * n_obj
        has_r = np.isfinite(rng) & (rng > 0)
        self.r_idx = np.flatnonzero(has_r)
        self.r_val = rng[has_r]
        self.r_sig = settings.range_sigma_frac * self.r_val
        self.s_gps, self.s_head = settings.sigma_gps_m, settings.sigma_heading_deg
        nb, nr = len(cam), len(self.r_idx)
        self.n_robust = nb + nr
        self.n_res = nb + nr + 3 * n_cam
        oc = 3 * n_cam + 2 * obj
        cb = 3 * cam
        b_cols = np.stack([cb, cb + 1, cb + 2, oc, oc + 1], axis=1).ravel()
        r_cols = np.stack([cb[self.r_idx], cb[self.r_idx] + 1, oc[self.r_idx],
                           oc[self.r_idx] + 1], axis=1).ravel()
        p_cols = np.arange(3 * n_cam)
        self.indices = np.concatenate([b_cols, r_cols, p_cols]).astype(np.int32)
        self.indptr = np.concatenate([np.arange(nb + 1) * 5, 5 * nb + np.arange(1, nr + 1) * 4,
                                      5 * nb + 4 * nr + np.arange(1, 3 * n_cam + 1)])
        self.indptr = self.indptr.astype(np.int32)
        prior = np.tile([1.0 / self.s_gps, 1.0 / self.s_gps, 1.0 / self.s_head], n_cam)
        self.prior_data = prior

    def _geometry(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cp = x[: 3 * self.n_cam].reshape(-1, 3)
        op = x[3 * self.n_cam:].reshape(-1, 2)
        d = op[self.obj] - (self.gps[self.cam] + cp[self.cam, :2])
        return cp, op, d

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """Normalised residuals (n_res,)."""
        cp, _, d = self._geometry(x)
        az = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
        rb = _wrap(az - self.bearing - cp[self.cam, 2]) / self.sigma
        dr = d[self.r_idx]
        rr = (np.hypot(dr[:, 0], dr[:, 1]) - self.r_val) / self.r_sig
        pr = cp.ravel() * self.prior_data
        return np.concatenate([rb, rr, pr])

    def jacobian(self, x: np.ndarray) -> sp.csr_matrix:
        """Analytic Jacobian of :meth:`residuals`, sparse (n_res, n_par)."""
        _, _, d = self._geometry(x)
        q = np.maximum(d[:, 0] ** 2 + d[:, 1] ** 2, 1e-12)
        ge = DEG * d[:, 1] / q / self.sigma  # d(residual) / d(object east)
        gn = -DEG * d[:, 0] / q / self.sigma
        b_data = np.stack([-ge, -gn, -1.0 / self.sigma, ge, gn], axis=1).ravel()
        dr = d[self.r_idx]
        dist = np.maximum(np.hypot(dr[:, 0], dr[:, 1]), 1e-6)
        ue = dr[:, 0] / dist / self.r_sig
        un = dr[:, 1] / dist / self.r_sig
        r_data = np.stack([-ue, -un, ue, un], axis=1).ravel()
        data = np.concatenate([b_data, r_data, self.prior_data])
        return sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n_res, self.n_par))

    def sparsity(self) -> sp.csr_matrix:
        """The Jacobian's sparsity pattern (n_res, n_par), ones where it can be non-zero."""
        return sp.csr_matrix((np.ones(len(self.indices)), self.indices, self.indptr),
                             shape=(self.n_res, self.n_par))

    def schur(self, jac: sp.csr_matrix, damping: float = 0.0) -> dict:
        """Objects eliminated from H = J^T J: the pieces the solver and covariance share.

        Returns own (Kb, 2): diagonal of each object's A_k^-1 (inf where A_k is singular);
        bad (Kb,): singular A_k; root (Kb, 2, 2): L_k^-T with A_k = L_k L_k^T (A_k
        regularised by 1e-9 of its trace); y: A^-1 H_oc, sparse (2 Kb, 3 Cb); s: the
        reduced camera matrix S = H_cc - H_co A^-1 H_oc, sparse CSC (3 Cb, 3 Cb).
        damping adds damping * diag(H) to H (Levenberg-Marquardt).
        """
        h = (jac.T @ jac).tocsr()
        if damping:
            h = h + sp.diags(damping * h.diagonal())
        nc = 3 * self.n_cam
        hcc, hco, hoo = h[:nc, :nc], h[:nc, nc:], h[nc:, nc:]
        dg = hoo.diagonal()
        a, dd = dg[0::2], dg[1::2]
        hc = hoo.tocoo()
        upper = (hc.row % 2 == 0) & (hc.col == hc.row + 1)
        b = np.zeros(self.n_obj)
        np.add.at(b, hc.row[upper] // 2, hc.data[upper])
        det = a * dd - b * b
        bad = det <= 1e-12 * np.maximum(a * dd, 1e-300)
        eps = 1e-9 * (a + dd) + 1e-12
        ar, dr = a + eps, dd + eps
        det_r = ar * dr - b * b
        inv_blocks = np.stack([np.stack([dr, -b], 1), np.stack([-b, ar], 1)], 1)
        inv_blocks /= det_r[:, None, None]
        ainv = sp.bsr_matrix((inv_blocks, np.arange(self.n_obj), np.arange(self.n_obj + 1)),
                             shape=(2 * self.n_obj, 2 * self.n_obj)).tocsr()
        own = np.stack([dd, a], axis=1) / np.where(bad, np.nan, det)[:, None]
        own[bad] = np.inf
        l11 = np.sqrt(ar)
        l21 = b / l11
        l22 = np.sqrt(np.maximum(dr - l21**2, 1e-300))
        root = np.zeros((self.n_obj, 2, 2))
        root[:, 0, 0] = 1.0 / l11
        root[:, 0, 1] = -l21 / (l11 * l22)
        root[:, 1, 1] = 1.0 / l22
        y = (ainv @ hco.T).tocsr()
        s = (hcc - hco @ y).tocsc()
        return {"own": own, "bad": bad, "root": root, "y": y, "s": s, "ainv": ainv}

    def _spd_schur(self, jac: sp.csr_matrix) -> tuple[dict, Any]:
        """The Schur pieces of J and an unpivoted LDL^T-style LU of S, damped when needed.

        An object whose rays are nearly parallel has an almost singular A_k, and its huge
        A_k^-1 can leave S numerically indefinite. M only changes variables, so any
        invertible M gives the same least-squares solution: S of H + damping * diag(H) is
        used, damping raised from 0 until the factor is positive definite.
        LinAlgError if even the largest damping fails.
        """
        for damping in SCHUR_DAMPING:
            sch = self.schur(jac, damping=damping)
            try:
                lu = _factor(sch["s"])
            except RuntimeError:  # SuperLU: exactly singular
                continue
            if np.array_equal(lu.perm_r, lu.perm_c) and np.all(lu.U.diagonal() > 0):
                return sch, lu
        raise np.linalg.LinAlgError("reduced camera matrix is not positive definite")

    def change_of_variables(self, x: np.ndarray,
                            weights: np.ndarray | None = None) -> tuple[Callable, Callable]:
        """x - x_ref = M w with M^T J^T W J M = I at x: returns (M, M^T) as functions.

        M = [[Q L^-T D^-1/2, 0], [-A^-1 H_oc Q L^-T D^-1/2, blockdiag(L_k^-T)]], where
        S = Q L D L^T Q^T is a sparse LDL^T of the reduced camera matrix (SuperLU, symmetric
        mode). In w the least-squares problem is near the identity, so each LSMR solve of
        trf takes a few iterations. `weights` (n_res,) scale the Jacobian rows (the robust
        loss's sqrt(rho') at x).
        """
        jac = self.jacobian(x)
        if weights is not None:
            jac = sp.diags(weights) @ jac
        nc = 3 * self.n_cam
        sch, lu = self._spd_schur(jac)
        perm = lu.perm_c
        low = lu.L.tocsc()
        low_t = low.T.tocsr()  # L^T as CSR: spsolve_triangular then solves with L, trans
        inv_sd = 1.0 / np.sqrt(lu.U.diagonal())
        y, root = sch["y"], sch["root"]
        root_t = np.swapaxes(root, 1, 2)

        def cam_apply(w_c: np.ndarray) -> np.ndarray:
            t = spsolve_triangular(low_t, w_c * inv_sd, lower=False, overwrite_A=True,
                                   unit_diagonal=True)
            return t[perm]

        def cam_apply_t(v_c: np.ndarray) -> np.ndarray:
            t = np.empty_like(v_c)
            t[perm] = v_c
            return spsolve_triangular(low, t, lower=True, overwrite_A=True,
                                      unit_diagonal=True) * inv_sd

        def m(w: np.ndarray) -> np.ndarray:
            u = cam_apply(w[:nc])
            wo = w[nc:].reshape(-1, 2)
            xo = np.einsum("kij,kj->ki", root, wo).ravel() - y @ u
            return np.concatenate([u, xo])

        def m_t(v: np.ndarray) -> np.ndarray:
            vo = v[nc:]
            wc = cam_apply_t(v[:nc] - y.T @ vo)
            wo = np.einsum("kij,kj->ki", root_t, vo.reshape(-1, 2)).ravel()
            return np.concatenate([wc, wo])

        return m, m_t

    def gauss_newton(self, x: np.ndarray, settings: RefineSettings,
                     f_scale: float) -> tuple[np.ndarray, int]:
        """Damped Gauss-Newton on the robust cost (IRLS weights rho'), from x.

        Each step solves the normal equations with the objects eliminated (Schur
        complement) and a sparse LU of the reduced camera matrix, so it takes a handful of
        iterations where LSMR inside trf takes hundreds of products per step from GPS
        poses. Returns (x, evaluations).
        """
        loss = _robust(settings.loss, self.n_robust)
        nc = 3 * self.n_cam

        def cost_of(r: np.ndarray) -> float:
            return _robust_cost(loss, r, f_scale)

        r = self.residuals(x)
        cost, lam, nfev = cost_of(r), 1e-4, 1
        for _ in range(settings.max_iterations):
            w = np.sqrt(loss((r / f_scale) ** 2)[1])
            jw = sp.diags(w) @ self.jacobian(x)
            g = jw.T @ (w * r)
            improved = False
            while lam < 1e8:
                sch = self.schur(jw, damping=lam)
                y = sch["y"]
                dc = _factor(sch["s"]).solve(-(g[:nc] - y.T @ g[nc:]))
                do = (-(sch["ainv"] @ g[nc:]) - y @ dc).reshape(-1, 2)
                # An object whose rays disagree can be flung far along them (the bearing
                # cost is flat at infinity under a robust loss): cap each object's step.
                step = np.hypot(do[:, 0], do[:, 1])
                cap = settings.max_object_step_m
                do = (do * np.minimum(1.0, cap / np.maximum(step, 1e-12))[:, None]).ravel()
                x_new = x + np.concatenate([dc, do])
                r_new = self.residuals(x_new)
                c_new = cost_of(r_new)
                nfev += 1
                if c_new < cost:
                    improved = True
                    break
                lam *= 10.0
            if not improved:
                break
            done = cost - c_new < settings.warm_start_ftol * cost
            x, r, cost, lam = x_new, r_new, c_new, max(lam / 10.0, 1e-8)
            if done:
                break
        return x, nfev

    def solve(self, x0: np.ndarray, settings: RefineSettings,
              anneal: bool = True) -> tuple[np.ndarray, float, int]:
        """Robust least squares from x0; returns (x, cost, evaluations).

        With a robust loss and anneal, a first pass uses f_scale = settings.anneal_scale
        (residuals up to that many sigma count as quadratic), the final pass f_scale = 1:
        starting at f_scale 1 from GPS poses, where most residuals are several sigma,
        crawls. With settings.warm_start these passes are damped Gauss-Newton
        (:meth:`gauss_newton`, direct solves) and one least_squares pass at f_scale 1
        finishes. least_squares solves in the variables w of :meth:`change_of_variables`,
        taken at its start (analytic Jacobian; the '2-point' check solves plain x).
        """
        analytic = settings.jacobian == "analytic"
        loss = _robust(settings.loss, self.n_robust)
        scales = [1.0]
        if settings.loss != "linear" and anneal and settings.anneal_scale > 1.0:
            scales = [settings.anneal_scale, 1.0]
        x, cost, nfev = x0, 0.0, 0
        tr = {"atol": settings.lsmr_tol, "btol": settings.lsmr_tol}
        if analytic and settings.warm_start:
            for f_scale in scales:
                x, nf = self.gauss_newton(x, settings, f_scale)
                nfev += nf
            scales = [1.0]
        for f_scale in scales:
            if not analytic:
                res = least_squares(self.residuals, x, jac="2-point",
                                    jac_sparsity=self.sparsity(), method="trf", loss=loss,
                                    f_scale=f_scale, max_nfev=settings.max_iterations,
                                    tr_solver="lsmr", ftol=settings.ftol, tr_options=tr)
                x, cost, nfev = res.x, float(res.cost), nfev + int(res.nfev)
                continue
            r0 = self.residuals(x)
            wts = np.sqrt(loss((r0 / f_scale) ** 2)[1])
            try:
                m, m_t = self.change_of_variables(x, wts)
            except np.linalg.LinAlgError:
                if not (settings.warm_start and nfev):
                    raise
                # The Gauss-Newton passes already converged to ftol; keep their x.
                cost = _robust_cost(loss, r0, f_scale)
                break
            # Start at w = 1 (x = x_ref + M (w - 1) = x): trf's first trust radius is
            # |w0| = sqrt(n) whitened units, the right order (w0 = 0 would give 1).
            one = np.ones(self.n_par)
            x_ref = x - m(one)
            shape = (self.n_res, self.n_par)

            def fun(w: np.ndarray, m=m, x_ref=x_ref) -> np.ndarray:
                return self.residuals(x_ref + m(w))

            def jac(w: np.ndarray, m=m, m_t=m_t, x_ref=x_ref, shape=shape) -> LinearOperator:
                j = self.jacobian(x_ref + m(w))
                jt = j.T.tocsr()
                return LinearOperator(shape, matvec=lambda v: j @ m(np.ravel(v)),
                                      rmatvec=lambda u: m_t(jt @ np.ravel(u)), dtype=float)

            res = least_squares(fun, one, jac=jac, method="trf", loss=loss, f_scale=f_scale,
                                max_nfev=settings.max_iterations, tr_solver="lsmr",
                                ftol=settings.ftol, tr_options=tr)
            x, cost, nfev = x_ref + m(res.x), float(res.cost), nfev + int(res.nfev)
        return x, cost, nfev

    def object_variances(self, x: np.ndarray, settings: RefineSettings,
                         rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """Per-object variances (Kb, 2) m^2 of inv(J^T J) and the UNC_* method used.

        With the objects' 2x2 blocks A_k eliminated, the camera block of inv(J^T J) is
        inv(S), S = H_cc - H_co A^-1 H_oc, and cov_k = A_k^-1 + Y_k inv(S) Y_k^T with
        Y = A^-1 H_oc. Blocks with few cameras invert S densely; larger ones estimate the
        second term from draws x_c ~ N(0, inv(S)) (solves with a sparse LU of S).
        """
        jac = self.jacobian(x)
        sch = self.schur(jac)
        y, s, own = sch["y"], sch["s"], sch["own"]
        nc = 3 * self.n_cam
        if self.n_cam <= settings.dense_covariance_max_cameras:
            sinv = np.linalg.inv(s.toarray())
            term = np.empty(2 * self.n_obj)
            step = max(1, 4_000_000 // max(nc, 1))
            for i in range(0, 2 * self.n_obj, step):
                yi = y[i:i + step]
                term[i:i + step] = np.asarray(yi.multiply(yi @ sinv).sum(axis=1)).ravel()
            method = UNC_DENSE
        else:
            n_s = settings.covariance_samples
            e = rng.standard_normal((jac.shape[0], n_s))
            g = jac.T @ e
            rhs = g[:nc] - y.T @ g[nc:]
            xc = _factor(s).solve(rhs)
            term = np.mean((y @ xc) ** 2, axis=1)
            method = UNC_SAMPLED
        var = own + term.reshape(-1, 2)
        var[sch["bad"]] = np.inf
        # A numerically indefinite S (see _spd_schur) can give a negative variance: such an
        # object's position is not determined to any useful precision.
        var[~(var >= 0.0)] = np.inf
        return var, method


def _components(n_cam: int, cam: np.ndarray, obj: np.ndarray, shared: np.ndarray,
                n_obj: int) -> np.ndarray:
    """Block label per camera over the camera-object graph of shared objects (-1: none)."""
    keep = shared[obj]
    graph = sp.coo_matrix((np.ones(int(keep.sum())), (cam[keep], n_cam + obj[keep])),
                          shape=(n_cam + n_obj, n_cam + n_obj))
    _, labels = connected_components(graph, directed=False)
    has = np.zeros(n_cam, dtype=bool)
    has[cam[keep]] = True
    lab = labels[:n_cam].copy()
    lab[~has] = -1
    return lab


def _check(gps: np.ndarray, cam: np.ndarray, obj: np.ndarray, bearing: np.ndarray,
           sigma: np.ndarray, rng: np.ndarray, init: np.ndarray) -> None:
    n = len(cam)
    if gps.ndim != 2 or gps.shape[1] != 2 or init.ndim != 2 or init.shape[1] != 2:
        raise ValueError("camera GPS and object positions must be (C, 2) and (K, 2) arrays")
    for name, arr in (("object index", obj), ("bearing", bearing), ("bearing sigma", sigma),
                      ("range", rng)):
        if arr.shape != (n,):
            raise ValueError(f"{name} has shape {arr.shape}, expected ({n},)")
    if n and (cam.min() < 0 or cam.max() >= len(gps) or obj.min() < 0
              or obj.max() >= len(init)):
        raise ValueError("camera or object index out of range")
    if not np.all(np.isfinite(bearing)) or not np.all(sigma > 0):
        raise ValueError("bearings must be finite and bearing sigmas positive")


def _solve_all(gps: np.ndarray, cam: np.ndarray, obj: np.ndarray, bearing: np.ndarray,
               sigma: np.ndarray, rng: np.ndarray, use: np.ndarray, cam0: np.ndarray,
               obj0: np.ndarray, settings: RefineSettings, covariance: bool,
               generator: np.random.Generator, anneal: bool = True) -> dict:
    """Solve every block with the observations in `use`, from cam0 (C, 3) and obj0 (K, 2).

    Objects in no block keep their obj0 position (inf uncertainty); cameras in no block
    get zero offsets.
    """
    n_cam, n_obj = len(gps), len(obj0)
    c_u, o_u = cam[use], obj[use]
    pairs = np.unique(np.stack([o_u, c_u], 1), axis=0) if len(c_u) else np.zeros((0, 2), int)
    n_views = np.bincount(pairs[:, 0], minlength=n_obj)
    shared = n_views >= 2
    labels = _components(n_cam, c_u, o_u, shared, n_obj)
    cam_par = np.zeros((n_cam, 3))
    obj_pos = obj0.copy()
    var = np.full((n_obj, 2), np.inf)
    method = np.full(n_obj, UNC_NONE, dtype=np.int8)
    cost, nfev = 0.0, 0
    in_block = shared[o_u]
    order = np.argsort(labels[c_u[in_block]], kind="stable")
    idx_all = np.flatnonzero(use)[in_block][order]
    lab_sorted = labels[cam[idx_all]]
    starts = np.flatnonzero(np.r_[True, lab_sorted[1:] != lab_sorted[:-1]])
    ends = np.r_[starts[1:], len(idx_all)]
    if not len(idx_all):
        starts = ends = np.zeros(0, dtype=int)
    for s0, s1 in zip(starts, ends, strict=True):
        idx = idx_all[s0:s1]
        cams, cam_local = np.unique(cam[idx], return_inverse=True)
        objs, obj_local = np.unique(obj[idx], return_inverse=True)
        block = _Block(gps[cams], cam_local, obj_local, bearing[idx], sigma[idx], rng[idx],
                       len(cams), len(objs), settings)
        x0 = np.concatenate([cam0[cams].ravel(), obj0[objs].ravel()])
        x, c, nf = block.solve(x0, settings, anneal=anneal)
        cost += c
        nfev += nf
        cam_par[cams] = x[: 3 * len(cams)].reshape(-1, 3)
        obj_pos[objs] = x[3 * len(cams):].reshape(-1, 2)
        if covariance:
            v, m = block.object_variances(x, settings, generator)
            var[objs] = v
            method[objs] = m
    return {"cam": cam_par, "obj": obj_pos, "var": var, "method": method,
            "constrained": labels >= 0, "shared": shared, "cost": cost, "nfev": nfev,
            "n_blocks": len(starts), "n_views": n_views}


def _single_view(gps: np.ndarray, cam: np.ndarray, obj: np.ndarray, bearing: np.ndarray,
                 sigma: np.ndarray, rng: np.ndarray, use: np.ndarray, cam_par: np.ndarray,
                 obj_init: np.ndarray, sol: dict, settings: RefineSettings) -> None:
    """Move objects seen by one camera rigidly with it; their camera-fixed uncertainty."""
    single = (sol["n_views"] == 1)
    sel = np.flatnonzero(use & single[obj])
    if not len(sel):
        return
    first = np.full(len(obj_init), -1)
    first[obj[sel[::-1]]] = cam[sel[::-1]]
    ks = np.flatnonzero(single)
    cs = first[ks]
    rel = obj_init[ks] - gps[cs]
    new = gps[cs] + cam_par[cs, :2] + _rotate(rel, cam_par[cs, 2])
    sol["obj"][ks] = new
    # Own 2x2 information of each object with its camera fixed.
    d = new[np.searchsorted(ks, obj[sel])] - (gps[cam[sel]] + cam_par[cam[sel], :2])
    q = np.maximum((d**2).sum(1), 1e-12)
    g = np.stack([DEG * d[:, 1] / q, -DEG * d[:, 0] / q], 1) / sigma[sel, None]
    info = np.zeros((len(ks), 2, 2))
    pos = np.searchsorted(ks, obj[sel])
    np.add.at(info, pos, g[:, :, None] * g[:, None, :])
    has_r = np.isfinite(rng[sel]) & (rng[sel] > 0)
    dist = np.sqrt(q)[has_r]
    u = d[has_r] / dist[:, None] / (settings.range_sigma_frac * rng[sel][has_r])[:, None]
    np.add.at(info, pos[has_r], u[:, :, None] * u[:, None, :])
    det = info[:, 0, 0] * info[:, 1, 1] - info[:, 0, 1] ** 2
    ok = det > 1e-12 * np.maximum(info[:, 0, 0] * info[:, 1, 1], 1e-300)
    own = np.full((len(ks), 2), np.inf)
    own[ok, 0] = info[ok, 1, 1] / det[ok]
    own[ok, 1] = info[ok, 0, 0] / det[ok]
    # Conservative: add the camera's prior (GPS per axis, heading as a lateral error).
    r2 = (rel**2).sum(1)
    extra = settings.sigma_gps_m**2 + 0.5 * r2 * np.radians(settings.sigma_heading_deg) ** 2
    sol["var"][ks] = own + extra[:, None]
    sol["method"][ks] = np.where(ok, UNC_CAMERA_FIXED, UNC_NONE)


def observation_residuals(gps: np.ndarray, camera_shift_m: np.ndarray,
                          heading_shift_deg: np.ndarray, objects: np.ndarray,
                          cam: np.ndarray, obj: np.ndarray, bearing: np.ndarray,
                          sigma: np.ndarray, range_m: np.ndarray,
                          range_sigma_frac: float) -> tuple[np.ndarray, np.ndarray]:
    """Bearing and range residuals (N,) in sigmas of observations at a given solution.

    The range residual is NaN where the observation has no range.
    """
    d = objects[obj] - (gps[cam] + camera_shift_m[cam])
    az = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    rb = _wrap(az - bearing - heading_shift_deg[cam]) / sigma
    with np.errstate(invalid="ignore", divide="ignore"):
        rr = (np.hypot(d[:, 0], d[:, 1]) - range_m) / (range_sigma_frac * range_m)
    rr[~(np.isfinite(range_m) & (range_m > 0))] = np.nan
    return rb, rr


def _observations(gps_m: np.ndarray, obs_camera: np.ndarray, obs_object: np.ndarray,
                  bearing_deg: np.ndarray, bearing_sigma_deg: np.ndarray,
                  objects_m: np.ndarray, range_m: np.ndarray | None
                  ) -> tuple[np.ndarray, ...]:
    """The inputs of refine_cameras as arrays (gps (C, 2), camera, object, bearing, sigma
    (N,), objects (K, 2), range (N,), NaN for none), checked (_check)."""
    gps = np.asarray(gps_m, dtype=float).reshape(-1, 2)
    cam = np.asarray(obs_camera, dtype=np.int64).ravel()
    obj = np.asarray(obs_object, dtype=np.int64).ravel()
    bear = np.asarray(bearing_deg, dtype=float).ravel()
    sig = np.asarray(bearing_sigma_deg, dtype=float).ravel()
    objects = np.asarray(objects_m, dtype=float).reshape(-1, 2)
    rng = (np.full(len(cam), np.nan) if range_m is None
           else np.asarray(range_m, dtype=float).ravel())
    _check(gps, cam, obj, bear, sig, rng, objects)
    return gps, cam, obj, bear, sig, objects, rng


def refine_cameras(gps_m: np.ndarray, obs_camera: np.ndarray, obs_object: np.ndarray,
                   bearing_deg: np.ndarray, bearing_sigma_deg: np.ndarray,
                   objects_m: np.ndarray, range_m: np.ndarray | None = None,
                   settings: RefineSettings | None = None) -> Refinement:
    """Refine camera positions and headings jointly with the objects they see.

    gps_m (C, 2): cameras' GPS (east, north) m; obs_camera, obs_object (N,) int: which
    camera saw which object; bearing_deg (N,): measured azimuth, clockwise from north,
    computed with the GPS heading (a camera's heading offset adds to all its bearings);
    bearing_sigma_deg (N,) > 0; objects_m (K, 2): initial object positions m; range_m
    (N,) m or None: range priors (NaN for none), sigma = range_sigma_frac * range.
    After the first solve, observations beyond the outlier gate are flagged and, with
    settings.second_solve, left out of a second solve started from the first solution.
    """
    settings = settings or RefineSettings()
    gps, cam, obj, bear, sig, init, rng = _observations(
        gps_m, obs_camera, obs_object, bearing_deg, bearing_sigma_deg, objects_m, range_m)
    generator = np.random.default_rng(settings.seed)
    use = np.ones(len(cam), dtype=bool)
    zero = np.zeros((len(gps), 3))
    sol = _solve_all(gps, cam, obj, bear, sig, rng, use, zero, init, settings,
                     not settings.second_solve, generator)
    cost_first = sol["cost"]
    rb, _ = observation_residuals(gps, sol["cam"][:, :2], sol["cam"][:, 2], sol["obj"], cam,
                                  obj, bear, sig, rng, settings.range_sigma_frac)
    # Only observations that were in a solve can be judged (single views fit exactly).
    outlier = (np.abs(rb) > settings.outlier_gate) & sol["shared"][obj]
    nfev, n_blocks = sol["nfev"], sol["n_blocks"]
    if settings.second_solve:
        use = ~outlier
        sol = _solve_all(gps, cam, obj, bear, sig, rng, use, sol["cam"], sol["obj"],
                         settings, True, generator, anneal=False)
        nfev += sol["nfev"]
        n_blocks = sol["n_blocks"]
    cam_par = sol["cam"]
    _single_view(gps, cam, obj, bear, sig, rng, use, cam_par, init, sol, settings)
    rb, rr = observation_residuals(gps, cam_par[:, :2], cam_par[:, 2], sol["obj"], cam, obj,
                                   bear, sig, rng, settings.range_sigma_frac)
    shift = cam_par[:, :2]
    moved = int(np.sum(np.hypot(shift[:, 0], shift[:, 1]) > 4.0 * settings.sigma_gps_m))
    return Refinement(
        camera_shift_m=shift, heading_shift_deg=cam_par[:, 2], object_positions=sol["obj"],
        uncertainty_m=np.sqrt(sol["var"].sum(axis=1)), uncertainty_method=sol["method"],
        residual_sigma=rb, range_residual_sigma=rr, outlier=outlier,
        camera_constrained=sol["constrained"], n_moved_beyond_4sigma=moved,
        n_blocks=n_blocks, n_evaluations=nfev, cost_first=cost_first,
        cost_final=sol["cost"], gps_m=gps)


def object_variance_bound(gps_m: np.ndarray, obs_camera: np.ndarray, obs_object: np.ndarray,
                          bearing_deg: np.ndarray, bearing_sigma_deg: np.ndarray,
                          camera_shift_m: np.ndarray, heading_shift_deg: np.ndarray,
                          objects_m: np.ndarray, range_m: np.ndarray | None = None,
                          settings: RefineSettings | None = None) -> np.ndarray:
    """Per-object variances (K, 2) m² of inv(JᵀJ) of the refinement's model, evaluated at
    the cameras (gps_m + camera_shift_m, heading offsets heading_shift_deg degrees) and
    objects_m (K, 2) given, the priors included, no robust weights.

    At the true cameras and objects, with bearing sigmas (degrees) and
    settings.range_sigma_frac no larger than the observations' noise and the true GPS and
    compass sigmas, their sum per object is the Bayesian Cramér-Rao bound on the mean
    squared radial error of any estimate from these observations (the model is nearly
    linear at street scale). Arguments as refine_cameras; objects no view sees are inf;
    over settings.dense_covariance_max_cameras cameras the camera term is sampled, as the
    refinement's own uncertainty is.
    """
    settings = settings or RefineSettings()
    gps, cam, obj, bear, sig, objects, rng = _observations(
        gps_m, obs_camera, obs_object, bearing_deg, bearing_sigma_deg, objects_m, range_m)
    block = _Block(gps, cam, obj, bear, sig, rng, len(gps), len(objects), settings)
    cam_par = np.column_stack([np.asarray(camera_shift_m, dtype=float).reshape(-1, 2),
                               np.asarray(heading_shift_deg, dtype=float).ravel()])
    x = np.concatenate([cam_par.ravel(), objects.ravel()])
    var, _ = block.object_variances(x, settings, np.random.default_rng(settings.seed))
    var[np.bincount(obj, minlength=len(objects)) == 0] = np.inf
    return var
