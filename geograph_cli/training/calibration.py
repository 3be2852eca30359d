"""Platt calibration of the GNN's edge probabilities on validation scenes.

The training graphs hold every positive of a scene but only a sample of its negatives
(graph.NodeCaps), so over a full inference graph the raw edge probabilities run high and
the 0.5 threshold joins detections of different objects (which the re-ID mAP's
contamination rule punishes). Two numbers fix it without touching the network: the
scale a and bias b of p' = sigmoid(a * logit(p) + b), fitted by maximum likelihood
(scipy) on the cross-view candidate pairs of the validation scenes, labelled same object
or not by the detection-to-truth matching of evaluation.scene. They are folded into the
model config's edge_logit_scale / edge_logit_bias, which every inference path applies.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize
from scipy.special import expit, log_expit

from geograph_cli.metrics.reid import SceneEdges
from geograph_cli.model.geograph import GeoGraphConfig

# Too few labelled pairs give a fit worse than none.
MIN_PAIRS_PER_CLASS = 10
EPS = 1e-6


@dataclass(frozen=True)
class PlattFit:
    """p' = sigmoid(scale * logit(p) + bias), fitted on n_pairs pairs (n_same of them the
    same object); identity (1, 0) when there were too few of either kind."""

    scale: float
    bias: float
    n_pairs: int
    n_same: int

    def apply(self, probabilities: np.ndarray) -> np.ndarray:
        """Probabilities (any shape) -> calibrated probabilities (same shape)."""
        return expit(self.scale * probability_logit(probabilities) + self.bias)


def probability_logit(p: np.ndarray) -> np.ndarray:
    """logit(p), p clipped to [EPS, 1 - EPS] so that saturated scores stay finite."""
    q = np.clip(np.asarray(p, dtype=float), EPS, 1.0 - EPS)
    return np.log(q) - np.log1p(-q)


def fit_platt(probabilities: np.ndarray, same: np.ndarray) -> PlattFit:
    """The (scale, bias) minimising the mean cross-entropy of the recalibrated
    probabilities (E,) against the labels same (E,) bool; scale kept in [0.05, 20]."""
    z = probability_logit(np.asarray(probabilities).reshape(-1))
    y = np.asarray(same, dtype=bool).reshape(-1)
    n_same = int(y.sum())
    if n_same < MIN_PAIRS_PER_CLASS or len(y) - n_same < MIN_PAIRS_PER_CLASS:
        return PlattFit(1.0, 0.0, len(y), n_same)

    def loss(ab: np.ndarray) -> tuple[float, np.ndarray]:
        t = ab[0] * z + ab[1]
        nll = -(np.where(y, log_expit(t), log_expit(-t))).mean()
        residual = expit(t) - y  # d nll / d t
        return float(nll), np.array([(residual * z).mean(), residual.mean()])

    fit = minimize(loss, np.array([1.0, 0.0]), jac=True, method="L-BFGS-B",
                   bounds=[(0.05, 20.0), (-20.0, 20.0)])
    return PlattFit(float(fit.x[0]), float(fit.x[1]), len(y), n_same)


def fit_scene_edges(edges: Sequence[SceneEdges]) -> PlattFit:
    """Platt fit on the candidate pairs of scenes (metrics.reid.scene_edges)."""
    if not edges:
        return PlattFit(1.0, 0.0, 0, 0)
    return fit_platt(np.concatenate([e.scores for e in edges]),
                     np.concatenate([e.same_object for e in edges]))


def calibrated_config(config: GeoGraphConfig, fit: PlattFit) -> GeoGraphConfig:
    """config with fit composed onto its current calibration (the fit was made on
    probabilities that already carried it)."""
    return replace(config, edge_logit_scale=fit.scale * config.edge_logit_scale,
                   edge_logit_bias=fit.scale * config.edge_logit_bias + fit.bias)
