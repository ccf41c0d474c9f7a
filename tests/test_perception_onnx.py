"""The onnx backend end to end on tiny hand-built graphs with the real models' inputs/outputs."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import TensorProto as T
from onnx import helper as oh
from onnx import numpy_helper

from panrecon_jax.config import load_config
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import Scene
from panrecon_jax.perception import grounded_sam as gs
from panrecon_jax.perception.dinov2 import DINOv2, tokens_to_grid
from panrecon_jax.perception.stage import load_perception, run_perception
from perception_toy import CONFIGS

CLASSES = ("wall|wall|stuff", "chair|chair|thing", "sofa|sofa. couch|thing", "table|table|thing")
VOCAB = ("[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "?", "wall", "chair", "sofa",
         "couch", "table")
H, W = 48, 64
# Box A: pixels x 16..47, y 12..35 (edges on half pixels); box C: x 2..9, y 30..45.
BOX_A = ((15.5 + 47.5) / 2 / W, (11.5 + 35.5) / 2 / H, 32 / W, 24 / H)
BOX_C = ((1.5 + 9.5) / 2 / W, (29.5 + 45.5) / 2 / H, 8 / W, 16 / H)
# (target word, logit scale, box): sigmoid(scale - 6) is the query's score on that word
QUERIES = (
    ("couch", 8.0, BOX_A),  # score 0.88 -> sofa via the second prompt word
    ("chair", 7.0, (BOX_A[0] + 0.02, BOX_A[1], BOX_A[2], BOX_A[3])),  # NMS-suppressed by q0
    ("table", 4.0, BOX_C),  # score 0.12 < box_threshold
    ("wall", 9.0, (0.5, 0.5, 1.0, 1.0)),  # covers the whole image > max_box_area
    ("chair", 8.0, BOX_C),  # chair
    (".", 9.0, BOX_C),  # a separator token: no class
)


def const(name, array):
    return oh.make_node("Constant", [], [name], value=numpy_helper.from_array(np.asarray(array),
                                                                             name))


def save(path, nodes, inputs, outputs):
    graph = oh.make_graph(nodes, path.stem, inputs, outputs)
    model = oh.make_model(graph, opset_imports=[oh.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return str(path)


def make_gdino(path, vocab_ids, mask_type=T.BOOL):
    """Logits high where input_ids equal each query's target word; constant boxes."""
    targets = np.array([vocab_ids[q[0]] for q in QUERIES], np.int64).reshape(1, -1, 1)
    scales = np.array([q[1] for q in QUERIES], np.float32).reshape(1, -1, 1)
    boxes = np.array([q[2] for q in QUERIES], np.float32)[None]
    vi = oh.make_tensor_value_info
    inputs = [vi("img", T.FLOAT, [1, 3, "h", "w"]), vi("input_ids", T.INT64, [1, "L"]),
              vi("attention_mask", mask_type, [1, "L"]), vi("position_ids", T.INT64, [1, "L"]),
              vi("token_type_ids", T.INT64, [1, "L"]),
              vi("text_token_mask", T.BOOL, [1, "L", "L"])]
    outputs = [vi("logits", T.FLOAT, [1, len(QUERIES), 256]),
               vi("boxes", T.FLOAT, [1, len(QUERIES), 4])]
    nodes = [
        const("axes1", np.array([1], np.int64)), const("targets", targets),
        const("scales", scales), const("bias", np.array(-6.0, np.float32)),
        const("boxes_c", boxes), const("s1", np.array([1], np.int64)),
        const("e2", np.array([2], np.int64)), const("max_len", np.array([256], np.int64)),
        const("zeros5", np.zeros(5, np.int64)), const("padval", np.array(-10.0, np.float32)),
        oh.make_node("Unsqueeze", ["input_ids", "axes1"], ["ids3"]),
        oh.make_node("Equal", ["ids3", "targets"], ["eq"]),
        oh.make_node("Cast", ["eq"], ["eqf"], to=T.FLOAT),
        oh.make_node("Mul", ["eqf", "scales"], ["scaled"]),
        oh.make_node("Add", ["scaled", "bias"], ["lg"]),
        oh.make_node("Shape", ["input_ids"], ["shape"]),
        oh.make_node("Slice", ["shape", "s1", "e2"], ["L"]),
        oh.make_node("Sub", ["max_len", "L"], ["padn"]),
        oh.make_node("Concat", ["zeros5", "padn"], ["pads"], axis=0),
        oh.make_node("Pad", ["lg", "pads", "padval"], ["logits"]),
        oh.make_node("Identity", ["boxes_c"], ["boxes"]),
    ]
    return save(path, nodes, inputs, outputs)


