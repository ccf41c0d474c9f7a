"""The `onnx` mask model: Grounding DINO boxes from the class prompts, SAM masks in the boxes.

Models the user supplies (config.perception.onnx.*), run with onnxruntime:

groundingdino (Grounding DINO, e.g. SwinT-OGC), the export of IDEA-Research's
`demo/export_openvino.py` (torch.onnx.export with these names, opset >= 16):
    inputs   img              float32 [1, 3, H, W]  ImageNet-normalised RGB; H, W dynamic
                                                    (we resize the shorter side to 800, the
                                                    longer at most 1333) or fixed by the
                                                    export (we resize to exactly that)
             input_ids        int64 [1, L]          BERT word pieces of the caption
             attention_mask   bool [1, L]           all True (an int64 export gets 1s)
             position_ids     int64 [1, L]          restart at 0 in every phrase
             token_type_ids   int64 [1, L]          all 0
             text_token_mask  bool [1, L, L]        True within a phrase ('.'-separated,
                                                    the '.' included); [CLS], [SEP] alone
    outputs  logits           float32 [1, Q, 256]   pre-sigmoid token scores per query
                                                    (only the first L columns are read)
             boxes            float32 [1, Q, 4]     (cx, cy, w, h) in [0, 1] of the image
vocab: the bert-base-uncased vocab.txt (tokenised with `tokenizers.BertWordPieceTokenizer`,
lower case). The caption is `ClassRegistry.prompt_text()`, e.g. "chair . table . sofa . couch .";
at most 256 tokens.

sam_encoder (SAM image encoder, e.g. ViT-H), exported as
`torch.onnx.export(lambda x: sam.image_encoder(x), ...)` with
    inputs   image             float32 [1, 3, 1024, 1024]  longest side resized to 1024,
                                                          normalised with SAM's pixel mean
                                                          (123.675, 116.28, 103.53) and std
                                                          (58.395, 57.12, 57.375) on 0..255,
                                                          zero-padded bottom/right
    outputs  image_embeddings  float32 [1, 256, 64, 64]
sam_decoder: the official `segment_anything/scripts/export_onnx_model.py` export
(`--return-single-mask` optional):
    inputs   image_embeddings [1, 256, 64, 64], point_coords float32 [1, 2, 2] (box corners
             in the 1024-resized frame), point_labels float32 [1, 2] = (2, 3) (box corners),
             mask_input float32 [1, 1, 256, 256] zeros, has_mask_input float32 [1] = 0,
             orig_im_size float32 [2] = (H, W)
    outputs  masks float32 [1, k, H, W] logits (or k low-resolution 256 x 256 masks of the
             padded input, which we upsample), iou_predictions float32 [1, k]; we keep the
             mask with the best predicted IoU, thresholded at logit 0.

Post-processing as in the Grounded-SAM demo: sigmoid scores, a query is kept when its best
token exceeds box_threshold; its class is the prompt class whose word-piece span holds the
highest token above text_threshold (several words -> one class via the registry);
class-agnostic NMS (cv2.dnn.NMSBoxes, nms_iou); boxes covering more than max_box_area of the
image are dropped. The detection score is the box score.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import ml_collections
import numpy as np
from tokenizers import BertWordPieceTokenizer

from panrecon_jax.config import class_registry
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.perception.label_prep import Detection
from panrecon_jax.perception.onnx_io import cast_feeds, imagenet_tensor, open_session, static_hw

GDINO_INPUTS = ("img", "input_ids", "attention_mask", "position_ids", "token_type_ids",
                "text_token_mask")
GDINO_OUTPUTS = ("logits", "boxes")
SAM_ENCODER_INPUTS = ("image",)
SAM_ENCODER_OUTPUTS = ("image_embeddings",)
SAM_DECODER_INPUTS = ("image_embeddings", "point_coords", "point_labels", "mask_input",
                      "has_mask_input", "orig_im_size")
SAM_DECODER_OUTPUTS = ("masks", "iou_predictions")
MAX_TEXT_LEN = 256
SAM_SIZE = 1024
SAM_MEAN = np.array([123.675, 116.28, 103.53], np.float32)
SAM_STD = np.array([58.395, 57.12, 57.375], np.float32)
SPECIAL_TOKENS = ("[CLS]", "[SEP]", ".", "?")


def load_tokenizer(vocab: str) -> BertWordPieceTokenizer:
    """The lower-case BERT word-piece tokenizer of vocab.txt, checked for the special tokens."""
    if not str(vocab) or not Path(vocab).is_file():
        raise FileNotFoundError(f"perception.onnx.vocab={str(vocab)!r}: BERT vocab.txt not found")
    tok = BertWordPieceTokenizer(str(vocab), lowercase=True)
    missing = [t for t in SPECIAL_TOKENS[:3] if tok.token_to_id(t) is None]
    if missing:
        raise ValueError(f"{vocab}: vocab lacks the tokens {missing} Grounding DINO needs")
    return tok


def phrase_masks(input_ids: np.ndarray, special_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(text_token_mask bool [L, L], position_ids int64 [L]) as Grounding DINO builds them.

    A phrase runs from after one special token up to and including the next; tokens attend
    within their phrase and count positions from 0 in it; the first and last tokens
    ([CLS], [SEP]) stand alone at position 0.
    """
    ids = np.asarray(input_ids)
    n = ids.size
    special = np.isin(ids, special_ids)
    block = np.cumsum(special) - special
    if n and special[0]:
        block[0] = -1
    if n > 1 and special[-1]:
        block[-1] = -2
    _, first, inverse = np.unique(block, return_index=True, return_inverse=True)
    position = np.arange(n) - first[inverse.reshape(-1)]
    return block[:, None] == block[None, :], position.astype(np.int64)


