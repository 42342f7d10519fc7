"""Vision backends on 640x480 images with the tiny random models of tests/helpers/tiny_models.py.

Per backend, in one process, side by side:
  - pre-processing at the released checkpoints' input sizes (processors are config-only, so no weights are
    needed): ms per 640x480 image for OWLv2 at 960 px (transformers' PIL/scipy path vs our OpenCV port),
    Grounding DINO at 800/1333, SAM at 1024, CLIPSeg at 352 (on the object crop);
  - milliseconds per image in each phase: `pre` (processor: resize/pad/normalise, tokenise, to device),
    `forward` (the model), `post` (boxes to pixels + NMS, or masks to the image + clip), and for sam
    `part_box` (the part detector's whole call); from the backends' own timers, batch size 4;
  - throughput (images/s, one request per image) versus batch size, best of --repeat, and its ratio to
    batch size 1;
  - sam only: a re-prompt round on images already embedded (the embedding cache) vs the same round with
    the cache cleared first.
The models are tiny (32-128 px inputs, 2 layers), so `forward` is far below a real checkpoint's and the
pre/post costs, which scale with the 640x480 input, dominate: read the numbers as the pipeline's overhead
around a model, not as model speed.

    .venv/bin/python tools/bench/bench_vision.py --images 8 --batch-sizes 1,2,4,8 --repeat 3 --threads 1
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from stages.context import RunContext  # noqa: E402
from stages.detect.base import DETECTORS, DetectRequest  # noqa: E402
from stages.segment.base import SEGMENTERS, PartRequest  # noqa: E402
from tests.helpers import tiny_models  # noqa: E402

NAMES = ["mug", "knife", "spoon"]
BOX = (160.0, 120.0, 480.0, 360.0)


def images(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(n)]


def det_requests(imgs):
    return [DetectRequest(im, NAMES, {"rgb_path": f"/bench/{i}.jpg"}) for i, im in enumerate(imgs)]


def seg_requests(imgs, part="handle"):
    return [PartRequest(im, "mug", part, BOX, "grasp", {"rgb_path": f"/bench/{i}.jpg"}) for i, im in enumerate(imgs)]


def build(kind: str, spec: str, batch: int, device: str, **opts):
    reg = DETECTORS if kind == "detector" else SEGMENTERS
    backend = reg.create(spec, batch_size=batch, device=device, **opts)
    backend.setup()
    return backend


def call(kind: str, backend, imgs):
    if kind == "detector":
        return backend.detect(det_requests(imgs))
    if hasattr(backend, "_cache"):
        backend._cache.clear()  # sam: every timed call embeds its images afresh
    return backend.segment(seg_requests(imgs))


def phases(kind, spec, imgs, device, **opts) -> dict[str, float]:
    backend = build(kind, spec, 4, device, **opts)
    call(kind, backend, imgs[:2])  # warm-up
    backend.timings.clear()
    call(kind, backend, imgs)
    return {k: v / len(imgs) for k, v in backend.timings.items()}


def throughput(kind, spec, imgs, device, batches, repeat, **opts) -> dict[int, float]:
    out = {}
    for b in batches:
        backend = build(kind, spec, b, device, **opts)
        call(kind, backend, imgs[:b])
        best = float("inf")
        for _ in range(repeat):
            start = time.perf_counter()
            call(kind, backend, imgs)
            best = min(best, time.perf_counter() - start)
        out[b] = len(imgs) / best
    return out


def sam_reprompt(spec, imgs, device, repeat, **opts) -> tuple[float, float]:
    """ms per request of a second-round call with cached embeddings vs with the cache cleared."""
    seg = build("segmenter", spec, 4, device, **opts)
    seg.segment(seg_requests(imgs))  # round 0 embeds every image
    cached, fresh = float("inf"), float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        seg.segment(seg_requests(imgs, part="body"))
        cached = min(cached, time.perf_counter() - start)
        seg._cache.clear()
        start = time.perf_counter()
        seg.segment(seg_requests(imgs, part="rim"))
        fresh = min(fresh, time.perf_counter() - start)
    return cached * 1000 / len(imgs), fresh * 1000 / len(imgs)


def real_size_pre(imgs, repeat: int) -> list[tuple[str, float]]:
    """ms per 640x480 image of each processor at its released checkpoint's input size."""
    from transformers import (
        GroundingDinoImageProcessorPil,
        Owlv2ImageProcessorPil,
        SamImageProcessorPil,
        ViTImageProcessorPil,
    )

    from stages.detect.owlv2 import owlv2_pixels
    from stages.hf import to_pil

    owl = Owlv2ImageProcessorPil(size={"height": 960, "width": 960})
    gdino, sam = GroundingDinoImageProcessorPil(), SamImageProcessorPil()
    clipseg = ViTImageProcessorPil(size={"height": 352, "width": 352}, image_mean=[0.485, 0.456, 0.406],
                                   image_std=[0.229, 0.224, 0.225])
    x0, y0, x1, y1 = (int(v) for v in BOX)

    def crop(im):
        return to_pil(np.ascontiguousarray(im[y0:y1, x0:x1]))

    cases = [
        ("owlv2 960 (transformers)", lambda im: owl(images=[to_pil(im)], return_tensors="pt")),
        ("owlv2 960 (OpenCV port)", lambda im: owlv2_pixels(im, 960, owl.image_mean, owl.image_std)),
        ("grounding-dino 800/1333", lambda im: gdino(images=[to_pil(im)], return_tensors="pt")),
        ("sam 1024", lambda im: sam(images=[to_pil(im)], return_tensors="pt")),
        ("clipseg 352 (object crop)", lambda im: clipseg(images=[crop(im)], return_tensors="pt")),
    ]
    out = []
    for label, fn in cases:
        fn(imgs[0])
        best = float("inf")
        for _ in range(repeat):
            start = time.perf_counter()
            for im in imgs:
                fn(im)
            best = min(best, time.perf_counter() - start)
        out.append((label, best * 1000 / len(imgs)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=8)
    ap.add_argument("--batch-sizes", default="1,2,4,8")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="cpu, cuda or auto")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    args = ap.parse_args()
    batches = [int(b) for b in args.batch_sizes.split(",")]
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        m = {
            "owlv2": tiny_models.build_owlv2(tmp),
            "owlv2-eager": tiny_models.build_owlv2(tmp, logit_bias=50.0, name="owlv2-eager"),
            "gdino": tiny_models.build_grounding_dino(tmp),
            "sam": tiny_models.build_sam(tmp),
            "clipseg": tiny_models.build_clipseg(tmp),
        }
        imgs = images(args.images, args.seed)
        eager = RunContext(f"owlv2:{m['owlv2-eager']}", make_detector=DETECTORS.create)  # sam's part detector
        backends = [
            ("detector", "owlv2", f"owlv2:{m['owlv2']}", {"threshold": 0.0}),
            ("detector", "grounding-dino", f"grounding-dino:{m['gdino']}", {"threshold": 0.0}),
            ("segmenter", "sam (+ owlv2 part boxes)", f"sam:{m['sam']}", {"context": eager}),
            ("segmenter", "clipseg", f"clipseg:{m['clipseg']}", {}),
        ]
        dev = "cuda" if args.device == "auto" and torch.cuda.is_available() else args.device
        dev = "cpu" if dev == "auto" else dev
        gpu = torch.cuda.get_device_name(0) if dev.startswith("cuda") else "not run on GPU"
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
        print(f"device {dev} ({gpu}); torch {torch.__version__}, {torch.get_num_threads()} threads, "
              f"{os.cpu_count()} CPUs, load average {load:.1f}; "
              f"{args.images} images of 640x480, tiny random models, best of {args.repeat}")
        print()
        print("pre-processing at the released checkpoints' input sizes, ms per 640x480 image:")
        real = real_size_pre(imgs, args.repeat)
        for label, ms in real:
            print(f"  {label:28s} {ms:8.1f}")
        print(f"  OpenCV port vs transformers for owlv2: {real[0][1] / real[1][1]:.1f}x faster")
        print()
        print("tiny models, ms per image (batch size 4):")
        print(f"{'backend':28s} {'pre ms/img':>10s} {'forward':>8s} {'post':>7s} {'part_box':>8s}")
        for kind, label, spec, opts in backends:
            ph = phases(kind, spec, imgs, dev, **opts)
            part = f"{ph['part_box']:8.2f}" if "part_box" in ph else f"{'-':>8s}"
            print(f"{label:28s} {ph.get('pre', 0):10.2f} {ph.get('forward', 0):8.2f} {ph.get('post', 0):7.2f} {part}")
        print()
        head = " ".join(f"{'b=' + str(b):>14s}" for b in batches)
        print(f"{'images/s (x vs b=1)':28s} {head}")
        for kind, label, spec, opts in backends:
            tp = throughput(kind, spec, imgs, dev, batches, args.repeat, **opts)
            cells = " ".join(f"{tp[b]:7.1f} ({tp[b] / tp[batches[0]]:4.2f}x)" for b in batches)
            print(f"{label:28s} {cells}")
        print()
        cached, fresh = sam_reprompt(f"sam:{m['sam']}", imgs, dev, args.repeat, context=eager)
        print(f"sam re-prompt round: {cached:.2f} ms/request with cached embeddings, {fresh:.2f} ms with the cache "
              f"cleared ({fresh / cached:.2f}x)")


if __name__ == "__main__":
    main()