def make_sam_encoder(path):
    vi = oh.make_tensor_value_info
    nodes = [const("shape", np.array([1, 256, 64, 64], np.int64)),
             oh.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[16, 16],
                          strides=[16, 16]),
             oh.make_node("ReduceMean", ["pooled"], ["grey"], axes=[1], keepdims=1),
             oh.make_node("Expand", ["grey", "shape"], ["image_embeddings"])]
    return save(path, nodes, [vi("image", T.FLOAT, [1, 3, 1024, 1024])],
                [vi("image_embeddings", T.FLOAT, [1, 256, 64, 64])])


def make_sam_decoder(path):
    """Mask logits +1 inside the prompt box (mapped back to the original frame), -1 outside."""
    vi = oh.make_tensor_value_info
    inputs = [vi("image_embeddings", T.FLOAT, [1, 256, 64, 64]),
              vi("point_coords", T.FLOAT, [1, "n", 2]), vi("point_labels", T.FLOAT, [1, "n"]),
              vi("mask_input", T.FLOAT, [1, 1, 256, 256]), vi("has_mask_input", T.FLOAT, [1]),
              vi("orig_im_size", T.FLOAT, [2])]
    outputs = [vi("masks", T.FLOAT, [1, 1, "H", "W"]), vi("iou_predictions", T.FLOAT, [1, 1])]
    i64 = lambda *v: np.array(v, np.int64)  # noqa: E731
    nodes = [const("k1024", np.array(1024.0, np.float32)), const("two", np.array(2.0, np.float32)),
             const("one", np.array(1.0, np.float32)),
             const("iou", np.full((1, 1), 0.9, np.float32)),
             const("z", i64(0)), const("o", i64(1)), const("o2", i64(2)),
             const("zero_s", np.array(0, np.int64)), const("one_s", np.array(1, np.int64)),
             const("shape4", i64(1, 1, 1, 1)), const("pre", i64(1, 1)), const("post", i64(1)),
             oh.make_node("ReduceMax", ["orig_im_size"], ["longest"], keepdims=0),
             oh.make_node("Div", ["longest", "k1024"], ["scale"]),
             oh.make_node("Mul", ["point_coords", "scale"], ["pc"])]
    for name, (box, axis) in {"x0": (0, 0), "y0": (0, 1), "x1": (1, 0), "y1": (1, 1)}.items():
        nodes += [const(f"{name}_s", i64(0, box, axis)),
                  const(f"{name}_e", i64(1, box + 1, axis + 1)),
                  oh.make_node("Slice", ["pc", f"{name}_s", f"{name}_e"], [f"{name}_3"]),
                  oh.make_node("Reshape", [f"{name}_3", "shape4"], [name])]
    for name, lo, hi in (("H", "z", "o"), ("W", "o", "o2")):
        nodes += [oh.make_node("Slice", ["orig_im_size", lo, hi], [f"{name}f"]),
                  oh.make_node("Cast", [f"{name}f"], [f"{name}1"], to=T.INT64),
                  oh.make_node("Squeeze", [f"{name}1"], [f"{name}s"]),
                  oh.make_node("Range", ["zero_s", f"{name}s", "one_s"], [f"{name}r"]),
                  oh.make_node("Cast", [f"{name}r"], [f"{name}rf"], to=T.FLOAT)]
    nodes += [oh.make_node("Concat", ["pre", "H1", "post"], ["ys_shape"], axis=0),
              oh.make_node("Concat", ["pre", "post", "W1"], ["xs_shape"], axis=0),
              oh.make_node("Reshape", ["Hrf", "ys_shape"], ["ys"]),
              oh.make_node("Reshape", ["Wrf", "xs_shape"], ["xs"]),
              oh.make_node("GreaterOrEqual", ["xs", "x0"], ["a"]),
              oh.make_node("LessOrEqual", ["xs", "x1"], ["b"]),
              oh.make_node("GreaterOrEqual", ["ys", "y0"], ["c"]),
              oh.make_node("LessOrEqual", ["ys", "y1"], ["d"]),
              oh.make_node("And", ["a", "b"], ["ab"]), oh.make_node("And", ["c", "d"], ["cd"]),
              oh.make_node("And", ["ab", "cd"], ["inside"]),
              oh.make_node("Cast", ["inside"], ["insf"], to=T.FLOAT),
              oh.make_node("Mul", ["insf", "two"], ["ins2"]),
              oh.make_node("Sub", ["ins2", "one"], ["masks"]),
              oh.make_node("Identity", ["iou"], ["iou_predictions"])]
    return save(path, nodes, inputs, outputs)