def tokenize_prompts(tokenizer: BertWordPieceTokenizer, registry: ClassRegistry) -> dict:
    """Grounding DINO text inputs ([1, L] arrays) and token_class int64 [L] (0 = none)."""
    words = [w for c in registry.classes for w in c.prompts]
    caption = registry.prompt_text()
    starts = np.cumsum([0] + [len(w) + 3 for w in words[:-1]])  # " . " between words
    ends = starts + np.array([len(w) for w in words])
    word_class = np.array([registry.class_of_prompt(w) for w in words], np.int64)
    enc = tokenizer.encode(caption)
    ids = np.array(enc.ids, np.int64)
    if ids.size > MAX_TEXT_LEN:
        raise ValueError(f"the prompt list gives {ids.size} word pieces, more than Grounding "
                         f"DINO's {MAX_TEXT_LEN}: shorten config.data.classes")
    offsets = np.array(enc.offsets, np.int64).reshape(-1, 2)
    k = np.clip(np.searchsorted(starts, offsets[:, 0], side="right") - 1, 0, len(words) - 1)
    inside = (offsets[:, 1] > offsets[:, 0]) & (offsets[:, 0] >= starts[k]) & \
        (offsets[:, 1] <= ends[k])
    special_ids = np.array([tokenizer.token_to_id(t) for t in SPECIAL_TOKENS
                            if tokenizer.token_to_id(t) is not None], np.int64)
    mask, position = phrase_masks(ids, special_ids)
    return {"input_ids": ids[None], "attention_mask": np.ones((1, ids.size), bool),
            "position_ids": position[None], "token_type_ids": np.zeros((1, ids.size), np.int64),
            "text_token_mask": mask[None], "token_class": np.where(inside, word_class[k], 0)}


def gdino_size(hw: tuple[int, int], short: int = 800, max_size: int = 1333) -> tuple[int, int]:
    """(h, w) of Grounding DINO's RandomResize([short], max_size) for an H x W image."""
    h, w = hw
    lo, hi = float(min(h, w)), float(max(h, w))
    if hi / lo * short > max_size:
        short = int(round(max_size * lo / hi))
    if w < h:
        return int(short * h / w), short
    return short, int(short * w / h)


def select_boxes(logits: np.ndarray, boxes: np.ndarray, token_class: np.ndarray,
                 num_classes: int, hw: tuple[int, int], *, box_threshold: float,
                 text_threshold: float, nms_iou: float, max_box_area: float):
    """(xyxy float [K, 4] pixels, class int64 [K], score float [K]) from raw detector outputs.

    logits: float [Q, T >= L] pre-sigmoid; boxes: float [Q, 4] (cx, cy, w, h) normalised;
    token_class: int [L] prompt class of each token (0 = none).
    """
    h, w = hw
    n_tok = token_class.size
    prob = 1.0 / (1.0 + np.exp(-np.asarray(logits, np.float64)[:, :n_tok]))
    score = prob.max(1)
    onehot = token_class[:, None] == np.arange(1, num_classes + 1)[None]  # [L, C]
    text = np.where(prob > text_threshold, prob, 0.0)
    class_score = (text[:, :, None] * onehot[None]).max(1)  # [Q, C]
    cls = class_score.argmax(1) + 1
    b = np.asarray(boxes, np.float64)
    area = b[:, 2] * b[:, 3]
    keep = np.flatnonzero((score > box_threshold) & (class_score.max(1) > 0)
                          & (area <= max_box_area))
    xyxy = np.stack([(b[:, 0] - b[:, 2] / 2) * w, (b[:, 1] - b[:, 3] / 2) * h,
                     (b[:, 0] + b[:, 2] / 2) * w, (b[:, 1] + b[:, 3] / 2) * h], 1)
    xyxy = np.clip(xyxy, 0, [w, h, w, h])
    if keep.size:
        rects = [[float(x0), float(y0), float(x1 - x0), float(y1 - y0)]
                 for x0, y0, x1, y1 in xyxy[keep]]
        kept = np.asarray(cv2.dnn.NMSBoxes(rects, score[keep].tolist(), 0.0, float(nms_iou)),
                          np.int64).reshape(-1)
        keep = keep[np.sort(kept)]
    return xyxy[keep], cls[keep].astype(np.int64), score[keep]


