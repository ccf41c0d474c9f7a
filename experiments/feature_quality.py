"""How much the feature backends know about class: a linear / centroid probe on patch cells.

  python experiments/feature_quality.py [--config configs/synthetic_room.py] [--seeds 0,1,2]
                                        [--frames 40] [--backends simulated,oracle]

For each seed, renders the scene with `--frames` frames, computes every backend's 384-d
feature map per frame, labels each feature cell with the majority ground-truth class of its
pixels (cells whose majority is void are left out), trains two probes on the cells of the
training frames and scores them on the cells of the held-out frames (config.data.test_every):
  centroid   nearest class centroid of the standardised features (sklearn NearestCentroid)
  logistic   multinomial logistic regression of the standardised features
each as accuracy over cells, balanced accuracy (mean of the per-class recalls: the big stuff
classes do not dominate) and, for the logistic probe, recall per class (mean over seeds).
Baselines on the same cells: `majority` (always the most frequent training class) and the
`rgb_mean` feature set (the cell's mean RGB, 3-d). Prints one JSON object: `summary` (mean /
sample std over seeds) and `per_seed` (with each backend's milliseconds per frame).
The probe sees ground truth; the features under `simulated` never do (`oracle` does).
"""

import copy
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402
from ml_collections import config_flags  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file(
    "config", "configs/synthetic_room.py", "Experiment config file (configs/*.py[:arg]).",
    lock_config=True)
_SEEDS = flags.DEFINE_list("seeds", ["0", "1", "2"], "Scene / feature seeds.")
_FRAMES = flags.DEFINE_integer("frames", 40, "data.synthetic.num_frames of each scene.")
_BACKENDS = flags.DEFINE_list("backends", ["simulated", "oracle"],
                              "perception.features.backend values to probe.")


def cell_majority(semantic: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """int64 [h, w]: the most frequent class id of each feature cell's pixels (semantic [H, W])."""
    from panrecon_jax.perception.simulated_features import one_hot_pool

    ids, frac = one_hot_pool(semantic, hw)
    return ids[frac.argmax(-1)]


def probe_accuracies(x_train, y_train, x_test, y_test) -> dict:
    """Per probe: accuracy, balanced accuracy (mean recall over classes), recall per class.

    Probes are fitted on the train cells, scored on the test cells (x [n, c], y int [n]).
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.metrics import balanced_accuracy_score
    from sklearn.neighbors import NearestCentroid
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    probes = {"centroid": make_pipeline(StandardScaler(), NearestCentroid()),
              "logistic": make_pipeline(StandardScaler(), LogisticRegression(max_iter=1000))}
    out = {}
    for name, probe in probes.items():
        guess = probe.fit(x_train, y_train).predict(x_test)
        out[name] = float(np.mean(guess == y_test))
        out[name + "_balanced"] = float(balanced_accuracy_score(y_test, guess))
        out[name + "_recall"] = {int(c): float(np.mean(guess[y_test == c] == c))
                                 for c in np.unique(y_test)}
    return out


def seed_result(config, seed: int, backends) -> dict:
    """Accuracies of every feature set on one seed's scene, and the pixel backend's timing."""
    from panrecon_jax.data.load import load_scene
    from panrecon_jax.perception.features import area_pool, feature_grid
    from panrecon_jax.perception.stage import make_feature_model

    cfg = copy.deepcopy(config)
    cfg.seed = seed
    cfg.data.synthetic.num_frames = _FRAMES.value
    scene = load_scene(cfg)
    if not scene.has_labels:
        raise ValueError(f"scene {scene.name!r}: the probe needs ground-truth labels")
    train, test = scene.split(int(cfg.data.test_every))
    hw = feature_grid((scene.height, scene.width))
    labels = np.stack([cell_majority(np.asarray(scene.semantic[i], np.int64), hw)
                       for i in range(scene.num_frames)])
    rgbs = [np.asarray(scene.rgb[i]) for i in range(scene.num_frames)]
    sets = {"rgb_mean": np.stack([area_pool(r.astype(np.float32), hw) for r in rgbs])}
    ms = {}
    for backend in backends:
        cfg.perception.features.backend = backend
        model = make_feature_model(scene, cfg)
        t0 = time.perf_counter()
        sets[backend] = np.stack([model(r, i, n) for i, (r, n) in
                                  enumerate(zip(rgbs, scene.names))])
        ms[backend] = 1000.0 * (time.perf_counter() - t0) / scene.num_frames

    def cells(feats, frames):
        x = feats[frames].reshape(-1, feats.shape[-1])
        y = labels[frames].reshape(-1)
        return x[y > 0], y[y > 0]

    y_train, y_test = cells(sets["rgb_mean"], train)[1], cells(sets["rgb_mean"], test)[1]
    counts = np.bincount(y_train)
    out = {"majority": float(np.mean(y_test == counts.argmax()))}
    for name, feats in sets.items():
        out[name] = probe_accuracies(*cells(feats, train), *cells(feats, test))
    return {"accuracy": out, "class_names": dict(enumerate(["void", *scene.classes.names])),
            "ms_per_frame": ms, "train_cells": int(len(y_train)),
            "test_cells": int(len(y_test)), "classes_present": int((counts > 0).sum())}


def mean_std(values) -> dict:
    """{'mean', 'std'} of per-seed values (sample std, ddof 1; 0 for one seed)."""
    v = np.asarray(list(values), np.float64)
    return {"mean": round(float(v.mean()), 4),
            "std": round(float(v.std(ddof=1)) if len(v) > 1 else 0.0, 4)}


def summarise(per_seed: dict, names) -> dict:
    """Mean / std over seeds of every probe score; per-class recall averaged where present."""
    runs = list(per_seed.values())
    summary = {"majority": mean_std(r["accuracy"]["majority"] for r in runs)}
    class_names = {int(k): v for k, v in runs[0]["class_names"].items()}
    for name in names:
        summary[name] = {probe: mean_std(r["accuracy"][name][probe] for r in runs)
                         for probe in ("centroid", "centroid_balanced", "logistic",
                                       "logistic_balanced")}
        recalls = [{int(c): v for c, v in r["accuracy"][name]["logistic_recall"].items()}
                   for r in runs]
        summary[name]["logistic_recall"] = {
            class_names[c]: round(float(np.mean([r[c] for r in recalls if c in r])), 3)
            for c in sorted({c for r in recalls for c in r})}
    return summary


def main(argv):
    del argv
    config = _CONFIG.value
    seeds = [int(s) for s in _SEEDS.value]
    per_seed = {s: seed_result(config, s, _BACKENDS.value) for s in seeds}
    summary = summarise(per_seed, ["rgb_mean", *_BACKENDS.value])
    print(json.dumps({"config": config.name, "frames": _FRAMES.value, "seeds": seeds,
                      "test_every": int(config.data.test_every),
                      "frame_hw": [int(config.data.synthetic.height),
                                   int(config.data.synthetic.width)],
                      "summary": summary, "per_seed": per_seed}, indent=1))


if __name__ == "__main__":
    app.run(main)
