"""Frames as the server takes them: PNG or JPEG file bytes."""

from __future__ import annotations

import io
import os
from typing import Any, List, Sequence, Union

import numpy as np

Frame = Union[str, "os.PathLike[str]", bytes, bytearray, np.ndarray, Any]


def _png(pixels: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(pixels, "RGB").save(buf, format="PNG")
    return buf.getvalue()


def encode_frame(frame: Frame) -> bytes:
    """A file path, PNG/JPEG bytes, a PIL image or an HxWx3 uint8 array, as image file bytes."""
    if isinstance(frame, (bytes, bytearray)):
        return bytes(frame)
    if isinstance(frame, (str, os.PathLike)):
        with open(frame, "rb") as f:
            return f.read()
    if isinstance(frame, np.ndarray):
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise ValueError(
                f"an array frame must be HxWx3 uint8, not {frame.shape} {frame.dtype}"
            )
        return _png(np.ascontiguousarray(frame))
    if hasattr(frame, "convert") and hasattr(frame, "save"):  # a PIL image
        return _png(np.asarray(frame.convert("RGB")))
    raise TypeError(f"cannot send a frame of type {type(frame).__name__}")


def encode_frames(frames: Union[Frame, Sequence[Frame]]) -> List[bytes]:
    """One frame or a sequence of them (oldest first)."""
    single = isinstance(frames, (str, os.PathLike, bytes, bytearray)) or (
        isinstance(frames, np.ndarray) and frames.ndim == 3
    ) or hasattr(frames, "convert")
    if single:
        return [encode_frame(frames)]
    if isinstance(frames, np.ndarray) and frames.ndim == 4:
        return [encode_frame(f) for f in frames]
    return [encode_frame(f) for f in frames]


def decode_png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
