"""GeoGraph: detector + re-identification GNN + geo-localisation net, trained jointly.

``GeoGraphModel`` holds the three networks (the detector stays a pure EfficientDetNet).
``geograph_losses`` is one training step's losses on a ``SceneBatch``; ``infer_scenes`` runs
detection -> graph -> edge scores -> clustering -> refined positions per scene.

Node input = BiFPN feature at the anchor's cell (C) || metadata (0, 4 or 5, see
``metadata.py``) || predicted box / image size (4). The predicted box is the decoded box of
the node's anchor and is not detached: the re-ID and geo losses reach the box head, and
through the features every loss reaches the backbone.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np
import torch
from torch import nn

from geograph_cli.clustering.scene import CLUSTER_METHODS, cluster_detections
from geograph_cli.geometry import LocalFrame
from geograph_cli.model.batch import SceneBatch
from geograph_cli.model.boxes import clip_boxes
from geograph_cli.model.config import DetectorConfig
from geograph_cli.model.detector import (
    DetectionDecoder,
    DetectionLoss,
    DetectorOutput,
    EfficientDetNet,
    image_size_of,
)
from geograph_cli.model.geonet import GeoNet, geo_loss, object_positions, refine_positions
from geograph_cli.model.gnn import (
    AGGREGATIONS,
    EDGE_HEADS,
    DenseGNN,
    EdgeClassifier,
    edge_focal_loss,
)
from geograph_cli.model.graph import (
    NodeCaps,
    SceneNodes,
    flatten_pyramid,
    gather_node_features,
    gt_edge_targets,
    pad_edges,
    pad_nodes,
    proposal_nodes,
    select_training_nodes,
)
from geograph_cli.model.metadata import (
    DEFAULT_MIN_DEPRESSION_DEG,
    METADATA_KINDS,
    box_bottom_centre,
    camera_params,
    ground_offsets,
    metadata_dim,
    node_metadata,
    scene_centres,
)

Ground = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]


@dataclass(frozen=True)
class GeoGraphConfig:
    """Everything that defines a GeoGraph model and its losses.

    gnn_*: GNN width, depth, dropout and neighbour aggregation: 'mean' (default) or the
    paper's 'sum', whose activations grow with the node count on a complete graph (about
    N^(layers-1) at init: ~3e4 at 256 nodes), which saturates the edge logits;
    gnn_residual: skip connections around layers 2.. (gnn.DenseGNN);
    edge_head: 'distance' (default), 'bilinear' or 'paper' (additive, see
    gnn.EdgeClassifier); edge_embed_dim: the distance head's embedding width;
    metadata: node encoding 'relative' (default) | 'paper' | 'none'; metric_scale_m divides
    metric node inputs; min_depression_deg clamps the flat-ground projection at the horizon;
    max_*: the training graph's node budget (graph.NodeCaps);
    *_weight: loss weights; edge_focal_*: the edge focal loss, by default alpha 0.5 and
    gamma 0 (balanced cross-entropy);
    edge_logit_scale / edge_logit_bias: Platt calibration applied at inference,
    p = sigmoid(scale * logit + bias), fitted on the validation scenes after each epoch
    (training.calibration): the training graphs sample their negatives, so raw
    probabilities over a scene's full graph are too high, and the 0.5 threshold should
    mean "more likely the same object than not" (docs/design.md);
    geo_hidden / geo_scale_m: geo net width and the unit (metres) of its output and loss;
    cluster / edge_threshold: how inference turns edge scores into objects.
    """

    detector: DetectorConfig = field(default_factory=DetectorConfig)
    gnn_hidden: int = 128
    gnn_layers: int = 3
    gnn_dropout: float = 0.2
    gnn_aggregation: str = "mean"
    gnn_residual: bool = True
    edge_head: str = "distance"
    edge_embed_dim: int = 32
    metadata: str = "relative"
    metric_scale_m: float = 20.0
    min_depression_deg: float = DEFAULT_MIN_DEPRESSION_DEG
    max_pos_per_object_view: int = 4
    max_neg_per_view: int = 16
    max_nodes_per_scene: int = 256
    det_weight: float = 1.0
    reid_weight: float = 1.0
    geo_weight: float = 1.0
    edge_focal_alpha: float = 0.5
    edge_focal_gamma: float = 0.0
    geo_hidden: int = 64
    geo_scale_m: float = 10.0
    cluster: str = "cannot_link"
    edge_threshold: float = 0.5
    edge_logit_scale: float = 1.0
    edge_logit_bias: float = 0.0

    def __post_init__(self) -> None:
        choices = {"gnn_aggregation": AGGREGATIONS, "edge_head": EDGE_HEADS,
                   "metadata": METADATA_KINDS, "cluster": CLUSTER_METHODS}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if min(self.gnn_hidden, self.gnn_layers, self.geo_hidden, self.edge_embed_dim) < 1:
            raise ValueError("gnn_hidden, gnn_layers, geo_hidden and edge_embed_dim must be >= 1")
        if not 0.0 <= self.gnn_dropout < 1.0:
            raise ValueError(f"gnn_dropout must be in [0, 1), got {self.gnn_dropout}")
        if min(self.metric_scale_m, self.geo_scale_m, self.min_depression_deg) <= 0:
            raise ValueError("metric_scale_m, geo_scale_m and min_depression_deg must be > 0")
        if min(self.det_weight, self.reid_weight, self.geo_weight) < 0:
            raise ValueError("loss weights must be >= 0")
        if not 0.0 < self.edge_threshold < 1.0:
            raise ValueError(f"edge_threshold must be in (0, 1), got {self.edge_threshold}")
        if not self.edge_logit_scale > 0:
            raise ValueError(f"edge_logit_scale must be > 0, got {self.edge_logit_scale}")
        NodeCaps(self.max_pos_per_object_view, self.max_neg_per_view, self.max_nodes_per_scene)

    @property
    def node_caps(self) -> NodeCaps:
        return NodeCaps(self.max_pos_per_object_view, self.max_neg_per_view,
                        self.max_nodes_per_scene)

    @property
    def node_dim(self) -> int:
        """Node input width: BiFPN channels + metadata + 4 box values."""
        return self.detector.fpn_channels + metadata_dim(self.metadata) + 4

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict; the detector part is DetectorConfig.to_dict()."""
        data = asdict(self)
        data["detector"] = self.detector.to_dict()
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GeoGraphConfig:
        """Inverse of to_dict; unknown keys raise ValueError."""
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown GeoGraph config keys: {', '.join(sorted(unknown))}")
        values = dict(data)
        if "detector" in values:
            values["detector"] = DetectorConfig.from_dict(values["detector"])
        return cls(**values)


