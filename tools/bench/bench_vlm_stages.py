"""Real-size VLM backends: the bare model's images/s against the same backend inside `oval label`.

No checkpoint can be downloaded here, but compute does not depend on weight values, so each model is built
at its published size from its config class with random weights, saved with save_pretrained, and loaded
through the spec a user writes (`owlv2:<dir>` ...):

  owlv2           google/owlv2-base-patch16-ensemble: CLIP ViT-B/16 at 960 px (3,600 patches), text 512 x 12
  grounding-dino  IDEA-Research/grounding-dino-tiny: Swin-T (96, [2, 2, 6, 2]), BERT-base text, d_model 256,
                  6 + 6 layers, 900 queries; images resized to 800 / 1333
  sam             facebook/sam-vit-base: ViT-B image encoder at 1024 px, the prompt encoder and mask decoder
  clipseg         CIDAS/clipseg-rd64-refined: CLIP ViT-B/16 at 352 px, text 512 x 12, reduce dim 64,
                  the refined (complex) transposed convolution

Tokenizers come from small vocab files (tests/helpers/tiny_models.py); the text encoders keep their real
width, depth and embedding tables, and OWLv2 pads every query to its 16 tokens as the real processor does.

Per backend, on the same synthesized UMD-layout images (`oval synth umd`, 640x480):
  inside  `oval label` in a subprocess (its own local Ray, --workers actors) with the backend as detector (gt
          segmenter) or segmenter (gt detector), table:builtin grounding, max_reprompts 0, grasps off. The
          stage's own time is the sum of the records' stage_ms; wall is run.json's this_run.wall_s (it includes
          the actor start and the model load, so it is far below the stage figure for a handful of images).
  bare    in a fresh process of its own (as `oval label` is; same environment, same torch threads, both at
          normal priority: the inside run gets RAY_worker_niceness=0, since Ray starts workers at nice 15),
          the same backend object's processor and model, no Ray, no pipeline: the backend's own
          preprocessing calls (OWLv2's OpenCV resize, the processors, the tokenizer) and the model's forward at
          the backend's batch size, on images already decoded, on exactly the work the run did (one request per
          image for a detector; for a segmenter one whole-object request per object box, as the segment stage's
          whole-object check makes, and one per part tried),
          timed cold, as the run's actor meets its first batch cold (the ratio's figure), then once more
          warm (printed beside it: the steady state a long run reaches). --repeat N interleaves N inside
          runs with N bare passes and
          keeps the best of each (the machine's load changes under both). sam's part boxes come from a tiny
          OWLv2 (32 px) inside the run; bare runs SAM alone, with the object box as the prompt.
images/s = images / seconds; ratio = inside (stage_ms) / bare (pre + forward). Goal: >= 0.90.
Both sides run torch with --threads threads (the subprocess gets OMP_NUM_THREADS; without it Ray gives
an actor with num_cpus 0.5 one thread).

    .venv/bin/python tools/bench/bench_vlm_stages.py --images 8 --backends owlv2,grounding-dino,sam,clipseg
    .venv/bin/python tools/bench/bench_vlm_stages.py --device cuda --dtype fp16    # on a GPU machine
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from pipeline.ray_runtime import worker_env  # noqa: E402
from stages.context import RunContext  # noqa: E402
from stages.detect.base import DETECTORS, DetectRequest  # noqa: E402
from stages.segment.base import OBJECT_PART, SEGMENTERS, PartRequest  # noqa: E402
from storage.datafiles import load_rgb  # noqa: E402
from storage.run_folder import read_records  # noqa: E402
from tests.helpers import tiny_models  # noqa: E402

BACKENDS = ("owlv2", "grounding-dino", "sam", "clipseg")
KIND = {"owlv2": "detector", "grounding-dino": "detector", "sam": "segmenter", "clipseg": "segmenter"}


# -- real-size models ---------------------------------------------------------------------------------


def build_owlv2(root: Path) -> Path:
    from transformers import Owlv2Config, Owlv2ForObjectDetection, Owlv2ImageProcessorPil, Owlv2Processor

    path = root / "owlv2"
    path.mkdir(parents=True)
    tok, _ = tiny_models._clip_tokenizer(path, max_length=16)
    cfg = Owlv2Config(
        text_config=dict(vocab_size=49408, hidden_size=512, intermediate_size=2048, num_hidden_layers=12,
                         num_attention_heads=8, max_position_embeddings=16, bos_token_id=tok.bos_token_id,
                         eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id),
        vision_config=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                           image_size=960, patch_size=16),
        projection_dim=512,
    )
    Owlv2ForObjectDetection(cfg).eval().save_pretrained(path)
    improc = Owlv2ImageProcessorPil(size={"height": 960, "width": 960})
    Owlv2Processor(image_processor=improc, tokenizer=tok).save_pretrained(path)
    return path


def build_grounding_dino(root: Path) -> Path:
    from transformers import (
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessorPil,
        GroundingDinoProcessor,
        SwinConfig,
    )

    path = root / "grounding-dino"
    path.mkdir(parents=True)
    vocab_file = tiny_models._bert_vocab_file(path)
    vocab = {t: i for i, t in enumerate(vocab_file.read_text().splitlines())}
    tok = BertTokenizer(vocab=vocab, model_max_length=256)
    swin = SwinConfig(embed_dim=96, depths=[2, 2, 6, 2], num_heads=[3, 6, 12, 24], window_size=7,
                      out_indices=[2, 3, 4])
    cfg = GroundingDinoConfig(backbone_config=swin, d_model=256, encoder_layers=6, decoder_layers=6,
                              num_queries=900, max_text_len=256, num_feature_levels=4,
                              text_config=dict(model_type="bert", vocab_size=30522))
    GroundingDinoForObjectDetection(cfg).eval().save_pretrained(path)
    improc = GroundingDinoImageProcessorPil(size={"shortest_edge": 800, "longest_edge": 1333})
    GroundingDinoProcessor(image_processor=improc, tokenizer=tok).save_pretrained(path)
    return path


def build_sam(root: Path) -> Path:
    from transformers import SamConfig, SamImageProcessorPil, SamModel, SamProcessor

    path = root / "sam"
    path.mkdir(parents=True)
    SamModel(SamConfig()).eval().save_pretrained(path)  # SamConfig's defaults are ViT-B at 1024
    SamProcessor(image_processor=SamImageProcessorPil()).save_pretrained(path)
    return path


def build_clipseg(root: Path) -> Path:
    from transformers import CLIPSegConfig, CLIPSegForImageSegmentation, CLIPSegProcessor, ViTImageProcessorPil

    path = root / "clipseg"
    path.mkdir(parents=True)
    tok, _ = tiny_models._clip_tokenizer(path, max_length=77)
    cfg = CLIPSegConfig(
        text_config=dict(vocab_size=49408, hidden_size=512, intermediate_size=2048, num_hidden_layers=12,
                         num_attention_heads=8, max_position_embeddings=77, bos_token_id=tok.bos_token_id,
                         eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id),
        vision_config=dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                           image_size=224, patch_size=16),
        projection_dim=512, reduce_dim=64, extract_layers=[3, 6, 9], use_complex_transposed_convolution=True,
    )
    CLIPSegForImageSegmentation(cfg).eval().save_pretrained(path)
    improc = ViTImageProcessorPil(size={"height": 352, "width": 352}, image_mean=[0.485, 0.456, 0.406],
                                  image_std=[0.229, 0.224, 0.225])
    CLIPSegProcessor(image_processor=improc, tokenizer=tok).save_pretrained(path)
    return path


BUILD = {"owlv2": build_owlv2, "grounding-dino": build_grounding_dino, "sam": build_sam, "clipseg": build_clipseg}


def build_in_subprocess(backend: str, root: Path) -> Path:
    """Build and save a model in a child process, so the timing process's heap never held a second copy."""
    code = ("import sys; from pathlib import Path; from tools.bench.bench_vlm_stages import BUILD; "
            "print(BUILD[sys.argv[1]](Path(sys.argv[2])))")
    proc = subprocess.run([sys.executable, "-c", code, backend, str(root)], cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, check=True)
    return Path(proc.stdout.strip().splitlines()[-1])


