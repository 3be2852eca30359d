"""Our EfficientDet-style detector against the ``effdet`` package's, side by side (not a test).

Both models: EfficientNet-Lite0 backbone (random init, no download), BiFPN 64 x 3, 3 head
repeats, one class, a 1024x512 (W x H) input, 2 CPU threads. Reports, in one process:
inference latency (median of N after warm-up) of the whole forward and of each part
(backbone, BiFPN, heads, decode + NMS), a training step's time; then peak memory of each
(growth of the RSS high-water mark over one step after a warm-up step, in a fresh child
process per model so one model's heap does not hide the other's).

Run in the bench env (see benchmarks/README.md):
    /work/bench-venv/bin/python benchmarks/detector_vs_effdet.py [--runs 10] [--threads 2]
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import torch

from geograph_cli.model.config import detector_preset
from geograph_cli.model.detector import (
    DetectionDecoder,
    DetectionLoss,
    EfficientDetNet,
    fuse_for_inference,
)

HEIGHT, WIDTH = 512, 1024


def effdet_model(bench: str = "predict") -> torch.nn.Module:
    """effdet's EfficientDet with our default's settings, wrapped for predict or train."""
    from effdet import DetBenchPredict, DetBenchTrain, EfficientDet, get_efficientdet_config

    config = get_efficientdet_config("efficientdet_d0")
    config.update({"backbone_name": "tf_efficientnet_lite0", "image_size": (HEIGHT, WIDTH),
                   "num_classes": 1, "fpn_channels": 64, "fpn_cell_repeats": 3,
                   "box_class_repeats": 3, "act_type": "swish"})
    net = EfficientDet(config, pretrained_backbone=False)
    return DetBenchTrain(net) if bench == "train" else DetBenchPredict(net)


def our_model() -> tuple[EfficientDetNet, object]:
    config = detector_preset("cpu", num_classes=1)
    config = type(config).from_dict({**config.to_dict(), "pretrained": False})
    return EfficientDetNet(config), config


CLOCK: Callable[[], float] = time.perf_counter


def interleaved_median_ms(fns: dict[str, Callable[[], object]], runs: int,
                          warmup: int) -> dict[str, float]:
    """Median time (ms, CLOCK) of each callable, run round-robin so load spikes hit all."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(runs):
        for name, fn in fns.items():
            start = CLOCK()
            fn()
            times[name].append((CLOCK() - start) * 1000.0)
    return {name: statistics.median(t) for name, t in times.items()}


def effdet_decode(bench: torch.nn.Module, raw: tuple, batch: int) -> Callable[[], object]:
    """effdet's own post-processing (top-k + decode + torchvision NMS) on fixed head outputs."""
    from effdet.bench import _batch_detection, _post_process

    def run() -> object:
        cls, box, indices, classes = _post_process(
            raw[0], raw[1], num_levels=bench.num_levels, num_classes=bench.num_classes,
            max_detection_points=bench.max_detection_points)
        return _batch_detection(batch, cls, box, bench.anchors.boxes, indices, classes,
                                max_det_per_image=bench.max_det_per_image)

    return run


def gt_boxes() -> torch.Tensor:
    return torch.tensor([[100.0, 120.0, 180.0, 400.0], [600.0, 200.0, 660.0, 330.0]])


