"""The `precomputed` backend: masks and features written by any external tool, validated.

On-disk format (one folder, config.perception.precomputed.path; the perception stage writes
its own results in the same format under <workdir>/perception/):

    <name>.instance.png   uint16 (or uint8) [H, W], the frame's size: 0 = no instance,
                          k = the instance listed with "id": k in <name>.json
    <name>.json           {"instances": [{"id": 1, "class": "chair", "score": 0.9}, ...]}
                          "class" is a class name of the prompt list (config.data.classes)
                          or one of its prompt words ("couch" -> sofa); "score" in [0, 1];
                          extra keys (e.g. "class_id", "phrase") are ignored
    <name>.semantic.png   optional uint16 [H, W]: semantic ids 1..C in prompt-list order,
                          0 = unknown
    <name>.npy            optional float [h, w, c] dense features (e.g. DINOv2 patch tokens
                          reshaped to the patch grid); cell (i, j) is centred at pixel
                          ((j + 0.5) * W / w - 0.5, (i + 0.5) * H / h - 0.5)

<name> is the scene's frame name (Scene.names). Every id in the PNG must be listed in the
JSON; ids need not be contiguous (they are renumbered 1..M in id order). Instances of stuff
classes (a "wall" mask) give semantics but no instance. Without <name>.semantic.png the
semantic map is the class of each instance's pixels (0 elsewhere); with it, the file gives
the semantics of every pixel outside thing instances, and thing-instance pixels take their
instance's class.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.perception.label_prep import Detection
from panrecon_jax.perception.labels import FrameLabels
from panrecon_jax.workdir import read_image, read_json, write_json, write_png


def frame_paths(folder: str | Path, name: str) -> dict[str, Path]:
    folder = Path(folder)
    return {"instance": folder / f"{name}.instance.png", "json": folder / f"{name}.json",
            "semantic": folder / f"{name}.semantic.png", "features": folder / f"{name}.npy"}


def require_frame_files(paths: dict[str, Path], name: str) -> None:
    """Name the missing file when a frame lacks its instance PNG or JSON (both are required)."""
    for key in ("instance", "json"):
        if not paths[key].is_file():
            raise FileNotFoundError(f"{paths[key]}: missing for frame {name!r} (every frame "
                                    f"needs <name>.instance.png and <name>.json)")


def resolve_class(registry: ClassRegistry, word: str) -> int:
    """Class id of a class name or an exact prompt word; 0 when neither."""
    cid = registry.id_of(str(word))
    if cid:
        return cid
    w = str(word).strip().lower()
    return next((i + 1 for i, c in enumerate(registry.classes) if w in c.prompts), 0)


def write_frame_labels(folder: str | Path, name: str, labels: FrameLabels,
                       registry: ClassRegistry, *, phrases: list[str] | None = None) -> None:
    """Write one frame in the format above (PNGs first, the JSON last: it marks completion)."""
    paths = frame_paths(folder, name)
    write_png(paths["semantic"], labels.semantic)
    write_png(paths["instance"], labels.instance)
    items = []
    for i in range(1, labels.num_instances + 1):
        cid = int(labels.instance_class[i])
        item = {"id": i, "class_id": cid, "class": registry.names[cid - 1],
                "score": round(float(labels.instance_score[i]), 6)}
        if phrases:
            item["phrase"] = phrases[i - 1]
        items.append(item)
    write_json(paths["json"], {"instances": items})


def _read_label_png(path: Path, hw: tuple[int, int] | None, what: str) -> np.ndarray:
    image = read_image(path, unchanged=True)
    if image.ndim != 2 or image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: {what} must be a single-channel uint16 (or uint8) PNG, got "
                         f"{image.dtype} of shape {image.shape}")
    if hw is not None and image.shape != tuple(hw):
        raise ValueError(f"{path}: {what} is {image.shape[1]}x{image.shape[0]} (WxH) but the "
                         f"frame is {hw[1]}x{hw[0]}")
    return image.astype(np.int64)


def read_instances(path: Path, registry: ClassRegistry):
    """(ids int64 [K], class ids int64 [K], scores float64 [K]) from a frame JSON."""
    doc = read_json(path)
    items = doc.get("instances") if isinstance(doc, dict) else None
    if not isinstance(items, list):
        raise ValueError(f'{path}: expected {{"instances": [{{"id": 1, "class": "chair", '
                         f'"score": 0.9}}, ...]}}')
    ids, classes, scores = [], [], []
    for k, item in enumerate(items):
        if not isinstance(item, dict) or not {"id", "class", "score"} <= set(item):
            raise ValueError(f'{path}: instance {k} needs "id", "class" and "score", got {item!r}')
        cid = resolve_class(registry, item["class"])
        if not cid:
            raise ValueError(f"{path}: instance {item['id']} has class {item['class']!r}, which "
                             f"is neither a class nor a prompt word of {registry.names}")
        try:
            iid, score = int(item["id"]), float(item["score"])
        except (TypeError, ValueError):
            raise ValueError(f"{path}: instance {k}: id must be an integer and score a number, "
                             f"got {item['id']!r}, {item['score']!r}") from None
        if iid < 1 or not np.isfinite(score) or not 0.0 <= score <= 1.0:
            raise ValueError(f"{path}: instance {k}: id must be >= 1 and score in [0, 1], got "
                             f"id {iid}, score {score}")
        ids.append(iid)
        classes.append(cid)
        scores.append(score)
    ids = np.array(ids, np.int64)
    uniq, counts = np.unique(ids, return_counts=True)
    dup = uniq[counts > 1]
    if dup.size:
        raise ValueError(f"{path}: instance ids listed more than once: {dup.tolist()}")
    return ids, np.array(classes, np.int64), np.array(scores, np.float64)


def read_frame_labels(folder: str | Path, name: str, registry: ClassRegistry,
                      hw: tuple[int, int] | None = None) -> FrameLabels:
    """Read and validate one frame of the format above; hw = (H, W) expected, if known."""
    paths = frame_paths(folder, name)
    require_frame_files(paths, name)
    inst = _read_label_png(paths["instance"], hw, "instance map")
    ids, classes, scores = read_instances(paths["json"], registry)
    present = np.unique(inst[inst > 0])
    missing = np.setdiff1d(present, ids)
    if missing.size:
        raise ValueError(f"{paths['instance']}: ids {missing[:20].tolist()} are in the PNG but "
                         f"not listed in {paths['json'].name}")
    order = np.argsort(ids)
    ids, classes, scores = ids[order], classes[order], scores[order]
    is_thing = registry.thing_mask()[classes]
    lut_size = int(max(ids.max(initial=0), inst.max(initial=0))) + 1
    class_of = np.zeros(lut_size, np.int64)
    class_of[ids] = classes
    new_id = np.zeros(lut_size, np.int64)
    new_id[ids[is_thing]] = np.arange(1, int(is_thing.sum()) + 1)
    instance = new_id[inst]
    if paths["semantic"].is_file():
        semantic = _read_label_png(paths["semantic"], inst.shape, "semantic map")
        if semantic.max(initial=0) > registry.num_classes:
            raise ValueError(f"{paths['semantic']}: semantic id {semantic.max()} outside "
                             f"0..{registry.num_classes} (the prompt list)")
        semantic = np.where(instance > 0, class_of[inst], semantic)
    else:
        semantic = class_of[inst]
    return FrameLabels(semantic=semantic, instance=instance,
                       instance_class=np.concatenate([[0], classes[is_thing]]),
                       instance_score=np.concatenate([[0.0], scores[is_thing]]))


def read_features(folder: str | Path, name: str) -> np.ndarray:
    """float32 [h, w, c] features of one frame from <name>.npy, validated."""
    path = frame_paths(folder, name)["features"]
    if not path.is_file():
        raise FileNotFoundError(f"{path}: feature file missing for frame {name!r}")
    try:
        feat = np.load(path, allow_pickle=False)
    except ValueError as e:
        raise ValueError(f"{path}: not a NumPy array file ({e})") from None
    if feat.ndim != 3 or feat.dtype.kind != "f":
        raise ValueError(f"{path}: features must be float [h, w, c], got {feat.dtype} "
                         f"{feat.shape}")
    if not np.isfinite(feat).all():
        raise ValueError(f"{path}: features contain NaN or inf")
    return feat.astype(np.float32)


class PrecomputedMasks:
    """Mask model that reads the format above; `frame_labels` gives the labels directly."""

    def __init__(self, folder: str | Path, registry: ClassRegistry,
                 frame_hw: tuple[int, int] | None = None):
        self.folder = Path(folder)
        if not str(folder) or not self.folder.is_dir():
            raise FileNotFoundError(f"perception.precomputed.path={str(folder)!r}: folder not "
                                    "found")
        self.registry = registry
        self.frame_hw = frame_hw

    def frame_labels(self, rgb: np.ndarray, index: int, name: str) -> FrameLabels:
        hw = tuple(np.shape(rgb)[:2]) if rgb is not None else self.frame_hw
        return read_frame_labels(self.folder, name, self.registry, hw)

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> list[Detection]:
        """Non-overlapping detections: one per thing instance, one per id-less class region."""
        labels = self.frame_labels(rgb, index, name)
        dets = [Detection(labels.instance == i, int(labels.instance_class[i]),
                          float(labels.instance_score[i]))
                for i in range(1, labels.num_instances + 1)]
        rest = (labels.instance == 0) & (labels.semantic > 0)
        dets += [Detection(rest & (labels.semantic == c), int(c), 0.0)
                 for c in np.unique(labels.semantic[rest])]
        return dets


class PrecomputedFeatures:
    """Feature model reading <name>.npy from the precomputed folder."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        if not str(folder) or not self.folder.is_dir():
            raise FileNotFoundError(f"perception.precomputed.path={str(folder)!r}: folder not "
                                    "found")

    def __call__(self, rgb: np.ndarray, index: int, name: str) -> np.ndarray:
        return read_features(self.folder, name)