def param_count(path: Path) -> float:
    """Millions of parameters in the saved safetensors files (read from their headers)."""
    total = 0
    for f in path.glob("*.safetensors"):
        with open(f, "rb") as fh:
            n = int.from_bytes(fh.read(8), "little")
            header = json.loads(fh.read(n))
        total += sum(int(np.prod(v["shape"])) for k, v in header.items() if k != "__metadata__")
    return total / 1e6


def synth_corpus(work: Path, images: int, seed: int) -> Path:
    """UMD-layout frames and their manifest, made in a subprocess, so the process that times the bare model
    never loads the renderer (open3d) or its thread pools."""
    code = ("import sys; from pathlib import Path; from tests.helpers.umd_data import make_umd; "
            "print(make_umd(Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]))[1])")
    proc = subprocess.run([sys.executable, "-c", code, str(work), str(images), str(seed)], cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, check=True)
    return Path(proc.stdout.strip().splitlines()[-1])


# -- inside `oval label` ------------------------------------------------------------------------------


def run_config(backend: str, spec: str, args: argparse.Namespace, part_detector: str | None) -> str:
    opts = f'device = "{args.device}"\ndtype = "{args.dtype}"\nbatch_size = {args.batch_size}\n'
    if KIND[backend] == "detector":
        det, seg = f'backend = "{spec}"\n{opts}', 'backend = "gt"\n'
    else:
        det, seg = 'backend = "gt"\n', f'backend = "{spec}"\n{opts}'
        if part_detector:
            seg += f'part_detector = "{part_detector}"\n'
    return (f"[detector]\n{det}\n[segmenter]\n{seg}\n"
            '[grounding]\nbackend = "table:builtin"\nmax_reprompts = 0\n\n[grasp]\nbackend = "none"\n\n'
            f"[run]\nworkers = {args.workers}\nbatch_size = {args.batch_size}\nprogress = false\n")


