"""The detector's forward on every backend side by side, with effdet's eager forward as peer.

Our default detector (``detector_preset("cpu")``: EfficientNet-Lite0, BiFPN 64 x 3, 3 head
repeats, one class, random weights) at 1024x512 and 512x256 (W x H), batch 1 and 4, in one
process with the same threads (--threads, default 2), timings interleaved round-robin
between the variants so load spikes on a shared machine hit all of them; median of --runs
after --warmup. Reports ms per forward (per batch) and the ratio to effdet's.

Variants (each skipped with a note when its package is missing):
  effdet            effdet's EfficientDet, same backbone/BiFPN/heads, eager (the peer)
  torch eager       our network as trained: BatchNorm separate, contiguous memory
  torch             the map's torch backend: BN folded, channels-last, inference_mode
  torch bf16        the same under CPU autocast to bfloat16 (changes the outputs)
  torch compile     torch.compile of the torch backend (--compile; compiling takes minutes)
  onnxruntime       the ONNX export in ONNX Runtime (what `geograph map --backend` runs)
  openvino          the ONNX export in OpenVINO, f32 (what `geograph map --backend` runs)
  openvino bf16     OpenVINO's default on CPUs with AMX/AVX512-BF16 (changes the outputs)

The bf16 rows also print their largest change of the P3 features from f32 torch, in units
of P3's standard deviation (random weights: the heads' outputs barely vary, P3 does).

Run in the bench env (benchmarks/README.md), where effdet, timm and the 'fast' extra are:
    /work/bench-venv/bin/python benchmarks/backends.py --runs 7 --warmup 2 --threads 2
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

from geograph_cli.model.backends import OnnxRuntimeBackend, OpenVinoBackend, TorchBackend
from geograph_cli.model.config import detector_preset
from geograph_cli.model.detector import EfficientDetNet
from geograph_cli.model.export_onnx import export_detector_onnx

sys.path.insert(0, str(Path(__file__).resolve().parent))  # its sibling benchmark scripts
from detector_vs_effdet import interleaved_median_ms  # noqa: E402 - after the path entry

SIZES = {"1024x512": (512, 1024), "512x256": (256, 512)}


def have(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def effdet_net(hw: tuple[int, int]) -> torch.nn.Module:
    """effdet's EfficientDet with our default's settings (the bare network, no decoding)."""
    from effdet import EfficientDet, get_efficientdet_config

    config = get_efficientdet_config("efficientdet_d0")
    config.update({"backbone_name": "tf_efficientnet_lite0", "image_size": hw,
                   "num_classes": 1, "fpn_channels": 64, "fpn_cell_repeats": 3,
                   "box_class_repeats": 3, "act_type": "swish"})
    return EfficientDet(config, pretrained_backbone=False).eval()


def our_net(hw: tuple[int, int]) -> EfficientDetNet:
    config = detector_preset("cpu", num_classes=1, image_size=hw)
    config = type(config).from_dict({**config.to_dict(), "pretrained": False})
    return EfficientDetNet(config).eval()


def variants(hw: tuple[int, int], batch: int, threads: int, folder: Path, compile_: bool
             ) -> tuple[dict[str, Callable[[], object]], dict[str, float], list[str]]:
    """The callables to time, the bf16 variants' max |logit - f32 torch|, skipped notes."""
    torch.manual_seed(0)
    images = torch.randn(batch, 3, *hw)
    net = our_net(hw)
    cpu = torch.device("cpu")
    fns: dict[str, Callable[[], object]] = {}
    notes: list[str] = []
    if have("effdet"):
        peer = effdet_net(hw)
        fns["effdet"] = lambda: torch.inference_mode()(peer)(images)
    else:
        notes.append("effdet: not installed (the bench env has it)")
    fns["torch eager"] = lambda: torch.inference_mode()(net)(images)
    fast = TorchBackend(net, cpu)
    fns["torch"] = lambda: fast(images)
    reference = fast(images).features[0]
    scale = float(reference.std())

    def change(output: object) -> float:  # largest P3 change, in units of P3's spread
        return float((output.features[0].float() - reference).abs().max()) / scale  # type: ignore[attr-defined]

    def bf16() -> object:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return fast(images)

    fns["torch bf16"] = bf16
    diffs = {"torch bf16": change(bf16())}
    if compile_:
        compiled = torch.compile(fast.net)
        x = images.contiguous(memory_format=torch.channels_last)
        start = time.perf_counter()
        with torch.inference_mode():
            compiled(x)
        notes.append(f"torch compile: first call (compiling) {time.perf_counter() - start:.0f} s")
        fns["torch compile"] = lambda: torch.inference_mode()(compiled)(x)
    onnx_path = folder / f"det_{hw[0]}x{hw[1]}.onnx"
    if (have("onnxruntime") or have("openvino")) and not onnx_path.exists():
        export_detector_onnx(net, onnx_path, hw)
    if have("onnxruntime"):
        ort = OnnxRuntimeBackend(onnx_path, net.config.num_levels, threads, cpu)
        fns["onnxruntime"] = lambda: ort(images)
    else:
        notes.append("onnxruntime: not installed")
    if have("openvino"):
        ov32 = OpenVinoBackend(onnx_path, net.config.num_levels, threads, "f32")
        ov16 = OpenVinoBackend(onnx_path, net.config.num_levels, threads, "bf16")
        fns["openvino"] = lambda: ov32(images)
        fns["openvino bf16"] = lambda: ov16(images)
        diffs["openvino bf16"] = change(ov16(images))
    else:
        notes.append("openvino: not installed")
    return fns, diffs, notes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--batches", nargs="+", type=int, default=[1, 4])
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, median of {args.runs} runs "
          f"after {args.warmup}; ms per batch (ratio to effdet)", flush=True)
    with tempfile.TemporaryDirectory(prefix="backends.") as tmp:
        for size in args.sizes:
            for batch in args.batches:
                fns, diffs, notes = variants(SIZES[size], batch, args.threads, Path(tmp),
                                             args.compile)
                ms = interleaved_median_ms(fns, args.runs, args.warmup)
                peer = ms.get("effdet")
                print(f"\n{size}, batch {batch}")
                for name, value in ms.items():
                    ratio = f"{value / peer:5.2f}x" if peer else "  -  "
                    extra = (f"   max |P3 - f32| {diffs[name]:.3f} sd" if name in diffs
                             else "")
                    print(f"  {name:<14} {value:8.1f} ms  {ratio}  "
                          f"{value / batch:7.1f} ms/image{extra}")
                for note in notes:
                    print(f"  ({note})")
                sys.stdout.flush()


if __name__ == "__main__":
    main()
