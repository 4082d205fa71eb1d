"""Decode and bound received images, and keep processed images by sha256 in a byte-bounded LRU.

Students send an image's bytes once; afterwards they refer to it by hash. What is cached is the
teacher processor's output (pixel patches and grid), so a cached image costs no decode and no
resize. Bounds are checked before pixels are decoded, so a decompression bomb costs nothing.
"""

from __future__ import annotations

import io
import threading
import warnings
from collections import OrderedDict
from dataclasses import dataclass

import torch
from PIL import Image, UnidentifiedImageError

from protocol.errors import ErrorCode, SopdError


@dataclass(frozen=True)
class ProcessedImage:
    sha256: str
    pixel_values: torch.Tensor  # [patches, C * temporal * patch * patch], the processor's layout
    grid_thw: tuple[int, int, int]
    n_tokens: int  # placeholder tokens this image takes in the prompt

    @property
    def nbytes(self) -> int:
        return self.pixel_values.numel() * self.pixel_values.element_size()


def decode_image(data: bytes, *, max_pixels: int, param: str) -> Image.Image:
    """Bytes -> RGB PIL image, or INVALID_IMAGE naming `param`. Size is checked from the header first."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
            w, h = img.size
            if w * h > max_pixels:
                raise SopdError(ErrorCode.INVALID_IMAGE, f"{param}: image is {w}x{h} = {w * h} pixels, over the limit of {max_pixels} (decompression bomb?)", param)
            img.load()
            return img.convert("RGB")
    except SopdError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as e:
        raise SopdError(ErrorCode.INVALID_IMAGE, f"{param}: decompression bomb: {e}", param) from None
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise SopdError(ErrorCode.INVALID_IMAGE, f"{param}: cannot decode image: {e}", param) from None


class ImageCache:
    """Thread-safe LRU of ProcessedImage by sha256, bounded in bytes."""

    def __init__(self, max_bytes: int):
        self.max_bytes = max_bytes
        self._items: OrderedDict[str, ProcessedImage] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get(self, sha256: str) -> ProcessedImage | None:
        with self._lock:
            item = self._items.get(sha256)
            if item is None:
                self.misses += 1
                return None
            self._items.move_to_end(sha256)
            self.hits += 1
            return item

    def put(self, item: ProcessedImage) -> None:
        with self._lock:
            if item.sha256 in self._items:
                self._items.move_to_end(item.sha256)
                return
            self._items[item.sha256] = item
            self._bytes += item.nbytes
            # Keep at least the newest item even if it alone is over budget: the request that sent
            # it has its own copy, but the next one will most likely refer to it by hash.
            while self._bytes > self.max_bytes and len(self._items) > 1:
                _, old = self._items.popitem(last=False)
                self._bytes -= old.nbytes

    def __contains__(self, sha256: str) -> bool:
        with self._lock:
            return sha256 in self._items

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        return self._bytes