def run_inside(backend: str, spec: str, manifest: Path, work: Path, args, part_detector: str | None) -> dict:
    work.mkdir(parents=True, exist_ok=True)
    cfg = work / f"{backend}.toml"
    cfg.write_text(run_config(backend, spec, args, part_detector))
    out = work / f"out-{backend}"
    env = _same_env(args)
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "label", str(manifest), "-o", str(out), "-c", str(cfg),
                           "--no-progress"], cwd=ROOT, env=env, capture_output=True, text=True)
    total = time.perf_counter() - start
    if proc.returncode != 0:
        raise SystemExit(f"error: oval label with {spec} failed:\n{proc.stderr[-3000:]}")
    summary = json.loads((out / "run.json").read_text())
    recs = read_records(out).to_pylist()
    stage = "detect" if KIND[backend] == "detector" else "segment"
    stage_s = sum((r["stage_ms"] or {}).get(stage, 0.0) for r in recs) / 1000.0
    statuses: dict[str, int] = {}
    for r in recs:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {"out": out, "records": recs, "stage_s": stage_s, "wall_s": float(summary["this_run"]["wall_s"]),
            "process_s": total, "statuses": statuses}


# -- bare: the backend's own preprocessing and the model, no pipeline -----------------------------------


@dataclass
class Bare:
    pre_s: float
    forward_s: float
    images: int = 0
    requests: int = 0
    warm_s: float = 0.0  # the same pass again, every kernel and allocation warm


def bare_child(backend: str, spec: str, out: str, options: dict) -> None:
    """The bare pass in a process of its own (started like `oval label`, with the same environment): the
    requests the run in `out` made, on its images decoded here. Prints one JSON line."""
    import torch

    torch.set_num_threads(int(options["threads"]))
    args = argparse.Namespace(**options)
    recs = read_records(out).to_pylist()
    images = {p: load_rgb(p) for p in {r["rgb_path"] for r in recs}}
    requests = workload(backend, recs, images)
    model = load_bare(backend, spec, args, options.get("part_detector"))
    bare = bare_pass(backend, model, requests, args.device)  # cold, as the run's actor is on its first batch
    warm = bare_pass(backend, model, requests, args.device)
    print(json.dumps({"pre_s": bare.pre_s, "forward_s": bare.forward_s, "images": len(images),
                      "warm_s": warm.pre_s + warm.forward_s,
                      "requests": len(requests), "threads": torch.get_num_threads(), "nice": os.nice(0)}))


