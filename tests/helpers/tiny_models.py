"""Tiny random transformers models for tests and benchmarks: no model hub needed.

Each builder makes a model from its config class with a few layers and a few channels, a tokenizer
from small vocab files written next to it, and the processor, and saves them to `out_dir/<name>`
exactly as a hub snapshot is laid out. Load them through the spec a user writes, e.g.
`owlv2:<dir>/owlv2`. Weights are random (seeded), so detections and masks are meaningless: tests
check types, shapes, frames and control flow, not accuracy.
"""

from __future__ import annotations

import json
import string
from pathlib import Path

import torch
from transformers.utils import logging as hf_logging

hf_logging.set_verbosity_error()
hf_logging.disable_progress_bar()

LETTERS = string.ascii_lowercase
CLIP_PUNCT = [".", ",", "'", "-", ":", "_", "/"]


def _clip_vocab_files(root: Path) -> tuple[Path, Path]:
    """A character-level CLIP BPE vocab (no merges). EOS gets the largest id: CLIP pools at argmax(ids)."""
    tokens: list[str] = []
    for ch in list(LETTERS) + list(string.digits) + CLIP_PUNCT:
        tokens += [ch, ch + "</w>"]
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    vocab = {tok: i for i, tok in enumerate(tokens)}
    vocab_file, merges_file = root / "src_vocab.json", root / "src_merges.txt"
    vocab_file.write_text(json.dumps(vocab))
    merges_file.write_text("#version: 0.2\n")
    return vocab_file, merges_file


def _clip_tokenizer(root: Path, max_length: int):
    from transformers import CLIPTokenizer

    vocab_file, merges_file = _clip_vocab_files(root)
    vocab = json.loads(vocab_file.read_text())
    merges = [ln for ln in merges_file.read_text().splitlines() if ln and not ln.startswith("#")]
    tok = CLIPTokenizer(vocab=vocab, merges=merges, model_max_length=max_length)
    assert tok.eos_token_id == max(vocab.values())
    return tok, len(vocab)


def _bert_vocab_file(root: Path) -> Path:
    """A tiny BERT WordPiece vocab that keeps [CLS]=101, [SEP]=102, '.'=1012, '?'=1029 (Grounding DINO
    hard-codes these ids to split phrases)."""
    size = 1100
    tokens = [f"[unused{i}]" for i in range(size)]
    fixed = {0: "[PAD]", 100: "[UNK]", 101: "[CLS]", 102: "[SEP]", 103: "[MASK]", 1012: ".", 1029: "?"}
    for i, tok in fixed.items():
        tokens[i] = tok
    i = 200
    for ch in LETTERS:
        tokens[i], tokens[i + 1] = ch, "##" + ch
        i += 2
    for j, ch in enumerate([",", "'", "-", ":", "_", "/"]):
        tokens[300 + j] = ch
    path = root / "src_vocab.txt"
    path.write_text("\n".join(tokens) + "\n")
    return path


def _constant(layer: torch.nn.Module, bias: float) -> None:
    """Make a linear/conv layer output `bias` whatever its input."""
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.fill_(bias)


def build_owlv2(
    out_dir: Path | str, seed: int = 0, image_size: int = 32, logit_bias: float | None = None, name: str = "owlv2"
) -> Path:
    """OWLv2: image 32, patch 4, hidden 32, 2 layers; text max length 16.

    logit_bias: None keeps the random class head; -50 makes every score ~0 (nothing detected), +50
    every score ~1 (every patch box detected, geometry still random).
    """
    from transformers import (
        Owlv2Config,
        Owlv2ForObjectDetection,
        Owlv2ImageProcessorPil,
        Owlv2Processor,
    )

    path = Path(out_dir) / name
    path.mkdir(parents=True, exist_ok=True)
    tok, vocab_size = _clip_tokenizer(path, max_length=16)
    torch.manual_seed(seed)
    cfg = Owlv2Config(
        text_config=dict(
            vocab_size=vocab_size, hidden_size=32, intermediate_size=37, num_hidden_layers=2,
            num_attention_heads=4, max_position_embeddings=16,
            bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id,
        ),
        vision_config=dict(
            hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4,
            image_size=image_size, patch_size=4,
        ),
        projection_dim=32,
    )
    model = Owlv2ForObjectDetection(cfg).eval()
    if logit_bias is not None:
        _constant(model.class_head.logit_shift, logit_bias)
        _constant(model.class_head.logit_scale, 0.0)  # scale = elu(0) + 1 = 1
    improc = Owlv2ImageProcessorPil(size={"height": image_size, "width": image_size})
    Owlv2Processor(image_processor=improc, tokenizer=tok).save_pretrained(path)
    model.save_pretrained(path)
    return path


