"""Runtimes for the detector network's forward: torch, ONNX Runtime, OpenVINO.

Every backend is called as ``backend(images)`` with (B, 3, H, W) float32 ImageNet-normalised
images (H, W the model input) and returns the ``DetectorOutput`` the torch network would:
pyramid features, class logits and box deltas as torch tensors on the backend's device, so
decoding, NMS and the anchor-cell features stay in the library, whatever ran the network.

- ``torch``: the BN-folded network (``fuse_for_inference``) under ``torch.inference_mode``,
  in channels-last memory on the CPU (393 -> 236 ms a forward pass at 1024x512 on a
  2-core CPU); always available.
- ``onnxruntime`` and ``openvino``: the ONNX export of the same folded network
  (``export_onnx.cached_detector_onnx``), run with `threads` intra-op threads. ONNX
  Runtime uses its CUDA provider on a CUDA device when that provider is installed;
  OpenVINO runs on the CPU only. OpenVINO compiles one static-shape model per batch size
  it meets (a map run meets at most two: its batch size and the last, shorter batch).

``resolve_backend('auto', device)`` picks the fastest installed for the device
(``FASTEST_FIRST``, from ``benchmarks/backends.py``); naming a runtime that is not
installed is a RunError saying how to install it.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geograph_cli.errors import RunError

from .detector import DetectorOutput, EfficientDetNet, check_input, fuse_for_inference
from .export_onnx import INPUT_NAME, cached_detector_onnx

BACKENDS = ("auto", "torch", "onnxruntime", "openvino")
# Fastest first on the CPU, measured by benchmarks/backends.py (docs/map.md).
FASTEST_FIRST = ("openvino", "onnxruntime", "torch")
# What each backend imports: the runtime, and onnx, which torch's exporter writes with.
_MODULES = {"onnxruntime": ("onnxruntime", "onnx"), "openvino": ("openvino", "onnx")}
# fp32 everywhere by default; bf16 (AMX / AVX512-BF16 CPUs, CUDA) is asked for explicitly.
PRECISIONS = ("fp32", "bf16")
INSTALL_HINT = "pip install 'geograph[fast]'"

DetectorBackend = Callable[[torch.Tensor], DetectorOutput]


def is_installed(backend: str) -> bool:
    """Whether backend's runtime can be imported (torch always)."""
    return all(importlib.util.find_spec(m) is not None for m in _MODULES.get(backend, ()))


def installed_backends() -> list[str]:
    """The installed runtimes, fastest first."""
    return [b for b in FASTEST_FIRST if is_installed(b)]


def _ort_cuda_available() -> bool:
    import onnxruntime as ort

    return "CUDAExecutionProvider" in ort.get_available_providers()


def resolve_backend(name: str, device: torch.device) -> str:
    """'auto' -> the fastest backend installed for device; a named one checked.

    RunError for an unknown name, a runtime that is not installed, or one that cannot run
    on device (OpenVINO on CUDA; ONNX Runtime on CUDA without its CUDA provider).
    """
    if name not in BACKENDS:
        raise RunError(f"--backend {name}: expected one of {', '.join(BACKENDS)}")
    if name == "auto":
        if device.type != "cpu":  # on a GPU only torch and ORT-CUDA run there; torch is sure
            return "torch"
        return installed_backends()[0]
    if not is_installed(name):
        raise RunError(f"--backend {name}: {name} is not installed ({INSTALL_HINT})")
    if device.type != "cpu":
        if name == "openvino":
            raise RunError(f"--backend openvino runs on the CPU only (--device is {device})")
        if name == "onnxruntime" and not _ort_cuda_available():
            raise RunError(f"--backend onnxruntime on {device}: this onnxruntime has no "
                           f"CUDA provider (install onnxruntime-gpu)")
    return name


class TorchBackend:
    """The BN-folded network under inference_mode; channels-last on the CPU.

    autocast: None (float32) or a dtype (torch.float16 / torch.bfloat16) to run the
    convolutions in under torch.autocast on the device; the outputs are float32 again.
    """

    name = "torch"

    def __init__(self, net: EfficientDetNet, device: torch.device,
                 autocast: torch.dtype | None = None) -> None:
        self.device = device
        self.channels_last = device.type == "cpu"
        self.autocast = autocast
        self.net = fuse_for_inference(net).to(device)
        if self.channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)

    @torch.inference_mode()
    def __call__(self, images: torch.Tensor) -> DetectorOutput:
        x = images.to(self.device, non_blocking=True)
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        if self.autocast is None:
            return self.net(x)
        with torch.autocast(self.device.type, dtype=self.autocast):
            out = self.net(x)
        return DetectorOutput([f.float() for f in out.features], out.cls_logits.float(),
                              out.box_deltas.float())


def _as_output(arrays: list[np.ndarray], num_levels: int, device: torch.device
               ) -> DetectorOutput:
    tensors = [torch.from_numpy(np.ascontiguousarray(a)).to(device) for a in arrays]
    return DetectorOutput(tensors[:num_levels], tensors[num_levels], tensors[num_levels + 1])