def bare_in_subprocess(backend: str, spec: str, out: Path, args, part_detector: str | None) -> Bare:
    """A fresh process, as `oval label` is one: neither side inherits the other's heap or thread pools."""
    options = {"device": args.device, "dtype": args.dtype, "batch_size": args.batch_size, "threads": args.threads,
               "part_detector": part_detector}
    code = ("import json, sys; from tools.bench.bench_vlm_stages import bare_child; "
            "bare_child(sys.argv[1], sys.argv[2], sys.argv[3], json.loads(sys.argv[4]))")
    proc = subprocess.run([sys.executable, "-c", code, backend, spec, str(out), json.dumps(options)], cwd=ROOT,
                          env=_same_env(args), capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"error: the bare pass of {spec} failed:\n{proc.stderr[-3000:]}")
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    return Bare(got["pre_s"], got["forward_s"], got["images"], got["requests"], got["warm_s"])


def _same_env(args) -> dict[str, str]:
    """Both sides: the worktree on the path, `--threads` torch threads, normal priority (Ray starts its
    workers at nice 15 unless RAY_worker_niceness says otherwise: on a busy machine that alone decides), and
    the malloc settings `oval label` gives its Ray workers (pipeline/ray_runtime.py:worker_env), so that the
    bare process allocates as the stage actors do."""
    return {**os.environ, **worker_env(), "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": str(args.threads),
            "RAY_worker_niceness": "0"}


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        import torch

        torch.cuda.synchronize()


class Clock:
    def __init__(self, device: str):
        self.device, self.pre, self.forward = device, 0.0, 0.0

    def add(self, phase: str, start: float) -> float:
        _sync(self.device)
        now = time.perf_counter()
        setattr(self, phase, getattr(self, phase) + now - start)
        return now


def bare_owlv2(det, requests: list[DetectRequest], clock: Clock) -> None:
    import torch

    from stages.hf import chunks

    for batch in chunks(requests, int(det.opts["batch_size"])):
        t = time.perf_counter()
        inputs = dict(det.processor(text=[det.texts(r.names) for r in batch], return_tensors="pt", truncation=True))
        inputs["pixel_values"] = det.pixel_values(batch)
        inputs = {k: v.to(det.device) for k, v in inputs.items()}
        inputs["pixel_values"] = inputs["pixel_values"].to(getattr(torch, det.dtype))
        t = clock.add("pre", t)
        with torch.inference_mode():
            out = det.model(**inputs)
            out.logits.float().cpu(), out.pred_boxes.float().cpu()
        clock.add("forward", t)


def bare_grounding_dino(det, requests: list[DetectRequest], clock: Clock) -> None:
    import torch

    from stages.detect.grounding_dino import caption
    from stages.hf import chunks, to_pil

    work = [(r, g) for r in requests for g in det.captions(list(r.names))]
    for batch in chunks(work, int(det.opts["batch_size"])):
        t = time.perf_counter()
        texts = [caption([det.phrase(n) for n in names])[0] for _, names in batch]
        inputs = det.processor(images=[to_pil(r.image) for r, _ in batch], text=texts, padding=True,
                               return_tensors="pt")
        det.processor.tokenizer(texts, padding=True, return_offsets_mapping=True)
        inputs = {k: v.to(det.device) for k, v in inputs.items()}
        inputs["pixel_values"] = inputs["pixel_values"].to(getattr(torch, det.dtype))
        t = clock.add("pre", t)
        with torch.inference_mode():
            out = det.model(**inputs)
            out.logits.float().cpu(), out.pred_boxes.float().cpu()
        clock.add("forward", t)


def bare_sam(seg, requests: list[PartRequest], clock: Clock) -> None:
    """Embed each image once (batch_size per pass), then one mask-decoder pass per image with its boxes."""
    import torch

    from stages.hf import chunks, to_pil

    by_image: dict[str, list[PartRequest]] = {}
    for r in requests:
        by_image.setdefault(r.row["rgb_path"], []).append(r)
    keys = list(by_image)
    for batch in chunks(keys, int(seg.opts["batch_size"])):
        t = time.perf_counter()
        pre = seg.processor(images=[to_pil(by_image[k][0].image) for k in batch], return_tensors="pt")
        pix = pre["pixel_values"].to(seg.device, getattr(torch, seg.dtype))
        t = clock.add("pre", t)
        with torch.inference_mode():
            emb = seg.model.get_image_embeddings(pix)
            for j, k in enumerate(batch):
                orig, resized = pre["original_sizes"][j].tolist(), pre["reshaped_input_sizes"][j].tolist()
                scale = np.array([resized[1] / orig[1], resized[0] / orig[0]] * 2)
                boxes = np.stack([np.asarray(r.object_box) for r in by_image[k]]) * scale
                b = torch.tensor(boxes, dtype=emb.dtype, device=seg.device)[None]
                out = seg.model(image_embeddings=emb[j : j + 1], input_boxes=b, multimask_output=False)
                out.pred_masks.float().cpu(), out.iou_scores.float().cpu()
        clock.add("forward", t)