def sam_tensor(rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """(float32 [1, 3, 1024, 1024] SAM input, (h, w) of the resized image inside the pad)."""
    h, w = rgb.shape[:2]
    scale = SAM_SIZE / max(h, w)
    nh, nw = int(h * scale + 0.5), int(w * scale + 0.5)
    img = cv2.resize(np.asarray(rgb), (nw, nh), interpolation=cv2.INTER_LINEAR)
    x = np.zeros((SAM_SIZE, SAM_SIZE, 3), np.float32)
    x[:nh, :nw] = (img.astype(np.float32) - SAM_MEAN) / SAM_STD
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None]), (nh, nw)


def upsample_mask(logits: np.ndarray, hw: tuple[int, int], inner: tuple[int, int]) -> np.ndarray:
    """float32 [H, W] mask logits: frame-size as is, or a low-res mask of the padded input."""
    logits = np.asarray(logits, np.float32)
    if logits.shape == tuple(hw):
        return logits
    full = cv2.resize(logits, (SAM_SIZE, SAM_SIZE), interpolation=cv2.INTER_LINEAR)
    crop = full[:inner[0], :inner[1]]
    return cv2.resize(crop, (hw[1], hw[0]), interpolation=cv2.INTER_LINEAR)


class GroundedSAM:
    """Mask model: Grounding DINO + SAM through onnxruntime (see module docstring)."""

    def __init__(self, registry: ClassRegistry, onnx_cfg: ml_collections.ConfigDict):
        providers = onnx_cfg.providers
        self.registry = registry
        self.cfg = onnx_cfg
        self.tokenizer = load_tokenizer(onnx_cfg.vocab)
        self.text = tokenize_prompts(self.tokenizer, registry)
        self.gdino = open_session(onnx_cfg.groundingdino, what="Grounding DINO",
                                  key="perception.onnx.groundingdino", inputs=GDINO_INPUTS,
                                  outputs=GDINO_OUTPUTS, providers=providers)
        self.encoder = open_session(onnx_cfg.sam_encoder, what="SAM encoder",
                                    key="perception.onnx.sam_encoder", inputs=SAM_ENCODER_INPUTS,
                                    outputs=SAM_ENCODER_OUTPUTS, providers=providers)
        self.decoder = open_session(onnx_cfg.sam_decoder, what="SAM decoder",
                                    key="perception.onnx.sam_decoder", inputs=SAM_DECODER_INPUTS,
                                    outputs=SAM_DECODER_OUTPUTS, providers=providers)
        self.fixed_hw = static_hw(self.gdino, "img")

    @classmethod
    def from_config(cls, config: ml_collections.ConfigDict) -> "GroundedSAM":
        return cls(class_registry(config), config.perception.onnx)

    def detect(self, rgb: np.ndarray):
        """(xyxy [K, 4] pixels, class [K], score [K]) of Grounding DINO on one frame."""
        hw = rgb.shape[:2]
        size = self.fixed_hw or gdino_size(hw, int(self.cfg.gdino_short_side),
                                           int(self.cfg.gdino_max_side))
        feeds = {k: v for k, v in self.text.items() if k != "token_class"}
        feeds["img"] = imagenet_tensor(rgb, size)
        logits, boxes = self.gdino.run(list(GDINO_OUTPUTS), cast_feeds(self.gdino, feeds))
        return select_boxes(logits[0], boxes[0], self.text["token_class"],
                            self.registry.num_classes, hw,
                            box_threshold=float(self.cfg.box_threshold),
                            text_threshold=float(self.cfg.text_threshold),
                            nms_iou=float(self.cfg.nms_iou),
                            max_box_area=float(self.cfg.max_box_area))

    def segment(self, rgb: np.ndarray, xyxy: np.ndarray) -> list[np.ndarray]:
        """bool [H, W] SAM mask for each box xyxy float [K, 4] (pixels)."""
        if len(xyxy) == 0:
            return []
        hw = rgb.shape[:2]
        image, inner = sam_tensor(rgb)
        (emb,) = self.encoder.run(list(SAM_ENCODER_OUTPUTS), {"image": image})
        scale = np.array([inner[1] / hw[1], inner[0] / hw[0]], np.float32)
        masks = []
        for box in np.asarray(xyxy, np.float32):
            feeds = {"image_embeddings": emb,
                     "point_coords": (box.reshape(2, 2) * scale)[None].astype(np.float32),
                     "point_labels": np.array([[2.0, 3.0]], np.float32),
                     "mask_input": np.zeros((1, 1, 256, 256), np.float32),
                     "has_mask_input": np.zeros(1, np.float32),
                     "orig_im_size": np.array(hw, np.float32)}
            out, iou = self.decoder.run(list(SAM_DECODER_OUTPUTS), cast_feeds(self.decoder, feeds))
            best = int(np.argmax(iou[0]))
            masks.append(upsample_mask(out[0, best], hw, inner) > 0.0)
        return masks

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> list[Detection]:
        rgb = np.asarray(rgb)
        xyxy, cls, score = self.detect(rgb)
        masks = self.segment(rgb, xyxy)
        return [Detection(m, int(c), float(s), self.registry.names[int(c) - 1])
                for m, c, s in zip(masks, cls, score)]