def make_dinov2(path, channels=5, cls_token=True):
    """Patch tokens = per-patch mean of input channel c % 3 (a 14 x 14 stride-14 conv)."""
    weight = np.zeros((channels, 3, 14, 14), np.float32)
    for c in range(channels):
        weight[c, c % 3] = 1.0 / 196
    vi = oh.make_tensor_value_info
    nodes = [const("w", weight), const("shape", np.array([1, channels, -1], np.int64)),
             oh.make_node("Conv", ["pixel_values", "w"], ["conv"], strides=[14, 14]),
             oh.make_node("Reshape", ["conv", "shape"], ["flat"]),
             oh.make_node("Transpose", ["flat"], ["tokens"], perm=[0, 2, 1])]
    if cls_token:
        nodes += [const("cls", np.full((1, 1, channels), 7.0, np.float32)),
                  oh.make_node("Concat", ["cls", "tokens"], ["last_hidden_state"], axis=1)]
    else:
        nodes += [oh.make_node("Identity", ["tokens"], ["last_hidden_state"])]
    return save(path, nodes, [vi("pixel_values", T.FLOAT, [1, 3, "h", "w"])],
                [vi("last_hidden_state", T.FLOAT, [1, "t", channels])])


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx")
    (d / "vocab.txt").write_text("\n".join(VOCAB) + "\n")
    ids = {w: i for i, w in enumerate(VOCAB)}
    return {"groundingdino": make_gdino(d / "gdino.onnx", ids), "vocab": str(d / "vocab.txt"),
            "sam_encoder": make_sam_encoder(d / "sam_enc.onnx"),
            "sam_decoder": make_sam_decoder(d / "sam_dec.onnx"),
            "dinov2": make_dinov2(d / "dinov2.onnx")}


def onnx_config(models, **extra):
    over = {"data.classes": CLASSES, "perception.masks.backend": "onnx",
            "perception.features.backend": "onnx", "perception.features.pca_dim": 3,
            "perception.features.pca_samples": 1000}
    over.update({f"perception.onnx.{k}": v for k, v in models.items()})
    over.update(extra)
    return load_config(str(CONFIGS / "smoke.py"), over)


def frame() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (H, W, 3)).astype(np.uint8)


def test_phrase_masks_match_the_export_example():
    # IDEA-Research demo/export_openvino.py: "the running dog ." -> [CLS] the running dog . [SEP]
    ids = np.array([101, 1996, 2770, 3899, 1012, 102])
    mask, pos = gs.phrase_masks(ids, np.array([101, 102, 1012, 1029]))
    np.testing.assert_array_equal(pos, [0, 0, 1, 2, 3, 0])
    want = np.eye(6, dtype=bool)
    want[1:5, 1:5] = True
    np.testing.assert_array_equal(mask, want)


def test_prompt_tokens_map_to_classes(models):
    registry = ClassRegistry.from_specs(CLASSES)
    text = gs.tokenize_prompts(gs.load_tokenizer(models["vocab"]), registry)
    words = [VOCAB[i] for i in text["input_ids"][0]]
    assert words == ["[CLS]", "wall", ".", "chair", ".", "sofa", ".", "couch", ".", "table",
                     ".", "[SEP]"]
    np.testing.assert_array_equal(text["token_class"], [0, 1, 0, 2, 0, 3, 0, 3, 0, 4, 0, 0])
    np.testing.assert_array_equal(text["position_ids"][0], [0, 0, 1, 0, 1, 0, 1, 0, 1, 0, 1, 0])


def test_gdino_resize_follows_randomresize():
    assert gs.gdino_size((480, 640)) == (800, 1066)
    assert gs.gdino_size((100, 1000)) == (133, 1330)  # long side capped: short = round(133.3)


