"""`vlpart:CONFIG,WEIGHTS`: the paper's part segmenter (VLPart on detectron2), where it is installed.

detectron2 is not on PyPI, so this backend only constructs when both `detectron2` and `vlpart` import;
otherwise the spec fails at once saying what to install. The vocabulary is the one phrase per request,
encoded as VLPart's demo does ("a " + "mug:handle".replace(":", " ")) with VLPart's own CLIP text
encoder; text embeddings are cached per phrase. The best-scoring instance mask inside the object's box
is the part. This path follows VLPart's demo code and was not run here (no detectron2 on this machine).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import numpy as np

from stages.base import Resources
from stages.errors import SpecError
from stages.hf import check_options, check_range
from stages.segment.base import SEGMENTERS, PartMask, PartRequest
from stages.segment.sam3 import pick_instance

INSTALL_HINT = (
    "vlpart needs detectron2 and VLPart, which are not on PyPI: "
    "pip install 'git+https://github.com/facebookresearch/detectron2.git' and "
    "git clone https://github.com/facebookresearch/VLPart (put the clone on PYTHONPATH so `import vlpart` works); "
    "or use sam:<id>, clipseg:<id> or sam3:<id>"
)

OPTIONS: dict[str, Any] = {"threshold": 0.5, "device": "auto", "num_cpus": 1.0, "batch_size": 1, "min_pixels": 1}


def vlpart_missing() -> list[str]:
    return [m for m in ("detectron2", "vlpart") if importlib.util.find_spec(m) is None]


def parse_arg(arg: str) -> tuple[Path, Path]:
    """"configs/x.yaml,models/x.pth" -> both paths, which must exist."""
    parts = [p.strip() for p in arg.split(",")]
    if len(parts) != 2 or not all(parts):
        raise SpecError(f"[segmenter] vlpart spec must be vlpart:CONFIG.yaml,WEIGHTS.pth, got {arg!r}")
    config, weights = Path(parts[0]).expanduser(), Path(parts[1]).expanduser()
    for what, p in (("config", config), ("weights", weights)):
        if not p.is_file():
            raise SpecError(f"[segmenter] vlpart {what} file not found: {p}")
    return config, weights


class VLPartSegmenter:
    def __init__(self, arg: str, **options: Any):
        missing = vlpart_missing()
        if missing:
            raise SpecError(f"[segmenter] {', '.join(missing)} not importable. {INSTALL_HINT}")
        self.opts = check_options("segmenter", "vlpart", options, OPTIONS, ignore=("run_detector",))
        check_range("segmenter", "threshold", self.opts["threshold"], 0.0, 1.0)
        self.config_path, self.weights_path = parse_arg(arg)
        self.spec = f"vlpart:{arg}"
        dev = str(self.opts["device"])
        self.resources = Resources(num_cpus=float(self.opts["num_cpus"]),
                                   num_gpus=1.0 if dev.startswith("cuda") else 0.0,
                                   batch_size=int(self.opts["batch_size"]))
        self.device: str | None = None
        self._predictor = None
        self._embeddings: dict[str, Any] = {}

    def setup(self) -> None:
        if self._predictor is not None:
            return
        import torch
        from detectron2.config import get_cfg
        from detectron2.engine.defaults import DefaultPredictor
        from vlpart.config import add_vlpart_config

        dev = str(self.opts["device"])
        self.device = ("cuda" if torch.cuda.is_available() else "cpu") if dev == "auto" else dev
        cfg = get_cfg()
        add_vlpart_config(cfg)
        cfg.merge_from_file(str(self.config_path))
        cfg.MODEL.WEIGHTS = str(self.weights_path)
        cfg.MODEL.DEVICE = self.device
        cfg.MODEL.ROI_HEADS.SCORE_THRESH_TEST = float(self.opts["threshold"])
        cfg.freeze()
        self._predictor = DefaultPredictor(cfg)
        from vlpart.modeling.text_encoder.text_encoder import build_text_encoder

        self._text_encoder = build_text_encoder(pretrain=True).eval()

    def _classifier(self, name: str) -> Any:
        """D x 2 zero-shot weights for one phrase (+ the background column), as VLPart's demo builds them."""
        import torch
        from torch.nn import functional as F

        if name not in self._embeddings:
            with torch.no_grad():
                emb = self._text_encoder(["a " + name.lower().replace(":", " ")]).detach().permute(1, 0)
            w = torch.cat([emb, emb.new_zeros((emb.shape[0], 1))], dim=1)
            self._embeddings[name] = F.normalize(w, p=2, dim=0).to(self._predictor.model.device)
        return self._embeddings[name]

    def _set_vocabulary(self, weights: Any) -> None:
        import torch

        heads = self._predictor.model.roi_heads.box_predictor  # a ModuleList for cascade heads
        for head in heads if isinstance(heads, torch.nn.ModuleList) else [heads]:
            head.cls_score.zs_weight_inference = weights

    def segment(self, requests: list[PartRequest]) -> list[PartMask | None]:
        self.setup()
        out: list[PartMask | None] = []
        for req in requests:
            name = f"{req.object_name}:{req.part_name}" if req.object_name else req.part_name
            self._set_vocabulary(self._classifier(name))
            pred = self._predictor(np.ascontiguousarray(req.image[:, :, ::-1]))["instances"].to("cpu")
            if len(pred) == 0 or not pred.has("pred_masks"):
                out.append(None)
                continue
            hit = pick_instance(pred.pred_masks.numpy(), pred.scores.numpy(), req.object_box,
                                int(self.opts["min_pixels"]))
            out.append(None if hit is None else PartMask(*hit))
        return out

    def info(self) -> dict[str, Any]:
        return {"spec": self.spec, "backend": "vlpart", "config": str(self.config_path.resolve()),
                "checkpoint": str(self.weights_path.resolve()), "threshold": self.opts["threshold"],
                "device": self.device or str(self.opts["device"])}


@SEGMENTERS.register("vlpart")
def make(arg: str, **options: Any) -> VLPartSegmenter:
    return VLPartSegmenter(arg, **options)