def bare_clipseg(seg, requests: list[PartRequest], clock: Clock) -> None:
    import torch

    from stages.hf import chunks, to_pil

    for batch in chunks(requests, int(seg.opts["batch_size"])):
        t = time.perf_counter()
        crops = [to_pil(np.ascontiguousarray(r.image[y0:y1, x0:x1]))
                 for r, (x0, y0, x1, y1) in ((r, seg.window(r)) for r in batch)]
        inputs = seg.processor(text=[seg.prompt(r) for r in batch], images=crops, padding=True, return_tensors="pt")
        inputs = {k: v.to(seg.device) for k, v in inputs.items()}
        inputs["pixel_values"] = inputs["pixel_values"].to(getattr(torch, seg.dtype))
        t = clock.add("pre", t)
        with torch.inference_mode():
            torch.sigmoid(seg.model(**inputs).logits.float()).cpu()
        clock.add("forward", t)


BARE = {"owlv2": bare_owlv2, "grounding-dino": bare_grounding_dino, "sam": bare_sam, "clipseg": bare_clipseg}


def workload(backend: str, records: list[dict], images: dict[str, np.ndarray]) -> list:
    """The requests the run made: one per image for a detector; for a segmenter one whole-object request per
    (image, object, box) (the whole-object check, stages/segment/stage.py:_object_masks) and one per part
    tried."""
    if KIND[backend] == "detector":
        seen: dict[str, DetectRequest] = {}
        for r in records:
            if r["item_id"] not in seen:
                image = images[r["rgb_path"]]
                seen[r["item_id"]] = DetectRequest(image, list(r["objects"]), {"rgb_path": r["rgb_path"]})
        return list(seen.values())
    out = []
    objects = {}  # the segment stage's whole-object request: one per (image, object, box), before the parts
    for r in records:
        if r["object_box"] is not None:
            key = (r["rgb_path"], r["object_label"], tuple(r["object_box"]))
            objects.setdefault(key, PartRequest(images[key[0]], key[1] or "", OBJECT_PART, key[2], r["task"],
                                                {"rgb_path": key[0]}))
    out.extend(objects.values())
    for r in records:
        if r["object_box"] is None:
            continue
        for part in r["parts_tried"] or []:
            out.append(PartRequest(images[r["rgb_path"]], r["object_label"], part, tuple(r["object_box"]), r["task"],
                                   {"rgb_path": r["rgb_path"]}))
    return out


def load_bare(backend: str, spec: str, args, part_detector: str | None) -> Any:
    """The backend object, set up (its processor and model are what bare uses); not warmed up."""
    opts: dict[str, Any] = {"device": args.device, "dtype": args.dtype, "batch_size": args.batch_size}
    if backend == "sam":
        opts["part_detector"] = part_detector  # constructed (and loaded) but not used by the bare loop
    reg = DETECTORS if KIND[backend] == "detector" else SEGMENTERS
    model = reg.create(spec, context=RunContext(make_detector=DETECTORS.create), **opts)
    model.setup()
    return model


def bare_pass(backend: str, model: Any, requests: list, device: str) -> Bare:
    clock = Clock(device)
    BARE[backend](model, requests, clock)
    return Bare(clock.pre, clock.forward)