def build_grounding_dino(out_dir: Path | str, seed: int = 0, flat: bool = False, name: str = "grounding-dino") -> Path:
    """Grounding DINO: Swin embed 8, d_model 32, 2 encoder/decoder layers, 10 queries, text 32 tokens.

    flat: zero the decoder's last layer norm, so every query's hidden state is 0 and every token
    logit is exactly 0: all scores are 0.5 (boxes still random).
    """
    from transformers import (
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessorPil,
        GroundingDinoProcessor,
        SwinConfig,
    )

    path = Path(out_dir) / name
    path.mkdir(parents=True, exist_ok=True)
    vocab_file = _bert_vocab_file(path)
    vocab = {t: i for i, t in enumerate(vocab_file.read_text().splitlines())}
    max_len = 32
    tok = BertTokenizer(vocab=vocab, model_max_length=max_len)
    torch.manual_seed(seed)
    swin = SwinConfig(
        window_size=7, embed_dim=8, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], image_size=64,
        out_indices=[2, 3, 4],
    )
    cfg = GroundingDinoConfig(
        d_model=32, encoder_layers=2, decoder_layers=2, encoder_attention_heads=4, decoder_attention_heads=4,
        encoder_ffn_dim=16, decoder_ffn_dim=16, num_queries=10, num_feature_levels=4, encoder_n_points=2,
        decoder_n_points=2, use_timm_backbone=False, backbone_config=swin, max_text_len=max_len,
        text_config=dict(
            model_type="bert", vocab_size=len(vocab), hidden_size=8, num_hidden_layers=2,
            num_attention_heads=2, intermediate_size=8, max_position_embeddings=max_len,
        ),
    )
    model = GroundingDinoForObjectDetection(cfg).eval()
    if flat:
        with torch.no_grad():
            model.model.decoder.layer_norm.weight.zero_()
            model.model.decoder.layer_norm.bias.zero_()
    improc = GroundingDinoImageProcessorPil(size={"shortest_edge": 96, "longest_edge": 128})
    GroundingDinoProcessor(image_processor=improc, tokenizer=tok).save_pretrained(path)
    model.save_pretrained(path)
    return path


def build_sam(out_dir: Path | str, seed: int = 0, image_size: int = 32, name: str = "sam") -> Path:
    """SAM: image 32, patch 4, hidden 32, 2 layers; images resized to a 32-px longest edge."""
    from transformers import (
        SamConfig,
        SamImageProcessorPil,
        SamMaskDecoderConfig,
        SamModel,
        SamProcessor,
        SamPromptEncoderConfig,
        SamVisionConfig,
    )

    path = Path(out_dir) / name
    path.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    cfg = SamConfig(
        vision_config=SamVisionConfig(
            image_size=image_size, patch_size=4, hidden_size=32, output_channels=16, num_hidden_layers=2,
            num_attention_heads=4, intermediate_size=37, window_size=4, global_attn_indexes=[1],
            num_pos_feats=8, mlp_dim=64,
        ),
        prompt_encoder_config=SamPromptEncoderConfig(
            image_size=image_size, patch_size=4, hidden_size=16, mask_input_channels=4,
        ),
        mask_decoder_config=SamMaskDecoderConfig(
            hidden_size=16, mlp_dim=32, num_attention_heads=2, iou_head_hidden_dim=16,
        ),
    )
    model = SamModel(cfg).eval()
    mask_side = image_size // 4 * 4
    improc = SamImageProcessorPil(
        size={"longest_edge": image_size}, pad_size={"height": image_size, "width": image_size},
        mask_size={"longest_edge": mask_side}, mask_pad_size={"height": mask_side, "width": mask_side},
    )
    SamProcessor(image_processor=improc).save_pretrained(path)
    model.save_pretrained(path)
    return path


