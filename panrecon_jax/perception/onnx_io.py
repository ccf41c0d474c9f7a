"""onnxruntime sessions with checked inputs/outputs, and the image pre-processing they share."""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import onnxruntime as ort

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)  # on [0, 1] pixels
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def open_session(path: str | Path, *, what: str, key: str, inputs: Iterable[str],
                 outputs: Iterable[str] = (), providers: str = "CPUExecutionProvider",
                 ) -> ort.InferenceSession:
    """An InferenceSession for `path`, or a clear error naming the config key and the names.

    inputs / outputs: names the model must have (outputs may have more).
    """
    path = Path(str(path)) if str(path) else None
    if path is None:
        raise FileNotFoundError(f"{key} is empty: give the path of the {what} ONNX model")
    if not path.is_file():
        raise FileNotFoundError(f"{key}={str(path)!r}: {what} ONNX model file not found")
    try:
        session = ort.InferenceSession(str(path), providers=[p.strip() for p in
                                                             providers.split(",") if p.strip()])
    except Exception as e:  # onnxruntime raises its own exception types
        raise ValueError(f"{path}: cannot load as the {what} ONNX model ({e})") from None
    have_in = [i.name for i in session.get_inputs()]
    have_out = [o.name for o in session.get_outputs()]
    want_in, want_out = list(inputs), list(outputs)
    if sorted(have_in) != sorted(want_in):
        raise ValueError(f"{path}: the {what} model has inputs {have_in}, expected exactly "
                         f"{want_in} (see the export notes in panrecon_jax/perception)")
    missing = [o for o in want_out if o not in have_out]
    if missing:
        raise ValueError(f"{path}: the {what} model lacks outputs {missing} (has {have_out}, "
                         f"expected {want_out})")
    return session


def static_hw(session: ort.InferenceSession, name: str) -> tuple[int, int] | None:
    """(H, W) of an image input [1, 3, H, W] when the export fixed them, else None."""
    shape = next(i.shape for i in session.get_inputs() if i.name == name)
    if len(shape) != 4:
        raise ValueError(f"model input {name!r} must be [1, 3, H, W], the model says {shape}")
    h, w = shape[2], shape[3]
    return (h, w) if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0 else None


def imagenet_tensor(rgb: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """float32 [1, 3, h, w]: rgb uint8 [H, W, 3] resized (bilinear) and ImageNet-normalised."""
    h, w = int(hw[0]), int(hw[1])
    img = np.asarray(rgb)
    if img.shape[:2] != (h, w):
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_LINEAR)
    x = (img.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


_ORT_DTYPES = {"tensor(bool)": np.bool_, "tensor(int64)": np.int64, "tensor(int32)": np.int32,
               "tensor(float)": np.float32, "tensor(float16)": np.float16}


def cast_feeds(session: ort.InferenceSession, feeds: dict[str, np.ndarray]) -> dict:
    """Feeds cast to the element types the model declares (exports differ: bool or int64 masks)."""
    types = {i.name: i.type for i in session.get_inputs()}
    return {k: np.asarray(v).astype(_ORT_DTYPES.get(types.get(k), np.asarray(v).dtype),
                                    copy=False) for k, v in feeds.items()}
