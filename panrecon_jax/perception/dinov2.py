"""The `onnx` feature model: DINOv2 patch tokens through onnxruntime, as a [h, w, c] grid.

Model file config.perception.onnx.dinov2 (e.g. ViT-S/14, c = 384):
    inputs   pixel_values  float32 [1, 3, 14 h, 14 w]  ImageNet-normalised RGB, size dynamic
    outputs  one tensor, either tokens [1, T, c] with T = h * w patch tokens, optionally
             preceded by the CLS token (and register tokens): the last h * w are taken;
             or a map [1, c, h, w]
Export, e.g. with Hugging Face optimum: `optimum-cli export onnx --model facebook/dinov2-small
out/` (input pixel_values, output last_hidden_state [1, 1 + h w, 384]); or from torch.hub
`dinov2_vits14` wrapped to return `forward_features(x)["x_norm_patchtokens"]`, exported with
input_names=["pixel_values"] and dynamic axes 2, 3.

The frame (H x W) is resized to (14 ceil(H / 14), 14 ceil(W / 14)), so the h x w grid covers
the frame evenly (cell <-> pixel mapping in the `features` module).
"""

from __future__ import annotations

import ml_collections
import numpy as np

from panrecon_jax.perception.features import feature_grid
from panrecon_jax.perception.onnx_io import imagenet_tensor, open_session

DINOV2_INPUTS = ("pixel_values",)


def tokens_to_grid(out: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """float32 [h, w, c] from output [1, T >= h w, c] (extra tokens first) or [1, c, h, w]."""
    out = np.asarray(out, np.float32)
    h, w = hw
    if out.ndim == 4 and out.shape[0] == 1 and out.shape[2:] == (h, w):
        return np.ascontiguousarray(out[0].transpose(1, 2, 0))
    if out.ndim == 3 and out.shape[0] == 1 and out.shape[1] >= h * w:
        return out[0, out.shape[1] - h * w:].reshape(h, w, out.shape[2])
    raise ValueError(f"DINOv2 output has shape {out.shape}; expected [1, T >= {h * w}, c] tokens "
                     f"or a [1, c, {h}, {w}] map for a {h} x {w} patch grid")


class DINOv2:
    """Feature model: DINOv2 ONNX (see module docstring)."""

    def __init__(self, path: str, *, patch: int = 14, providers: str = "CPUExecutionProvider"):
        self.session = open_session(path, what="DINOv2", key="perception.onnx.dinov2",
                                    inputs=DINOV2_INPUTS, providers=providers)
        self.patch = int(patch)
        self.output = self.session.get_outputs()[0].name

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict) -> "DINOv2":
        o = config.perception.onnx
        return cls(o.dinov2, patch=int(o.dinov2_patch), providers=o.providers)

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> np.ndarray:
        grid = feature_grid(np.shape(rgb)[:2], self.patch)
        x = imagenet_tensor(rgb, (grid[0] * self.patch, grid[1] * self.patch))
        (out,) = self.session.run([self.output], {"pixel_values": x})
        return tokens_to_grid(out, grid)