def build_clipseg(
    out_dir: Path | str, seed: int = 0, image_size: int = 32, logit_bias: float | None = None, name: str = "clipseg"
) -> Path:
    """CLIPSeg: image 32, patch 4, hidden 32, 2 layers, reduce dim 16.

    logit_bias: None keeps the random decoder; otherwise every pixel's logit is this constant
    (-50: empty heatmap, +50: everything is foreground).
    """
    from transformers import (
        CLIPSegConfig,
        CLIPSegForImageSegmentation,
        CLIPSegProcessor,
        ViTImageProcessorPil,
    )

    path = Path(out_dir) / name
    path.mkdir(parents=True, exist_ok=True)
    # 32 text positions: the re-prompt loop's alternative names ("a shovel scoop interior") fit
    tok, vocab_size = _clip_tokenizer(path, max_length=32)
    torch.manual_seed(seed)
    cfg = CLIPSegConfig(
        text_config=dict(
            vocab_size=vocab_size, hidden_size=32, intermediate_size=37, num_hidden_layers=2,
            num_attention_heads=4, max_position_embeddings=32,
            bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id, pad_token_id=tok.pad_token_id,
        ),
        vision_config=dict(
            hidden_size=32, intermediate_size=37, num_hidden_layers=2, num_attention_heads=4,
            image_size=image_size, patch_size=4,
        ),
        projection_dim=32, reduce_dim=16, extract_layers=[1], decoder_num_attention_heads=2,
        decoder_intermediate_size=32,
    )
    model = CLIPSegForImageSegmentation(cfg).eval()
    if logit_bias is not None:
        conv = model.decoder.transposed_convolution
        _constant(conv[-1] if isinstance(conv, torch.nn.Sequential) else conv, logit_bias)
    improc = ViTImageProcessorPil(size={"height": image_size, "width": image_size})
    CLIPSegProcessor(image_processor=improc, tokenizer=tok).save_pretrained(path)
    model.save_pretrained(path)
    return path


BUILDERS = {
    "owlv2": build_owlv2,
    "grounding-dino": build_grounding_dino,
    "sam": build_sam,
    "clipseg": build_clipseg,
}


def build_all(out_dir: Path | str, seed: int = 0) -> dict[str, Path]:
    """All four, keyed by backend name."""
    return {name: fn(out_dir, seed=seed) for name, fn in BUILDERS.items()}


_ZOO: dict[str, Path] = {}


def zoo() -> dict[str, Path]:
    """Every variant the vision tests use, built once per process into a temp dir removed at exit:
    owlv2, owlv2-eager (+50), owlv2-blind (-50), grounding-dino, grounding-dino-flat, sam, clipseg,
    clipseg-all (+50), clipseg-none (-50). Treat the directories as read-only."""
    if not _ZOO:
        import atexit
        import shutil
        import tempfile

        root = Path(tempfile.mkdtemp(prefix="oval-tiny-models-"))
        atexit.register(shutil.rmtree, root, True)
        _ZOO.update(
            {
                "owlv2": build_owlv2(root),
                "owlv2-eager": build_owlv2(root, logit_bias=50.0, name="owlv2-eager"),
                "owlv2-blind": build_owlv2(root, logit_bias=-50.0, name="owlv2-blind"),
                "grounding-dino": build_grounding_dino(root),
                "grounding-dino-flat": build_grounding_dino(root, flat=True, name="grounding-dino-flat"),
                "sam": build_sam(root),
                "clipseg": build_clipseg(root),
                "clipseg-all": build_clipseg(root, logit_bias=50.0, name="clipseg-all"),
                "clipseg-none": build_clipseg(root, logit_bias=-50.0, name="clipseg-none"),
            }
        )
    return dict(_ZOO)
