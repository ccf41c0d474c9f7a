"""The paper's comparison tables on the benchmark: methods, association ablation, label ablation.

  python experiments/paper_tables.py [--json] [--root runs/benchmark] [--seeds 0,1,2]
  python experiments/paper_tables.py --run [--scenes room] [--variants tracking,contrastive]

Reads the quality benchmark's workdirs (experiments/benchmark_quality.py): ours (graph, the
defaults) is `<root>/<world>/<scene>_s<seed>/`; every other variant is one config switch,
run by benchmark_quality.run_one into `<root>/variants/<variant>/<world>/<scene>_s<seed>/`
(`--run` runs them, ours included, one after another; finished ones are skipped). No
variant's switch reaches stage 1 or perception, so a new variant workdir starts from hard
links to ours' finished stage-1 and perception outputs (`--no-share` trains them again):
each variant costs its association, stage 2, export and eval only. Writes,
as mean ± std over the seeds (benchmark_quality.summarize):
- methods x PQ^s / mIoU / mCov per scene (the paper's Table "panoptic"): ours (graph),
  tracking, linear assignment (Panoptic Lifting), contrastive (PVLFF / Contrastive Lift) and
  the gt_boxes REFERENCE (reads ground-truth 3D boxes, the Panoptic NeRF setting);
- association mCov of graph / tracking / linear assignment (Table "association");
- the 2x2 class-vote correction x feature propagation mIoU (Table "ablation");
and whether each of the paper's orderings holds here, by the means: graph > tracking >
linear assignment in mCov; both > either one > neither in mIoU; ours above both open-
vocabulary baselines (linear assignment, contrastive) in PQ^s. A missing run is named, and
its orderings are "not measured", never guessed.
"""

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import benchmark_quality as bq  # noqa: E402

OURS = "ours"  # the benchmark's own runs at the defaults (graph association)
VARIANTS = {  # variant -> config overrides (one switch each)
    # frame-to-frame tracking leaves one 3D instance per broken track (175 on the room's
    # seed 0), more than the 64 slots of the default instance head: it gets 512 slots
    "tracking": {"association.method": "tracking", "field.max_instances": 512},
    # the per-frame baselines fuse as their papers do (class from the semantic head, the
    # instance from the instance head, independently): the consistent fusion gives a thing
    # pixel whose class no instance has the best instance's class, and their few instances
    # (3 slots of 64 in use, 6 HDBSCAN clusters on the room's seed 0) then relabel most
    # thing pixels (mIoU 31.5 and 44.6 against 81.1 and 81.2 with their own fusion)
    "linear_assignment": {"association.method": "linear_assignment",
                          "export.consistent_panoptic": False},
    "contrastive": {"association.method": "contrastive", "export.consistent_panoptic": False},
    "gt_boxes": {"association.method": "gt_boxes"},
    "no_correction": {"association.class_vote": False},
    "no_propagation": {"field.feature_propagation": False},
    "neither": {"association.class_vote": False, "field.feature_propagation": False},
}
METHODS = (  # (run, label) rows of the methods table
    (OURS, "Ours (graph)"), ("tracking", "Tracking"),
    ("linear_assignment", "Linear assignment (Panoptic Lifting)"),
    ("contrastive", "Contrastive (PVLFF / Contrastive Lift)"),
    ("gt_boxes", "GT boxes (REFERENCE: reads GT 3D boxes)"),
)
# stages no variant's switch reaches (association.*, field.feature_propagation act later)
SHARED_STAGES = ("stage1", "perception")
SHARED_FILES = ("scene_norm.json",)
METHOD_KEYS = (("pq_s", "PQ^s"), ("miou", "mIoU"), ("mcov", "mCov"))
ASSOCIATION = ((OURS, "Graph (ours)"), ("tracking", "Tracking"),
               ("linear_assignment", "Linear assignment"))
ABLATION = (  # (run, feature propagation, correction)
    ("neither", False, False), ("no_propagation", False, True),
    ("no_correction", True, False), (OURS, True, True),
)


def workdir(root: Path, world: str, run: str, scene: str, seed: int) -> Path:
    """Where benchmark_quality.run_one puts run `run` of (scene, seed)."""
    base = root if run == OURS else root / "variants" / run
    return base / world / f"{scene}_s{seed}"


