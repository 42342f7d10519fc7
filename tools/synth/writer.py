"""Writing frames and split files in the UMD part-affordance layout, byte-for-byte reproducibly."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np

from schemas.vocab import UMD_AFFORDANCES
from storage.atomic import atomic_write_bytes

_MAT_HEADER = b"MATLAB 5.0 MAT-file, written by oval synth umd".ljust(116, b" ")
JPEG_QUALITY = 95
N_AFFORDANCES = len(UMD_AFFORDANCES)  # 7
# MAT v5 element types and the uint8 array class.
_MI_INT8, _MI_UINT8, _MI_INT32, _MI_UINT32, _MI_MATRIX, _MI_COMPRESSED = 1, 2, 5, 6, 14, 15
_MX_UINT8_CLASS = 9


def _element(mtype: int, payload: bytes) -> bytes:
    """A tagged data element, padded to 8 bytes."""
    return struct.pack("<II", mtype, len(payload)) + payload + b"\0" * (-len(payload) % 8)


def mat_bytes(variables: dict[str, np.ndarray], level: int = 1) -> bytes:
    """A MAT v5 file of uint8 arrays, each zlib-compressed at `level`.

    Written here rather than by scipy's savemat for two reasons: savemat stamps the wall-clock time into
    the header (the same frame must give the same bytes), and it always compresses at zlib's default
    level, the slowest part of writing a frame; level 1 writes both label files about 2x faster
    (tools/bench/bench_synth.py), at ~13 KiB instead of ~4 KiB a frame.
    scipy.io.loadmat and MATLAB read the result (tests check the round trip).
    """
    out = [_MAT_HEADER, b"\0" * 8, struct.pack("<H", 0x0100), b"IM"]
    for name, arr in variables.items():
        a = np.asarray(arr)
        if a.dtype != np.uint8:
            raise TypeError(f"mat_bytes writes uint8 arrays only; {name} is {a.dtype}")
        a2 = a.reshape(a.shape + (1,) * (2 - a.ndim)) if a.ndim < 2 else a
        body = (_element(_MI_UINT32, struct.pack("<II", _MX_UINT8_CLASS, 0))
                + _element(_MI_INT32, struct.pack(f"<{a2.ndim}i", *a2.shape))
                + _element(_MI_INT8, name.encode("ascii"))
                + _element(_MI_UINT8, a2.tobytes(order="F")))
        matrix = struct.pack("<II", _MI_MATRIX, len(body)) + body
        packed = zlib.compress(matrix, level)
        out.append(struct.pack("<II", _MI_COMPRESSED, len(packed)) + packed)
    return b"".join(out)


def rank_from_label(label: np.ndarray) -> np.ndarray:
    """(H, W, 7) uint8: channel k-1 is 1 where the pixel's label is affordance k, else 0.

    Real UMD ranks every affordance that applies (1 = most likely, 2, ...); a synthetic pixel has exactly
    one affordance, so its rank map is one-hot and "not this affordance" is 0.
    """
    ids = np.arange(1, N_AFFORDANCES + 1, dtype=np.uint8)
    return (label[:, :, None] == ids[None, None, :]).astype(np.uint8)


def _encode(ext: str, img: np.ndarray, params: list[int] | None = None) -> bytes:
    ok, buf = cv2.imencode(ext, img, params or [])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {img.shape} {img.dtype} image as {ext}")
    return buf.tobytes()


def frame_paths(tool_root: Path, tool_dir: str, frame: int) -> dict[str, Path]:
    """UMD file names: tools/<tool>_<NN>/<tool>_<NN>_<frame:08d>_{rgb.jpg,depth.png,label.mat,label_rank.mat}."""
    stem = tool_root / tool_dir / f"{tool_dir}_{frame:08d}"
    return {k: Path(f"{stem}_{k}{ext}") for k, ext in
            (("rgb", ".jpg"), ("depth", ".png"), ("label", ".mat"), ("label_rank", ".mat"))}


def write_frame(paths: dict[str, Path], rgb: np.ndarray, depth_mm: np.ndarray, label: np.ndarray) -> None:
    """rgb HxWx3 uint8 (RGB order), depth HxW uint16 mm, label HxW uint8 ids."""
    if rgb.dtype != np.uint8 or depth_mm.dtype != np.uint16 or label.dtype != np.uint8:
        raise TypeError(f"write_frame wants uint8/uint16/uint8, got {rgb.dtype}/{depth_mm.dtype}/{label.dtype}")
    paths["rgb"].parent.mkdir(parents=True, exist_ok=True)
    jpg = _encode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    atomic_write_bytes(paths["rgb"], jpg)
    atomic_write_bytes(paths["depth"], _encode(".png", depth_mm))
    atomic_write_bytes(paths["label"], mat_bytes({"gt_label": label}))
    atomic_write_bytes(paths["label_rank"], mat_bytes({"gt_label": rank_from_label(label)}))


def write_split(path: Path, entries: list[tuple[str, int]]) -> None:
    """Lines `<1|2> <tool_dir>` (1 = train, 2 = test), sorted by tool dir."""
    lines = [f"{split} {tool_dir}\n" for tool_dir, split in sorted(entries)]
    atomic_write_bytes(path, "".join(lines).encode())