class OnnxRuntimeBackend:
    """The exported network in an ONNX Runtime session (CPU, or CUDA where installed)."""

    name = "onnxruntime"

    def __init__(self, onnx_path: Path, num_levels: int, threads: int,
                 device: torch.device) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1  # one graph at a time: all threads inside ops
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3  # warnings about unused initialisers are noise here
        # Idle ORT threads would spin and steal the cores from the torch decoding that runs
        # between two forwards (4x slower decoding on 2 cores when they do).
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        providers = (["CUDAExecutionProvider", "CPUExecutionProvider"]
                     if device.type == "cuda" else ["CPUExecutionProvider"])
        try:
            self.session = ort.InferenceSession(str(onnx_path), options, providers=providers)
        except Exception as exc:  # ORT raises its own types for a broken file
            raise RunError(f"{onnx_path}: ONNX Runtime cannot load this file "
                           f"({type(exc).__name__}); delete it to export it again") from None
        self.num_levels = num_levels
        self.device = device

    def __call__(self, images: torch.Tensor) -> DetectorOutput:
        check_input(images)
        x = images.detach().to("cpu", torch.float32).contiguous().numpy()
        return _as_output(self.session.run(None, {INPUT_NAME: x}), self.num_levels,
                          self.device)


class OpenVinoBackend:
    """The exported network compiled by OpenVINO for the CPU, one model per batch size."""

    name = "openvino"

    def __init__(self, onnx_path: Path, num_levels: int, threads: int,
                 precision: str = "f32") -> None:
        import openvino as ov

        self.core = ov.Core()
        try:
            self.model = self.core.read_model(str(onnx_path))
        except Exception as exc:  # OpenVINO raises RuntimeError subclasses of its own
            raise RunError(f"{onnx_path}: OpenVINO cannot read this file "
                           f"({type(exc).__name__}); delete it to export it again") from None
        # OpenVINO computes in bf16 by default on CPUs that have it (AMX, AVX512-BF16):
        # twice as fast, but logits move by ~0.1. f32 keeps torch's outputs; bf16 is asked
        # for explicitly (precision='bf16', benchmarks/backends.py).
        self.config = {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
                       "INFERENCE_PRECISION_HINT": precision}
        self.num_levels = num_levels
        self.requests: dict[tuple[int, ...], Any] = {}

    def _request(self, shape: tuple[int, ...]) -> Any:
        if shape not in self.requests:
            model = self.model.clone()
            model.reshape({INPUT_NAME: list(shape)})
            compiled = self.core.compile_model(model, "CPU", self.config)
            self.requests[shape] = compiled.create_infer_request()
        return self.requests[shape]

    def __call__(self, images: torch.Tensor) -> DetectorOutput:
        check_input(images)
        x = images.detach().to("cpu", torch.float32).contiguous().numpy()
        request = self._request(tuple(x.shape))
        result = request.infer({INPUT_NAME: x})
        # infer() returns views of the request's buffers: copy before the next call.
        arrays = [np.array(result[out]) for out in request.model_outputs]
        return _as_output(arrays, self.num_levels, torch.device("cpu"))


def default_threads() -> int:
    """Every core this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def make_backend(name: str, net: EfficientDetNet, device: torch.device,
                 checkpoint: Path | None = None, threads: int | None = None,
                 cache_dir: Path | None = None,
                 note: Callable[[str], None] | None = None,
                 precision: str = "fp32") -> DetectorBackend:
    """The detector backend `name` (already resolved, not 'auto') for net on device.

    precision: 'fp32', or 'bf16' (torch: autocast; OpenVINO: its bf16 inference; ONNX
    Runtime has no bf16 CPU path: RunError). bf16 changes the outputs (PRECISIONS).

    The ONNX runtimes need the checkpoint file the net came from: its export is cached
    beside it (export_onnx.cached_detector_onnx); note() hears where, and when it is made.
    threads: intra-op threads of the ONNX runtimes (default every core; torch's own are
    set by the caller with torch.set_num_threads).
    """
    if precision not in PRECISIONS:
        raise RunError(f"--precision {precision}: expected one of {', '.join(PRECISIONS)}")
    if name == "onnxruntime" and precision != "fp32":
        raise RunError(f"--precision {precision}: ONNX Runtime runs the detector in fp32 "
                       f"only (use --backend openvino or torch)")
    if name == "torch":
        return TorchBackend(net, device, torch.bfloat16 if precision == "bf16" else None)
    if checkpoint is None:
        raise ValueError(f"backend {name} needs the checkpoint file to cache its export")
    input_hw = tuple(net.config.image_size)
    cached = cached_detector_onnx(net, Path(checkpoint), input_hw,  # type: ignore[arg-type]
                                  cache_dir)
    if note:
        where = " (the checkpoint's folder is read-only: user cache)" if cached.fallback else ""
        verb = "exported the detector to" if cached.exported else "detector ONNX:"
        note(f"{verb} {cached.path}{where}")
    threads = threads or default_threads()
    levels = net.config.num_levels
    if name == "onnxruntime":
        return OnnxRuntimeBackend(cached.path, levels, threads, device)
    if name == "openvino":
        return OpenVinoBackend(cached.path, levels, threads,
                               "bf16" if precision == "bf16" else "f32")
    raise ValueError(f"unknown backend {name!r}")