def read_metrics(path: Path) -> dict | None:
    """The numeric entries of <workdir>/eval/metrics.json (None if the run has none)."""
    f = path / "eval" / "metrics.json"
    if not f.is_file():
        return None
    try:
        m = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{f}: not valid JSON ({e})") from None
    return {k: float(v) for k, v in m.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)}


def gather(root: Path, world: str, scenes: list[str], seeds: list[int]):
    """({scene: {run: summary}}, missing workdirs) over ours and every variant."""
    table, missing = {}, []
    for scene in scenes:
        table[scene] = {}
        for run in (OURS, *VARIANTS):
            per_seed = {}
            for seed in seeds:
                wdir = workdir(root, world, run, scene, seed)
                m = read_metrics(wdir)
                if m is None:
                    missing.append(str(wdir))
                else:
                    per_seed[seed] = m
            if per_seed:
                table[scene][run] = {"summary": bq.summarize(per_seed),
                                     "seeds": sorted(per_seed)}
    return table, missing


def _mean(entry: dict | None, key: str) -> float | None:
    if entry is None or key not in entry["summary"]:
        return None
    return entry["summary"][key]["mean"]


def _chain(runs: dict, names: list, key: str) -> dict:
    """Whether mean[key] strictly decreases along `names` (a list of runs or of groups,
    each group's members all above every member of the next)."""
    groups = [n if isinstance(n, (list, tuple)) else [n] for n in names]
    vals = [[_mean(runs.get(r), key) for r in g] for g in groups]
    means = {r: v for g, vs in zip(groups, vals) for r, v in zip(g, vs)}
    if any(v is None for vs in vals for v in vs):
        return {"holds": None, "means": means, "note": "not measured: "
                + ", ".join(r for r, v in means.items() if v is None) + " missing"}
    failed = [f"{a} {va:.2f} <= {b} {vb:.2f}" for ga, gb, xa, xb in
              zip(groups, groups[1:], vals, vals[1:])
              for a, va in zip(ga, xa) for b, vb in zip(gb, xb) if not va > vb]
    return {"holds": not failed, "means": means,
            "note": "holds" if not failed else "does not hold: " + "; ".join(failed)}


def orderings(runs: dict) -> dict:
    """The paper's three orderings on one scene's runs (see the module docstring)."""
    return {
        "mcov: graph > tracking > linear_assignment":
            _chain(runs, [OURS, "tracking", "linear_assignment"], "mcov"),
        "miou: both > one > neither":
            _chain(runs, [OURS, ["no_correction", "no_propagation"], "neither"], "miou"),
        "pq_s: ours > linear_assignment, contrastive":
            _chain(runs, [OURS, ["linear_assignment", "contrastive"]], "pq_s"),
    }


def _cell(entry: dict | None, key: str) -> str:
    if entry is None or key not in entry["summary"]:
        return "-"
    e = entry["summary"][key]
    seeds = ", ".join(f"{v:.1f}" for v in e["per_seed"].values())
    return f"{e['mean']:.1f} ± {e['std']:.1f} ({seeds})"


def markdown(table: dict, order: dict, world: str, seeds: list[int], missing: list[str]) -> str:
    """The three tables per scene and the orderings, as Markdown."""
    out = [f"World `{world}`, seeds {', '.join(map(str, seeds))}: mean ± std (per seed), "
           "percent, held-out path views.", ""]
    for scene, runs in table.items():
        out += [f"## {scene}", "", "| method | " + " | ".join(k for _, k in METHOD_KEYS) + " |",
                "|---|" + "---|" * len(METHOD_KEYS)]
        out += [f"| {label} | " + " | ".join(_cell(runs.get(r), k) for k, _ in METHOD_KEYS)
                + " |" for r, label in METHODS]
        out += ["", "| association | mCov | mWCov |", "|---|---|---|"]
        out += [f"| {label} | {_cell(runs.get(r), 'mcov')} | {_cell(runs.get(r), 'mwcov')} |"
                for r, label in ASSOCIATION]
        out += ["", "| feature propagation | class-vote correction | mIoU | mAcc |",
                "|---|---|---|---|"]
        out += [f"| {'yes' if p else 'no'} | {'yes' if c else 'no'} | "
                f"{_cell(runs.get(r), 'miou')} | {_cell(runs.get(r), 'macc')} |"
                for r, p, c in ABLATION]
        out += ["", "Paper's orderings:", ""]
        out += [f"- {name}: {res['note']}" for name, res in order[scene].items()]
        out.append("")
    if missing:
        out += [f"Missing runs ({len(missing)}): " + ", ".join(missing), ""]
    return "\n".join(out)


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:  # another file system, or links not allowed
        shutil.copy2(src, dst)