class GeoGraphModel(nn.Module):
    """The detector (EfficientDetNet), the re-ID GNN + edge head, and the geo net."""

    def __init__(self, config: GeoGraphConfig) -> None:
        super().__init__()
        self.config = config
        self.detector = EfficientDetNet(config.detector)
        self.gnn = DenseGNN(config.node_dim, config.gnn_hidden, config.gnn_layers,
                            config.gnn_dropout, config.gnn_aggregation, config.gnn_residual)
        self.edge_head = EdgeClassifier(config.gnn_hidden, config.edge_head,
                                        config.edge_embed_dim)
        self.geonet = GeoNet(config.geo_hidden, config.geo_scale_m)
        self.detection_loss = DetectionLoss(config.detector)

    def forward(self, images: torch.Tensor) -> DetectorOutput:
        """Detection only: (V, 3, H, W) -> DetectorOutput."""
        return self.detector(images)

    def edge_logits(self, node_inputs: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-scene node inputs (n_s, node_dim) -> edge logits (S, N, N), node mask (S, N)."""
        x, mask = pad_nodes(node_inputs)
        return self.edge_head(self.gnn(x, mask)), mask

    def edge_probabilities(self, logits: torch.Tensor) -> torch.Tensor:
        """Edge logits (any shape) -> calibrated same-object probabilities (same shape)."""
        cfg = self.config
        return torch.sigmoid(cfg.edge_logit_scale * logits + cfg.edge_logit_bias)


@dataclass
class NodeGeometry:
    """What the graph and geo net need about n nodes (tensors on the model's device).

    boxes: (n, 4) predicted xyxy model-input pixels; boxes_norm: divided by width/height;
    ground: flat-ground (east, north, azimuth_deg, range_m) of the box bottom centre
    relative to the camera; cam_local: (n, 2) camera position in the scene frame, metres.
    """

    boxes: torch.Tensor
    boxes_norm: torch.Tensor
    ground: Ground
    cam_local: torch.Tensor


def scene_views(batch: SceneBatch) -> list[list[int]]:
    """Global view indices of each scene, in order."""
    view_scene = batch.view_scene.detach().cpu().tolist()
    views: list[list[int]] = [[] for _ in range(batch.num_scenes)]
    for v, s in enumerate(view_scene):
        views[int(s)].append(v)
    return views


def decode_node_boxes(model: GeoGraphModel, output: DetectorOutput, view: torch.Tensor,
                      anchor: torch.Tensor) -> torch.Tensor:
    """Differentiable predicted boxes (n, 4) xyxy model-input pixels of nodes' anchors."""
    image_size = image_size_of(output)
    anchors = model.detection_loss.anchors_for(image_size, output.box_deltas.device).boxes
    deltas = output.box_deltas[view, anchor].float()
    boxes = model.detection_loss.coder.decode(deltas, anchors[anchor])
    return clip_boxes(boxes, image_size)


def node_geometry(model: GeoGraphModel, batch: SceneBatch, view: torch.Tensor,
                  boxes: torch.Tensor) -> NodeGeometry:
    """Project each node's box to the ground with its view's camera; view (n,) on device."""
    cam = camera_params(batch.cameras, boxes.device).index(view)
    size = torch.stack([cam.width, cam.height, cam.width, cam.height], dim=1)
    x, y = box_bottom_centre(boxes)
    ground = ground_offsets(cam, batch.cam_heading_deg.to(boxes.dtype)[view], x, y,
                            batch.cam_height_m.to(boxes.dtype)[view],
                            model.config.min_depression_deg)
    return NodeGeometry(boxes, boxes / size, ground, batch.cam_local.to(boxes.dtype)[view])


def node_inputs(model: GeoGraphModel, batch: SceneBatch, flat: torch.Tensor,
                view: torch.Tensor, anchor: torch.Tensor, geometry: NodeGeometry
                ) -> torch.Tensor:
    """Node input vectors (n, node_dim): anchor-cell feature || metadata || box / size."""
    feats = gather_node_features(flat, view, anchor, model.config.detector.anchors_per_cell)
    return node_inputs_from_features(model, batch, feats, view, geometry)


def node_inputs_from_features(model: GeoGraphModel, batch: SceneBatch, feats: torch.Tensor,
                              view: torch.Tensor, geometry: NodeGeometry) -> torch.Tensor:
    """(n, node_dim) from already gathered node features (n, C) (e.g. cached at map time)."""
    cfg = model.config
    dtype = geometry.boxes.dtype
    centres = scene_centres(batch.cam_local.to(dtype), batch.view_scene, batch.num_scenes)
    cam_offset = geometry.cam_local - centres[batch.view_scene[view]]
    meta = node_metadata(cfg.metadata, cam_offset, batch.cam_heading_deg.to(dtype)[view],
                         geometry.ground, cfg.metric_scale_m)
    return torch.cat([feats.to(dtype), meta.to(dtype), geometry.boxes_norm.to(dtype)], dim=1)


def _scene_graph(model: GeoGraphModel, batch: SceneBatch, output: DetectorOutput,
                 flat: torch.Tensor, nodes: SceneNodes, boxes: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, NodeGeometry]:
    """One scene's node inputs (n, node_dim) and geometry; boxes default to the decoded ones."""
    device = flat.device
    view, anchor = nodes.view.to(device), nodes.anchor.to(device)
    if boxes is None:
        boxes = decode_node_boxes(model, output, view, anchor)
    geometry = node_geometry(model, batch, view, boxes)
    return node_inputs(model, batch, flat, view, anchor, geometry), geometry


def _true_positions(batch: SceneBatch, nodes: SceneNodes, device: torch.device
                    ) -> torch.Tensor:
    """(n, 2) true (east, north) metres of each node's matched object; NaN if none/unknown."""
    truth = torch.full((len(nodes), 2), float("nan"))
    for v in torch.unique(nodes.view).tolist():
        at = (nodes.view == v) & (nodes.gt_index >= 0)
        if bool(at.any()):
            truth[at] = batch.obj_local[v].detach().cpu().float()[nodes.gt_index[at]]
    return truth.to(device)


def geograph_losses(model: GeoGraphModel, batch: SceneBatch,
                    generator: torch.Generator | None = None,
                    output: DetectorOutput | None = None) -> dict[str, torch.Tensor]:
    """Joint losses of one batch: {'det', 'det_cls', 'det_box', 'reid', 'geo', 'total'}.

    det: the detector's focal + box loss (difficult boxes ignored); reid: edge focal loss
    over each scene's training graph (positive + sampled negative anchors) against G_gt;
    geo: MSE (in geo_scale_m units) of the refined positions of positive nodes with a known
    object position. total = det_weight det + reid_weight reid + geo_weight geo.
    output: the detector's output on batch.images when the caller has it (e.g. computed
    once with the detector frozen); by default the detector runs here.
    """
    cfg = model.config
    if output is None:
        output = model.detector(batch.images)
    det = model.detection_loss(output, batch.boxes, batch.labels, ignore=batch.difficult)
    flat = flatten_pyramid(output.features)
    inputs, targets, refined, truths = [], [], [], []
    for views in scene_views(batch):
        nodes = select_training_nodes([det.targets[v].matched_gt for v in views], views,
                                      [batch.instance_ids[v] for v in views], cfg.node_caps,
                                      generator)
        x, geometry = _scene_graph(model, batch, output, flat, nodes)
        inputs.append(x)
        targets.append(gt_edge_targets(nodes.instance).to(flat.device))
        positive = (nodes.gt_index >= 0).to(flat.device)
        refined.append(refine_positions(
            model.geonet, geometry.cam_local[positive],
            tuple(g[positive] for g in geometry.ground),  # type: ignore[arg-type]
            geometry.boxes_norm[positive], cfg.metric_scale_m))
        truths.append(_true_positions(batch, nodes, flat.device)[positive])
    logits, mask = model.edge_logits(inputs)
    reid = edge_focal_loss(logits, pad_edges(targets, mask.shape[1]).to(logits.dtype), mask,
                           cfg.edge_focal_alpha, cfg.edge_focal_gamma)
    geo = geo_loss(torch.cat(refined), torch.cat(truths), cfg.geo_scale_m)
    total = cfg.det_weight * det.total + cfg.reid_weight * reid + cfg.geo_weight * geo
    return {"det": det.total, "det_cls": det.cls_loss, "det_box": det.box_loss,
            "reid": reid, "geo": geo, "total": total}


@dataclass
class SceneResult:
    """Inference output of one scene; d detections, k objects.

    Per detection: view (d,) global view index in the batch, boxes (d, 4) xyxy model-input
    pixels, scores (d,), labels (d,), object_id (d,) 0..k-1, east / north (d,) refined
    position in the scene frame (metres from the scene origin). edge_scores (d, d): the
    GNN's same-object probabilities. Per object: east / north (k,) mean over its
    detections, lat / lon (k,) degrees, n_views (k,) distinct views, score (k,) mean.
    """

    scene: int
    view: np.ndarray
    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    object_id: np.ndarray
    east: np.ndarray
    north: np.ndarray
    edge_scores: np.ndarray
    object_east: np.ndarray
    object_north: np.ndarray
    object_lat: np.ndarray
    object_lon: np.ndarray
    object_views: np.ndarray
    object_score: np.ndarray

    @property
    def num_objects(self) -> int:
        return int(self.object_east.shape[0])


def _object_summary(view: np.ndarray, scores: np.ndarray, object_id: np.ndarray,
                    positions: torch.Tensor, origin: tuple[float, float]
                    ) -> dict[str, np.ndarray]:
    """Per-object mean position (metres and degrees), distinct views and mean score."""
    k = int(object_id.max()) + 1 if object_id.size else 0
    mean, _ = object_positions(positions, torch.as_tensor(object_id, device=positions.device), k)
    mean_np = mean.detach().cpu().double().numpy()
    lat, lon = LocalFrame(*origin).to_geo(mean_np[:, 0], mean_np[:, 1]) if k else (
        np.zeros(0), np.zeros(0))
    n_views = np.array([len(set(view[object_id == j].tolist())) for j in range(k)], dtype=int)
    score = np.array([scores[object_id == j].mean() for j in range(k)], dtype=float)
    return {"object_east": mean_np[:, 0], "object_north": mean_np[:, 1],
            "object_lat": np.asarray(lat, dtype=float), "object_lon": np.asarray(lon, dtype=float),
            "object_views": n_views, "object_score": score}


@torch.no_grad()
def infer_scenes(model: GeoGraphModel, batch: SceneBatch, score_thr: float = 0.3,
                 nms_iou: float = 0.5, edge_thr: float | None = None,
                 cluster: str | None = None, output: DetectorOutput | None = None
                 ) -> list[SceneResult]:
    """Detect, build each scene's graph from the kept proposals, cluster, localise.

    score_thr / nms_iou: detection decoding; edge_thr and cluster ('cc' | 'cannot_link')
    default to the config's. output: the detector's output on batch.images in eval mode,
    when the caller has it already. The model is put in eval mode for the call and restored.
    """
    cfg = model.config
    edge_thr = cfg.edge_threshold if edge_thr is None else edge_thr
    method = cfg.cluster if cluster is None else cluster
    was_training = model.training
    model.eval()
    try:
        if output is None:
            output = model.detector(batch.images)
        detections = DetectionDecoder(cfg.detector, score_threshold=score_thr,
                                      iou_threshold=nms_iou)(output)
        flat = flatten_pyramid(output.features)
        all_views = scene_views(batch)
        graphs = []
        for views in all_views:
            nodes = proposal_nodes(views, [detections[v].anchor_index for v in views])
            boxes = torch.cat([detections[v].boxes for v in views]) if views else \
                flat.new_zeros(0, 4)
            graphs.append((nodes, *_scene_graph(model, batch, output, flat, nodes, boxes)))
        logits, mask = model.edge_logits([x for _, x, _ in graphs])
        probs = model.edge_probabilities(logits)
        return [
            _scene_result(model, batch, s, views, nodes, geometry, detections,
                          probs[s, : len(nodes), : len(nodes)], edge_thr, method)
            for s, (views, (nodes, _, geometry)) in enumerate(zip(all_views, graphs, strict=True))
        ]
    finally:
        model.train(was_training)


def recluster_scene(result: SceneResult, edge_scores: np.ndarray, origin: tuple[float, float],
                    edge_thr: float, method: str) -> SceneResult:
    """The same scene's detections and refined positions under new edge scores (d, d):
    clusters and per-object summaries redone (origin: the scene's lat, lon degrees)."""
    object_id = cluster_detections(edge_scores, result.view, method, edge_thr)
    positions = torch.as_tensor(np.column_stack([result.east, result.north]))
    return replace(result, object_id=object_id, edge_scores=edge_scores,
                   **_object_summary(result.view, result.scores, object_id, positions, origin))


def _scene_result(model: GeoGraphModel, batch: SceneBatch, scene: int, views: list[int],
                  nodes: SceneNodes, geometry: NodeGeometry, detections: list[Any],
                  probs: torch.Tensor, edge_thr: float, method: str) -> SceneResult:
    """Cluster one scene's detections and refine and average their positions."""
    view = nodes.view.numpy()
    scores = torch.cat([detections[v].scores for v in views]).cpu().numpy() if views else \
        np.zeros(0)
    labels = torch.cat([detections[v].labels for v in views]).cpu().numpy() if views else \
        np.zeros(0, dtype=int)
    edge_scores = probs.detach().cpu().double().numpy()
    object_id = cluster_detections(edge_scores, view, method, edge_thr)
    refined = refine_positions(model.geonet, geometry.cam_local, geometry.ground,
                               geometry.boxes_norm, model.config.metric_scale_m)
    origin = tuple(float(v) for v in batch.scene_origin[scene].tolist())
    refined_np = refined.detach().cpu().double().numpy()
    return SceneResult(
        scene=scene, view=view, boxes=geometry.boxes.detach().cpu().numpy(), scores=scores,
        labels=labels, object_id=object_id, east=refined_np[:, 0], north=refined_np[:, 1],
        edge_scores=edge_scores,
        **_object_summary(view, scores, object_id, refined, origin),  # type: ignore[arg-type]
    )