# -- main ---------------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=8, help="synthesized UMD frames (one object each)")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    ap.add_argument("--dtype", default="fp32", choices=["fp32", "fp16", "bf16"])
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch CPU threads, both sides")
    ap.add_argument("--batch-size", type=int, default=4, help="the backend's batch_size (its default: 4)")
    ap.add_argument("--workers", type=int, default=1, help="actors per stage inside `oval label`")
    ap.add_argument("--repeat", type=int, default=2, help="interleaved inside runs and bare passes (best of each)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="keep the models, data and runs in this folder")
    args = ap.parse_args()
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    unknown = [b for b in backends if b not in BACKENDS]
    if unknown or args.images < 1:
        print(f"error: unknown backend(s) {unknown}; known: {', '.join(BACKENDS)}" if unknown
              else "error: --images must be >= 1", file=sys.stderr)
        raise SystemExit(2)

    import torch
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("error: --device cuda but torch sees no CUDA device", file=sys.stderr)
        raise SystemExit(2)
    work = Path(tempfile.mkdtemp(prefix="oval-vlm-bench-", dir=args.keep))
    try:
        manifest = synth_corpus(work, args.images, args.seed)
        tiny = tiny_models.build_owlv2(work / "tiny", logit_bias=50.0, name="owlv2-eager")  # sam's part boxes
        part_detector = f"owlv2:{tiny}"
        gpu = torch.cuda.get_device_name(0) if args.device == "cuda" else "no GPU used"
        load = os.getloadavg()[0]
        print(f"device {args.device} ({gpu}), dtype {args.dtype}; torch {torch.__version__}, {args.threads} threads, "
              f"{os.cpu_count()} CPUs, load average {load:.1f} at start; {args.images} UMD frames 640x480, "
              f"batch size {args.batch_size}, {args.workers} actor(s)", flush=True)
        rows = []
        for backend in backends:
            t0 = time.perf_counter()
            path = build_in_subprocess(backend, work / "models")
            spec = f"{backend}:{path}"
            built = time.perf_counter() - t0
            insides, bares = [], []
            for i in range(args.repeat):  # interleaved, so a change in the machine's load hits both sides
                insides.append(run_inside(backend, spec, manifest, work / str(i), args,
                                          part_detector if backend == "sam" else None))
                bares.append(bare_in_subprocess(backend, spec, insides[0]["out"], args, part_detector))
            inside = min(insides, key=lambda x: x["stage_s"])
            bare = min(bares, key=lambda b: b.pre_s + b.forward_s)
            n, requests = bare.images, range(bare.requests)
            bare_s = bare.pre_s + bare.forward_s
            row = {
                "backend": backend, "params_M": param_count(path), "images": n, "requests": len(requests),
                "bare_ips": n / bare_s, "bare_fwd_ips": n / bare.forward_s, "bare_pre_share": bare.pre_s / bare_s,
                "inside_ips": n / inside["stage_s"], "wall_ips": n / inside["wall_s"],
                "ratio": bare_s / inside["stage_s"], "statuses": inside["statuses"], "build_s": built,
                "load_now": os.getloadavg()[0], "bare_warm_ips": n / bare.warm_s if bare.warm_s else float("nan"),
            }
            spread_in = ", ".join(f"{x['stage_s']:.1f}" for x in insides)
            spread_bare = ", ".join(f"{b.pre_s + b.forward_s:.1f}" for b in bares)
            rows.append(row)
            print(f"  {backend}: {row['params_M']:.0f} M params (built in {built:.0f} s); {n} images, "
                  f"{len(requests)} requests; bare {bare.pre_s:.1f} s pre + {bare.forward_s:.1f} s forward "
                  f"(again, warm: {bare.warm_s:.1f} s); "
                  f"inside stage {inside['stage_s']:.1f} s, wall {inside['wall_s']:.1f} s "
                  f"(process {inside['process_s']:.1f} s); statuses {inside['statuses']}; "
                  f"every pass: inside stage [{spread_in}] s, bare [{spread_bare}] s; "
                  f"load {row['load_now']:.1f}", flush=True)
            shutil.rmtree(path, ignore_errors=True)
        print()
        print(f"{'backend':16s} {'M params':>8s} {'req':>4s} {'bare img/s':>10s} {'(fwd only)':>10s} {'pre %':>6s} "
              f"{'inside img/s':>12s} {'wall img/s':>10s} {'inside/bare':>11s} {'warm bare img/s':>15s}")
        for r in rows:
            print(f"{r['backend']:16s} {r['params_M']:8.0f} {r['requests']:4d} {r['bare_ips']:10.3f} "
                  f"{r['bare_fwd_ips']:10.3f} {100 * r['bare_pre_share']:6.1f} {r['inside_ips']:12.3f} "
                  f"{r['wall_ips']:10.3f} {r['ratio']:11.2f} {r['bare_warm_ips']:15.3f}")
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