def share_upstream(ours: Path, variant: Path) -> bool:
    """Start a variant workdir from ours' finished stage 1 and perception (hard links;
    workdir writes replace files, never edit them). Only when every shared stage of ours
    has its marker and the variant has none of them yet; returns whether it shared."""
    complete = all((ours / s / "stage.json").is_file() for s in SHARED_STAGES)
    started = any((variant / s).exists() for s in SHARED_STAGES)
    if not complete or started:
        return False
    variant.mkdir(parents=True, exist_ok=True)
    for stage in SHARED_STAGES:
        shutil.copytree(ours / stage, variant / stage, copy_function=_link_or_copy)
    for name in SHARED_FILES:
        if (ours / name).is_file():
            _link_or_copy(str(ours / name), str(variant / name))
    return True


def run_missing(root: Path, world: str, scenes: list[str], seeds: list[int],
                variants: list[str], *, share: bool = True) -> list[str]:
    """Run (or resume) each variant's benchmark workdirs with benchmark_quality.run_one
    (ours: the benchmark's own workdirs, at the defaults), ours first where it is named."""
    failures = []
    for name in sorted(variants, key=lambda v: v != OURS):
        extra = [f"--config.{k}={v}" for k, v in VARIANTS.get(name, {}).items()]
        base = root if name == OURS else root / "variants" / name
        for scene in scenes:
            for seed in seeds:
                if share and name != OURS and share_upstream(
                        workdir(root, world, OURS, scene, seed),
                        workdir(root, world, name, scene, seed)):
                    print(f"[{name} {scene} seed {seed}] stage 1 and perception shared "
                          "with ours", flush=True)
                try:
                    bq.run_one(scene, seed, world, base, extra)
                except RuntimeError as e:
                    failures.append(str(e))
                    print(f"error: {e}", file=sys.stderr)
    return failures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default="runs/benchmark", help="benchmark_quality's --root")
    ap.add_argument("--world", default="honest", choices=sorted(bq.WORLDS))
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated (0-2 = development)")
    ap.add_argument("--scenes", default="room,street", help="comma-separated: room, street")
    ap.add_argument("--run", action="store_true", help="run (resume) the workdirs first; "
                    "complete ones are skipped by their stage markers")
    ap.add_argument("--variants", default=",".join((OURS, *VARIANTS)),
                    help="what --run runs: ours and / or variant names")
    ap.add_argument("--no-share", action="store_true", help="train each variant's stage 1 "
                    "and perception again instead of linking ours'")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    scenes = [s.strip() for s in a.scenes.split(",") if s.strip()]
    variants = [v.strip() for v in a.variants.split(",") if v.strip()]
    bad = [s for s in scenes if s not in bq.SCENES] + [v for v in variants
                                                       if v != OURS and v not in VARIANTS]
    if bad or not seeds:
        ap.error(f"unknown scenes / variants {bad} (scenes {sorted(bq.SCENES)}, variants "
                 f"{sorted(VARIANTS)}), or no seeds")
    root = Path(a.root)
    failures = (run_missing(root, a.world, scenes, seeds, variants, share=not a.no_share)
                if a.run else [])
    table, missing = gather(root, a.world, scenes, seeds)
    order = {scene: orderings(runs) for scene, runs in table.items()}
    result = {"world": a.world, "seeds": seeds, "variants": VARIANTS, "table": table,
              "orderings": order, "missing": missing, "failures": failures}
    md = markdown(table, order, a.world, seeds, missing)
    out = root / a.world
    out.mkdir(parents=True, exist_ok=True)
    (out / "paper_tables.json").write_text(json.dumps(result, indent=1))
    (out / "paper_tables.md").write_text(md)
    print(json.dumps(result) if a.json else md)
    print(f"(written to {out / 'paper_tables.md'} and {out / 'paper_tables.json'})",
          file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