def latency(runs: int, warmup: int, train: bool = True,
            infer: bool = True) -> dict[str, dict[str, float]]:
    torch.manual_seed(0)
    images = torch.randn(1, 3, HEIGHT, WIDTH)
    ours, config = our_model()
    ours.eval()
    fused = fuse_for_inference(ours)
    decoder = DetectionDecoder(config)
    theirs = effdet_model("predict").eval()
    net = theirs.model
    parts: dict[str, dict[str, Callable[[], object]]] = {}
    with torch.inference_mode():
        for name, model in (("ours", ours), ("ours_fused", fused)):
            feats = model.backbone(images)
            pyramid = model.bifpn(feats)
            raw = model(images)
            parts.setdefault("forward", {})[name] = lambda m=model: m(images)
            parts.setdefault("backbone", {})[name] = lambda m=model: m.backbone(images)
            parts.setdefault("bifpn", {})[name] = lambda m=model, f=feats: m.bifpn(f)
            parts.setdefault("heads", {})[name] = lambda m=model, p=pyramid: (
                m.class_head(p), m.box_head(p))
            parts.setdefault("decode_nms", {})[name] = lambda r=raw: decoder(r)
            parts.setdefault("forward_decode", {})[name] = lambda m=model: decoder(m(images))
        feats_e = net.backbone(images)
        # effdet's FPN appends P6, P7 to the list it is given: pass a copy each time.
        pyramid_e = net.fpn(list(feats_e))
        parts["forward"]["effdet"] = lambda: net(images)
        parts["backbone"]["effdet"] = lambda: net.backbone(images)
        parts["bifpn"]["effdet"] = lambda: net.fpn(list(feats_e))
        parts["heads"]["effdet"] = lambda: (net.class_net(pyramid_e), net.box_net(pyramid_e))
        parts["forward_decode"]["effdet"] = lambda: theirs(images)
        parts["decode_nms"]["effdet"] = effdet_decode(theirs, net(images), images.shape[0])
        out: dict[str, dict[str, float]] = {"ours": {}, "ours_fused": {}, "effdet": {}}
        for part, fns in parts.items() if infer else ():
            for name, ms in interleaved_median_ms(fns, runs, warmup).items():
                out[name][part] = ms
            print(f"  {part}: " + ", ".join(f"{n} {out[n][part]:.1f} ms" for n in fns),
                  file=sys.stderr, flush=True)
    if not train:
        return out
    # Training step: forward, loss against two boxes, backward, SGD step.
    ours.train()
    loss_fn = DetectionLoss(config)
    opt = torch.optim.SGD(ours.parameters(), lr=1e-3)

    def our_step() -> None:
        result = loss_fn(ours(images), [gt_boxes()], [torch.tensor([0, 0])])
        opt.zero_grad()
        result.total.backward()
        opt.step()

    bench = effdet_model("train").train()
    opt_e = torch.optim.SGD(bench.parameters(), lr=1e-3)
    target = {"bbox": [gt_boxes()[:, [1, 0, 3, 2]]], "cls": [torch.tensor([1.0, 1.0])]}

    def effdet_step() -> None:
        loss = bench(images, target)["loss"]
        opt_e.zero_grad()
        loss.backward()
        opt_e.step()

    steps = interleaved_median_ms({"ours": our_step, "effdet": effdet_step},
                                  max(3, runs // 2), 1)
    out["ours"]["train_step"], out["effdet"]["train_step"] = steps["ours"], steps["effdet"]
    print(f"  train_step: ours {steps['ours']:.1f} ms, effdet {steps['effdet']:.1f} ms",
          file=sys.stderr, flush=True)
    return out


def status_mib(field: str) -> float:
    """A /proc/self/status memory field (VmRSS, VmHWM) in MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"{field} not in /proc/self/status")


def memory_child(which: str, mode: str) -> None:
    """Print the peak RSS growth (MiB) of one inference or training step of one model."""
    torch.manual_seed(0)
    images = torch.randn(1, 3, HEIGHT, WIDTH)
    if which == "effdet":
        model = effdet_model("train" if mode == "train" else "predict")
        target = {"bbox": [gt_boxes()[:, [1, 0, 3, 2]]], "cls": [torch.tensor([1.0, 1.0])]}

        def step() -> None:
            if mode == "train":
                model(images, target)["loss"].backward()
            else:
                with torch.inference_mode():
                    model(images)
    else:
        net, config = our_model()
        model = net if mode == "train" else fuse_for_inference(net.eval())
        loss_fn, decoder = DetectionLoss(config), DetectionDecoder(config)

        def step() -> None:
            if mode == "train":
                loss_fn(model(images), [gt_boxes()], [torch.tensor([0, 0])]).total.backward()
            else:
                with torch.inference_mode():
                    decoder(model(images))
    model.train(mode == "train")
    step()  # warm-up: libraries and kernels paged in, lazy buffers made
    if mode == "train":
        model.zero_grad(set_to_none=False)  # gradient buffers stay: they are part of a step
    gc.collect()
    base = status_mib("VmRSS")
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset the VmHWM high-water mark to the current RSS
    step()
    print(json.dumps({"peak_growth_mib": status_mib("VmHWM") - base}))


def memory(threads: int) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {"ours": {}, "effdet": {}}
    for which in out:
        for mode in ("infer", "train"):
            # A fixed mmap threshold makes freed tensors leave RSS, so its peak tracks them.
            env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}
            res = subprocess.run(
                [sys.executable, __file__, "--memory-child", which, mode, "--threads",
                 str(threads)], capture_output=True, text=True, check=True, env=env)
            out[which][f"{mode}_peak_mib"] = json.loads(res.stdout.strip().splitlines()[-1])[
                "peak_growth_mib"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--memory-child", nargs=2, metavar=("MODEL", "MODE"))
    parser.add_argument("--cpu-time", action="store_true",
                        help="time with the process CPU clock (robust on a loaded machine; "
                             "use with --threads 1) instead of wall time")
    parser.add_argument("--skip-train", action="store_true", help="inference timings only")
    parser.add_argument("--skip-infer", action="store_true", help="training-step timing only")
    parser.add_argument("--skip-memory", action="store_true", help="no memory children")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    global CLOCK
    CLOCK = time.process_time if args.cpu_time else time.perf_counter
    if args.memory_child:
        memory_child(*args.memory_child)
        return
    times = latency(args.runs, args.warmup, train=not args.skip_train,
                    infer=not args.skip_infer)
    mem = None if args.skip_memory else memory(args.threads)
    clock = "process CPU" if args.cpu_time else "wall"
    print(f"input {WIDTH}x{HEIGHT} (WxH), batch 1, {args.threads} threads, {clock} time, "
          f"median of {args.runs} after {args.warmup} warm-up; torch {torch.__version__}")
    print(f"{'ms':<16}{'ours':>10}{'ours fused':>12}{'effdet':>10}{'effdet/ours':>13}")
    for part in ("backbone", "bifpn", "heads", "forward", "decode_nms", "forward_decode",
                 "train_step"):
        ours = times["ours"].get(part, float("nan"))
        fused = times["ours_fused"].get(part, float("nan"))
        theirs = times["effdet"].get(part, float("nan"))
        best = min(ours, fused) if part != "train_step" else ours
        print(f"{part:<16}{ours:>10.1f}{fused:>12.1f}{theirs:>10.1f}{theirs / best:>13.2f}")
    for key in ("infer_peak_mib", "train_peak_mib") if mem else ():
        ours, theirs = mem["ours"][key], mem["effdet"][key]
        print(f"{key:<16}{ours:>10.0f}{'':>12}{theirs:>10.0f}{theirs / ours:>13.2f}")
    print(json.dumps({"latency_ms": times, "memory_mib": mem}))


if __name__ == "__main__":
    main()