def test_grounded_sam_masks_land_on_the_box_with_the_prompt_class(models):
    config = onnx_config(models)
    model = gs.GroundedSAM.from_config(config)
    dets = model(frame(), 0, "f0")
    registry = ClassRegistry.from_specs(CLASSES)
    assert sorted(registry.names[d.class_id - 1] for d in dets) == ["chair", "sofa"]
    want_a = np.zeros((H, W), bool)
    want_a[12:36, 16:48] = True
    want_c = np.zeros((H, W), bool)
    want_c[30:46, 2:10] = True
    by_class = {registry.names[d.class_id - 1]: d for d in dets}
    np.testing.assert_array_equal(by_class["sofa"].mask, want_a)
    np.testing.assert_array_equal(by_class["chair"].mask, want_c)
    assert by_class["sofa"].score == pytest.approx(1 / (1 + np.exp(-2.0)), abs=1e-5)


def test_detector_with_int64_attention_mask_still_runs(models, tmp_path):
    ids = {w: i for i, w in enumerate(VOCAB)}
    path = make_gdino(tmp_path / "gd_int.onnx", ids, mask_type=T.INT64)
    model = gs.GroundedSAM.from_config(onnx_config(models, **{
        "perception.onnx.groundingdino": path}))
    xyxy, cls, score = model.detect(frame())
    np.testing.assert_array_equal(np.sort(cls), [2, 3])


def test_onnx_backends_through_the_perception_stage(models, tmp_path):
    config = onnx_config(models)
    n = 3
    scene = Scene(rgb=np.stack([frame()] * n), depth=np.ones((n, H, W), np.float32),
                  K=np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]),
                  c2w=np.tile(np.eye(4), (n, 1, 1)), names=["a", "b", "c"], name="onnx")
    run_perception(scene, config, tmp_path)
    labels, feats = load_perception(tmp_path)
    sofa, chair = 3, 2
    assert labels[0].semantic[20, 30] == sofa and labels[0].semantic[40, 5] == chair
    assert labels[0].semantic[2, 60] == 0  # the whole-image 'wall' box was dropped
    assert labels[0].num_instances == 2
    assert feats.shape == (n, 4, 5, 3)  # ceil(48 / 14) x ceil(64 / 14) cells, pca_dim 3


def test_dinov2_grid_with_and_without_cls(models, tmp_path):
    rgb = frame()
    with_cls = DINOv2(models["dinov2"])(rgb, 0, "f")
    without = DINOv2(make_dinov2(tmp_path / "nocls.onnx", cls_token=False))(rgb, 0, "f")
    assert with_cls.shape == (4, 5, 5)
    np.testing.assert_allclose(with_cls, without, atol=1e-6)
    # channel 0 = the normalised red mean of each 14 x 14 patch of the resized 56 x 70 image
    import cv2
    red = (cv2.resize(rgb, (70, 56), interpolation=cv2.INTER_LINEAR)[..., 0] / 255.0
           - 0.485) / 0.229
    np.testing.assert_allclose(with_cls[..., 0], red.reshape(4, 14, 5, 14).mean((1, 3)),
                               atol=1e-4)
    with pytest.raises(ValueError, match="expected"):
        tokens_to_grid(np.zeros((1, 3, 5)), (4, 5))


def test_missing_or_wrong_model_files_are_named(models, tmp_path):
    bad = onnx_config(models, **{"perception.onnx.sam_encoder": str(tmp_path / "nope.onnx")})
    with pytest.raises(FileNotFoundError, match="perception.onnx.sam_encoder"):
        gs.GroundedSAM.from_config(bad)
    wrong = onnx_config(models, **{"perception.onnx.groundingdino": models["sam_encoder"]})
    with pytest.raises(ValueError, match=r"inputs \['image'\], expected exactly"):
        gs.GroundedSAM.from_config(wrong)
    with pytest.raises(FileNotFoundError, match="vocab"):
        gs.GroundedSAM.from_config(onnx_config(models, **{"perception.onnx.vocab": ""}))


def test_upsample_low_res_mask_crops_the_padding():
    low = np.full((256, 256), -1.0, np.float32)
    low[:64, :128] = 1.0  # the top-left quarter of the resized content (256 x 192 of 1024)
    hw, inner = (48, 64), (768, 1024)
    up = gs.upsample_mask(low, hw, inner) > 0
    assert up.shape == hw
    # a third of the content rows x half the columns -> the frame's top-left 16 x 32 pixels
    assert up[:15, :31].all() and not up[17:].any() and not up[:, 33:].any()
