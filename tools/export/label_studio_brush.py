"""Label Studio's brush RLE, through Label Studio's own converter code (`label_studio_sdk.converter.brush`).

The SDK is installed without its dependencies (`pip install --no-deps label-studio-sdk`, see the Makefile):
its pins (opencv < 4.13, numpy < 2.3 through it) would move the project's, and the brush codec needs
only numpy. Importing `label_studio_sdk.converter` runs the package's converter `__init__`, which pulls the
whole format converter (ijson, lxml, nltk, ...); so the one file `converter/brush.py` is loaded on its own,
unchanged. Its decoder allocates as many bytes as the RLE's header claims, so `decode` checks that header
against the image size first.
"""

from __future__ import annotations

import importlib.util
from functools import cache
from pathlib import Path
from types import ModuleType

import numpy as np

from storage.errors import InputError

MAX_PIXELS = 1 << 24  # 16.7 M pixels (4096 x 4096): larger images are refused before any decoding
# The format's costliest valid encoding: a 1-value run with 16-bit length fields, 27 bits per value, 4 values
# a pixel. Longer RLEs are refused (the decoder turns every byte into 8 characters of a Python string).
MAX_BYTES_PER_PIXEL = 14
ON = 128  # a brush pixel is "on" when its alpha is at least this (Label Studio draws 255, edges less)


@cache
def codec() -> ModuleType:
    """Label Studio's `converter/brush.py`, loaded without the converter package's heavy `__init__`."""
    spec = importlib.util.find_spec("label_studio_sdk")
    if spec is None or not spec.submodule_search_locations:
        raise InputError(
            "Label Studio's brush codec is missing: install it with "
            "`pip install --no-deps label-studio-sdk==2.1.2` (make install does)"
        )
    path = Path(next(iter(spec.submodule_search_locations))) / "converter" / "brush.py"
    if not path.is_file():
        raise InputError(f"label_studio_sdk has no converter/brush.py at {path}: install label-studio-sdk 2.1.x")
    mod_spec = importlib.util.spec_from_file_location("label_studio_sdk_converter_brush", path)
    assert mod_spec is not None and mod_spec.loader is not None
    module = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(module)
    return module


def encode(mask: np.ndarray) -> list[int]:
    """A HxW mask (bool or 0/1) to Label Studio's brush RLE (a list of byte values)."""
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    # mask2rle takes uint8 (it refuses bool); 255 is what Label Studio's brush draws.
    return [int(v) for v in codec().mask2rle(np.where(mask, 255, 0).astype(np.uint8))]


def decode(rle: list[int], height: int, width: int, where: str) -> np.ndarray:
    """Label Studio's brush RLE to a HxW boolean mask; `where` names the task/result in errors."""
    if not (0 < height and 0 < width and height * width <= MAX_PIXELS):
        raise InputError(f"{where}: image size {width}x{height} out of range (at most {MAX_PIXELS} pixels)")
    if not isinstance(rle, list) or len(rle) < 6 or not all(isinstance(v, int) and 0 <= v < 256 for v in rle):
        raise InputError(f"{where}: 'rle' must be a list of byte values (0-255)")
    if len(rle) > MAX_BYTES_PER_PIXEL * height * width + 64:
        raise InputError(f"{where}: 'rle' has {len(rle)} bytes, more than a {width}x{height} mask can need")
    claimed = int.from_bytes(bytes(rle[:4]), "big")
    if claimed != height * width * 4:
        raise InputError(
            f"{where}: the RLE holds {claimed} values, the image {width}x{height} needs {height * width * 4}"
        )
    try:
        flat = codec().decode_rle(rle)
    except (ValueError, IndexError) as exc:
        raise InputError(f"{where}: the RLE cannot be decoded: {exc}") from exc
    return flat.reshape(height, width, 4)[:, :, 3] >= ON
