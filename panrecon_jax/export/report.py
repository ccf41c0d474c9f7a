"""The run's eval/report.md and eval/report_data.json: paper-style tables, stage times, figures.

Metric keys (case-insensitive; nested dicts allowed: 'a': {'b': x} is tried as a_b, then b):
  fractions in [0, 1], shown as percent with 2 decimals:
    pq, sq, rq (scene-level PQ^s), pq_th, pq_st, miou, macc, mcov, mwcov, fscore (at 5 cm),
    mesh_miou, mesh_mcov (per-vertex labels against the GT mesh);
  distances, shown in cm with 2 decimals: acc, comp, chamfer_l1 with unit suffix _m (metres)
    or _cm (e.g. acc_m, chamfer_l1_cm).
So the dicts of panrecon_jax.evaluation can be passed as they are, merged or nested. Other
scalars are shown as given in an "Other metrics" table; arrays and strings are left out of
the page (report_data.json keeps everything); any `per_class` mapping ({class id or name:
{metric: value}}) becomes a per-class table.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.export import figures as figs
from panrecon_jax.workdir import write_bytes, write_json, write_png

# (canonical key, name as in the paper, kind); aliases map other spellings onto the key.
PANOPTIC_2D = (("pq", "PQ^s", "fraction"), ("sq", "SQ", "fraction"), ("rq", "RQ", "fraction"),
               ("miou", "mIoU", "fraction"), ("macc", "mAcc", "fraction"),
               ("mcov", "mCov", "fraction"), ("mwcov", "mWCov", "fraction"))
MESH_GEOMETRY = (("acc", "Acc (cm)", "distance"), ("comp", "Comp (cm)", "distance"),
                 ("chamfer_l1", "Chamfer-L1 (cm)", "distance"),
                 ("fscore", "F-score@5cm", "fraction"))
THING_STUFF = (("pq_th", "PQ^th", "fraction"), ("pq_st", "PQ^st", "fraction"))
MESH_LABELS = (("mesh_miou", "mesh mIoU", "fraction"), ("mesh_mcov", "mesh mCov", "fraction"))
SECTIONS = (("2D panoptic, semantic and instance segmentation (test views)", PANOPTIC_2D),
            ("Things and stuff", THING_STUFF), ("Mesh geometry", MESH_GEOMETRY),
            ("Mesh labels (per vertex)", MESH_LABELS))
ALIASES = {"pqs": "pq", "pq_s": "pq", "panoptic_quality": "pq", "mw_cov": "mwcov",
           "m_wcov": "mwcov", "chamfer": "chamfer_l1", "chamferl1": "chamfer_l1",
           "accuracy": "acc", "completeness": "comp", "f_score": "fscore",
           "fscore_5cm": "fscore", "f_score_5cm": "fscore", "fscore5cm": "fscore",
           "mesh_acc": "acc", "mesh_comp": "comp", "mesh_chamfer_l1": "chamfer_l1",
           "mesh_fscore": "fscore"}
PROTOCOLS = {
    "panoptic_lifting": "Panoptic Lifting's scene-level PQ^s: all test frames concatenated, a "
                        "segment is a (class, id) pair across the scene, stuff is one segment "
                        "per class, a match needs the same class and IoU > 0.5, void is out of "
                        "the union and predictions mostly on void are not false positives; "
                        "mean over classes.",
    "authors": "the PanopticRecon authors' protocol: as Panoptic Lifting's but a match needs "
               "IoU > 0.1 and classes absent from the ground truth count 0.",
}


def _flatten(metrics: Mapping[str, Any], prefix: str = "") -> tuple[dict, dict]:
    """({'a/b': scalar-or-other}, {'a/per_class': per-class mapping}) of a nested dict."""
    flat, per_class = {}, {}
    for key, value in metrics.items():
        name = f"{prefix}/{key}" if prefix else str(key)
        if str(key) == "per_class" and isinstance(value, Mapping):
            per_class[name] = value
        elif isinstance(value, Mapping):
            sub_flat, sub_per_class = _flatten(value, name)
            flat.update(sub_flat)
            per_class.update(sub_per_class)
        else:
            flat[name] = value
    return flat, per_class


def _canonical(key: str) -> tuple[str, float] | None:
    """(canonical key, factor to cm) of a metric name, or None if unknown.

    A nested name 'a/b/c' is tried as 'a_b_c', then 'b_c', then 'c'.
    """
    kinds = {key_: kind for _, rows in SECTIONS for key_, _, kind in rows}
    parts = key.split("/")
    for i in range(len(parts)):
        raw = "_".join(parts[i:]).lower()
        k = re.sub(r"[^a-z0-9]+", "_", raw).strip("_")
        factor = None
        for suffix, f in (("_cm", 1.0), ("_m", 100.0)):
            if k.endswith(suffix) and ALIASES.get(k, k) not in kinds:
                k, factor = k[: -len(suffix)], f
                break
        k = ALIASES.get(k, k)
        if k not in kinds:
            continue
        if kinds[k] == "distance" and factor is None:
            raise ValueError(f"metric {key!r}: distances need a unit suffix, _m or _cm")
        return k, 1.0 if factor is None else factor
    return None


def _number(key: str, value: Any) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"metric {key!r}: expected a number, got {value!r}") from None


def _percent(key: str, value: float) -> str:
    if math.isnan(value):
        return "n/a"
    if not -1e-6 <= value <= 1.0 + 1e-6:
        raise ValueError(f"metric {key!r}: expected a fraction in [0, 1], got {value}")
    return f"{100.0 * value:.2f}"


def _is_scalar(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating, bool)) or (
        isinstance(value, np.ndarray) and value.ndim == 0)


def normalise_metrics(metrics: Mapping[str, Any]
                      ) -> tuple[dict[str, str], dict[str, Any], dict[str, Mapping]]:
    """(formatted paper metrics {canonical key: text}, other scalars {key: value},
    per-class tables {key: mapping}); arrays and strings are not tabulated."""
    known, other = {}, {}
    kinds = {k: kind for _, rows in SECTIONS for k, _, kind in rows}
    flat, per_class = _flatten(metrics)
    for key, value in flat.items():
        canon = _canonical(key)
        if canon is None:
            if _is_scalar(value):
                other[key] = value
            continue
        k, factor = canon
        if k in known:
            raise ValueError(f"metric {key!r}: {k} is given twice")
        v = _number(key, value)
        if kinds[k] == "fraction":
            known[k] = _percent(key, v)
        else:
            known[k] = "n/a" if math.isnan(v) else f"{v * factor:.2f}"
    return known, other, per_class


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]


def _seconds(s: float) -> str:
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


def _timings_table(timings: Mapping[str, Any]) -> list[str]:
    values = {k: _number(f"timings.{k}", v) for k, v in timings.items()}
    bad = [k for k, v in values.items() if not (v >= 0 and math.isfinite(v))]
    if bad:
        raise ValueError(f"timings: seconds must be finite and >= 0, bad for {bad}")
    total = sum(values.values())
    rows = [(k, _seconds(v), f"{100 * v / total:.1f}" if total > 0 else "n/a")
            for k, v in values.items()]
    return _table(("stage", "time", "share (%)"), rows + [("**total**", _seconds(total), "")])


def _per_class_table(name: str, per_class: Mapping[Any, Mapping[str, Any]],
                     classes: ClassRegistry | None) -> list[str]:
    """Rows per class (int ids named through `classes`); fraction metrics as percent."""
    columns: list[str] = []
    for values in per_class.values():
        if not isinstance(values, Mapping):
            raise ValueError(f"metrics {name}: expected {{class: {{metric: value}}}}")
        columns += [k for k in values if k not in columns and _is_scalar(values[k])]
    fractions = {"pq", "sq", "rq", "iou", "acc", "miou", "macc", "mcov", "mwcov"}

    def cell(cls, col, value):
        if col in fractions:
            return _percent(f"{name}.{cls}.{col}", _number(col, value))
        return f"{value:.4g}" if isinstance(value, (float, np.floating)) else str(value)

    def label(cls):
        if classes is not None and isinstance(cls, (int, np.integer)) and \
                1 <= cls <= classes.num_classes:
            return f"{classes.names[cls - 1]} ({cls})"
        return str(cls)

    rows = [[label(c)] + [cell(c, col, v[col]) if col in v else "-" for col in columns]
            for c, v in per_class.items()]
    header = ["class"] + [f"{c} (%)" if c in fractions else c for c in columns]
    return _table(header, rows)


def _json_safe(obj: Any) -> Any:
    """Nested copy with non-finite floats as None (strict JSON has no NaN) and str keys."""
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _json_safe(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def save_figure(workdir: str | os.PathLike, name: str, image: np.ndarray) -> Path:
    """Write uint8 RGB [H, W, 3] as eval/figures/<name>.png; return the path."""
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
        raise ValueError(f"figure name {name!r}: use letters, digits, '_', '-', '.' only")
    path = Path(workdir) / "eval" / "figures" / f"{name}.png"
    write_png(path, figs.as_uint8_rgb(image))
    return path


def make_figures(workdir: str | os.PathLike, classes: ClassRegistry, *,
                 comparisons: Mapping[str, tuple[Mapping, Mapping]] | None = None,
                 mesh: Mapping[str, np.ndarray] | None = None,
                 up: np.ndarray = (0.0, 0.0, 1.0), size: int = 512) -> dict[str, Path]:
    """Save the report's figures; return {caption: path} for write_report.

    comparisons: {view name: (gt, pred)} with 'rgb', 'semantic', 'instance' [H, W(, 3)];
    mesh: 'vertices' [V, 3] m, 'faces' [F, 3], 'semantic' [V], 'instance' [V]; up: world up.
    """
    out = {}
    for view, (gt, pred) in (comparisons or {}).items():
        path = save_figure(workdir, f"compare_{view}", figs.comparison_figure(gt, pred, classes))
        out[f"Test view {view}: GT | prediction (rows: RGB, semantic, instance)"] = path
    if mesh is not None:
        image = figs.panoptic_top_view(mesh["vertices"], mesh["faces"], mesh["semantic"],
                                       mesh["instance"], classes, up=up, size=size)
        out["Top view of the panoptic mesh (ceiling hidden)"] = save_figure(
            workdir, "mesh_top_view", image)
    return out


RENDER_LABELS = {
    "association": "each pixel takes the association's 3D class and instance of the surface it "
                   "hits, the field's heads where the association has no class",
    "field": "the field's heads at the surface (or composited along the ray)",
}


def write_report(workdir: str | os.PathLike, metrics: Mapping[str, Any],
                 timings: Mapping[str, Any], *, protocol: str,
                 figures: Mapping[str, str | os.PathLike] | None = None,
                 classes: ClassRegistry | None = None,
                 title: str = "panrecon_jax report") -> Path:
    """Write eval/report.md (and eval/report_data.json with the raw numbers); return the md path.

    eval/metrics.json (the flat headline keys) belongs to the pipeline's eval stage.

    metrics: see the module docstring; timings: {stage: seconds}; protocol: the PQ^s protocol
    used ('panoptic_lifting' or 'authors'); figures: {caption: PNG path} linked from the page;
    classes: names the int class ids of per-class tables.
    """
    workdir = Path(workdir)
    eval_dir = workdir / "eval"
    known, other, per_class = normalise_metrics(metrics)
    other = {k: v for k, v in other.items() if k.split("/")[-1] != "protocol"}
    lines = [f"# {title}", "", f"Protocol: `{protocol}`: "
             + PROTOCOLS.get(protocol, "not one of the protocols this package implements."), ""]
    if metrics.get("render_labels"):  # which labels the scored views show (config.export)
        lines += [f"View labels: `{metrics['render_labels']}` ("
                  + RENDER_LABELS.get(str(metrics["render_labels"]), "?") + ").", ""]
    for heading, rows in SECTIONS:
        present = [(k, name) for k, name, _ in rows if k in known]
        if not present:
            continue
        lines += [f"## {heading}", ""]
        units = "percent" if all(kind == "fraction" for _, _, kind in rows) else \
            "percent, distances in cm"
        lines += _table([name for _, name, _ in rows],
                        [[known.get(k, "-") for k, _, _ in rows]])
        lines += ["", f"Values in {units}.", ""]
    for name, table in per_class.items():
        heading = "Per class" + (f" ({name.rsplit('/', 1)[0]})" if "/" in name else "")
        lines += [f"## {heading}", ""] + _per_class_table(name, table, classes) + [""]
    if other:
        lines += ["## Other metrics", ""]
        rows = [(k, f"{v:.4g}" if isinstance(v, (float, np.floating)) else v)
                for k, v in other.items()]
        lines += _table(("metric", "value"), rows) + [""]
    if timings:
        lines += ["## Time per stage", ""] + _timings_table(timings) + [""]
    if figures:
        lines += ["## Figures", ""]
        for caption, path in figures.items():
            path = Path(path)
            if not path.is_absolute() and not path.is_file():  # relative to the workdir
                path = workdir / path
            if not path.is_file():
                raise FileNotFoundError(f"figure {caption!r}: {path} does not exist")
            link = Path(os.path.relpath(path.resolve(), eval_dir.resolve())).as_posix()
            lines += [f"**{caption}**", "", f"![{caption}]({link})", ""]
    write_json(eval_dir / "report_data.json", _json_safe(
        {"protocol": protocol, "metrics": metrics, "timings": timings}))
    path = eval_dir / "report.md"
    write_bytes(path, "\n".join(lines).encode())
    return path
