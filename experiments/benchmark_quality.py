"""The quality benchmark: the whole pipeline per scene and seed, one table of mean ± std.

  python experiments/benchmark_quality.py [--seeds 0,1,2] [--scenes room,street] [--json]
  python experiments/benchmark_quality.py --world old       # sensor clean, persistence 0, oracle features

Each (scene, seed) runs `experiments/reconstruct.py` in its own workdir
`<root>/<world>/<scene>_s<seed>/` one after another, so a killed benchmark resumes with the
same command (finished runs are skipped by their stage markers). The table holds every eval
metric (held-out path views, off-path views, mesh geometry and labels), the measured quality
of the perception inputs (raw per-frame masks, and the association's corrected labels, both
against the GT of the training frames), and the seconds per stage, each as mean ± std over
the seeds. Worlds (docs/benchmark.md):
- `honest` (the defaults): realistic sensor, persistent perception errors (persistence 0.5),
  DINOv2 stand-in computed from pixels;
- `old`: the world the first targets were measured in: sensor clean, persistence 0 and the
  oracle features that read ground truth (`features.backend=oracle`), labelled as such.
Seeds 0, 1, 2 are the development set; other seeds are held out (README, "Benchmark").
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]  # machine_info; panrecon_jax

import numpy as np  # noqa: E402

from machine_info import machine  # noqa: E402

from panrecon_jax.stages import CLASS_MCOV, class_key  # noqa: E402

RAW_CLASS_MCOV = "input_raw_"  # + stages.class_key: a class's per-frame mCov of the raw masks

SCENES = {"room": "configs/synthetic_room.py", "street": "configs/synthetic_street.py"}
WORLDS = {
    "honest": {},
    "old": {"data.synthetic.sensor": "clean", "perception.simulated.persistence": 0.0,
            "perception.features.backend": "oracle"},
}
STAGES = ("stage1", "perception", "association", "stage2", "export", "eval")
# (key in the table, label, unit) in display order; keys absent from a run are skipped
ROWS = (
    ("pq_s", "PQ^s (path views)", "%"), ("miou", "mIoU (path views)", "%"),
    ("mcov", "mCov (path views)", "%"), ("sq", "SQ", "%"), ("rq", "RQ", "%"),
    ("offpath_pq_s", "PQ^s (off-path views)", "%"), ("offpath_miou", "mIoU (off-path)", "%"),
    ("offpath_mcov", "mCov (off-path)", "%"),
    ("mesh_miou", "mesh mIoU (observed GT vertices)", "%"),
    ("mesh_mcov", "mesh mCov (observed GT vertices)", "%"),
    ("chamfer_l1_cm", "Chamfer-L1", "cm"), ("fscore_5cm", "F@5cm", ""),
    ("input_raw_miou", "input: raw masks mIoU (per frame)", "%"),
    ("input_raw_pq", "input: raw masks PQ (per frame)", "%"),
    ("input_corrected_miou", "input: corrected labels mIoU (per frame)", "%"),
    ("input_corrected_pq", "input: associated labels PQ (per frame)", "%"),
    ("input_raw_mcov", "input: raw masks mCov (per frame)", "%"),
    ("input_corrected_mcov", "input: associated labels mCov (per frame)", "%"),
    *((f"time_{s}", f"time {s}", "s") for s in (*STAGES, "total")),
)


def run_one(scene: str, seed: int, world: str, root: Path, extra: list[str]) -> Path:
    """Run (or resume) the pipeline of one (scene, seed) in its workdir; returns the workdir."""
    workdir = root / world / f"{scene}_s{seed}"
    workdir.mkdir(parents=True, exist_ok=True)
    overrides = [f"--config.{k}={v}" for k, v in WORLDS[world].items()]
    cmd = [sys.executable, str(HERE / "reconstruct.py"), "--config", SCENES[scene],
           f"--config.seed={seed}", f"--workdir={workdir}", *overrides, *extra]
    t0 = time.time()
    print(f"[{world} {scene} seed {seed}] {' '.join(cmd[1:])}", flush=True)
    with open(workdir / "benchmark_run.log", "a") as log:
        proc = subprocess.run(cmd, cwd=HERE.parent, stdout=log, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        raise RuntimeError(f"{scene} seed {seed} ({world}) failed with exit {proc.returncode}; "
                           f"see {workdir / 'benchmark_run.log'}")
    print(f"[{world} {scene} seed {seed}] done in {time.time() - t0:.0f} s", flush=True)
    return workdir


def input_quality(workdir: Path) -> dict:
    """Raw perception and associated labels of the training frames vs GT, percent."""
    from panrecon_jax.association.store import load_association
    from panrecon_jax.config import class_registry
    from panrecon_jax.data.load import load_scene
    from panrecon_jax.perception.quality import frame_quality
    from panrecon_jax.perception.stage import load_perception
    from panrecon_jax.pipeline import load_run_config, same_scene

    config = load_run_config(workdir)
    registry = class_registry(config)
    scene = load_scene(config)
    if same_scene(workdir, scene) is False:
        raise RuntimeError(f"{workdir}: the scene its config makes today differs from the "
                           "run's (a generator changed since): re-run it")
    train = scene.select(scene.split(int(config.data.test_every))[0])
    remap = registry.remap_table(train.classes)
    gt_sem = [remap[np.asarray(train.semantic[i], np.int64)] for i in range(train.num_frames)]
    gt_ins = [np.asarray(train.instance[i], np.int64) for i in range(train.num_frames)]
    raw, _ = load_perception(workdir, train.names)
    q_raw = frame_quality(raw, gt_sem, gt_ins, registry)
    q_cor = frame_quality(load_association(workdir).associated, gt_sem, gt_ins, registry)
    out = {"input_raw_miou": 100 * q_raw["miou"], "input_raw_pq": 100 * q_raw["pq"],
           "input_corrected_miou": 100 * q_cor["miou"], "input_corrected_pq": 100 * q_cor["pq"],
           "input_raw_mcov": 100 * q_raw["mcov"], "input_corrected_mcov": 100 * q_cor["mcov"]}
    for c, v in q_raw["mcov_class"].items():  # what the thin things' masks give the method
        out[RAW_CLASS_MCOV + class_key(registry, c)] = 100 * v
    return out


def collect(workdir: Path) -> dict:
    """One run's table entries: eval metrics, input quality, seconds per stage."""
    out = {k: v for k, v in json.loads((workdir / "eval" / "metrics.json").read_text()).items()
           if isinstance(v, (int, float))}
    out.update(input_quality(workdir))
    timings = json.loads((workdir / "eval" / "timings.json").read_text())
    out.update({f"time_{k}": float(v) for k, v in timings.items()})
    return out


def summarize(per_seed: dict[int, dict]) -> dict:
    """{key: {"mean", "std", "per_seed": {seed: value}}} over the seeds that have the key."""
    keys = sorted({k for m in per_seed.values() for k in m})
    out = {}
    for k in keys:
        vals = {s: float(m[k]) for s, m in per_seed.items() if k in m and np.isfinite(m[k])}
        if vals:
            v = np.array(list(vals.values()))
            out[k] = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
                      "per_seed": vals}
    return out


def markdown(table: dict, world: str, seeds: list[int]) -> str:
    """The table as Markdown: a row per metric, a column per scene (mean ± std, per seed)."""
    scenes = list(table)
    done = sorted({int(x) for s in scenes for e in table[s].values() for x in e["per_seed"]})
    missing = [x for x in seeds if x not in done]
    lines = [f"World `{world}`, seeds {', '.join(map(str, done)) or 'none'}: mean ± std (per "
             "seed)." + (f" Seeds {missing} have no finished run." if missing else ""), "",
             "| metric | " + " | ".join(scenes) + " |", "|---|" + "---|" * len(scenes)]
    per_class = sorted({k for s in scenes for k in table[s] if k.startswith(CLASS_MCOV)})
    raw_class = sorted({k for s in scenes for k in table[s]
                        if k.startswith(RAW_CLASS_MCOV + CLASS_MCOV)})
    rows = (*ROWS, *((k, f"mCov of {k[len(CLASS_MCOV):]} (path views)", "%") for k in per_class),
            *((k, f"input: raw masks mCov of {k[len(RAW_CLASS_MCOV + CLASS_MCOV):]} (per frame)",
               "%") for k in raw_class))
    for key, label, unit in rows:
        if not any(key in table[s] for s in scenes):
            continue
        cells = []
        for s in scenes:
            e = table[s].get(key)
            if e is None:
                cells.append("-")
                continue
            digits = 2 if key == "fscore_5cm" else (0 if key.startswith("time_") else 1)
            seeds_txt = ", ".join(f"{v:.{digits}f}" for v in e["per_seed"].values())
            cells.append(f"{e['mean']:.{digits}f} ± {e['std']:.{digits}f} ({seeds_txt})")
        lines.append(f"| {label}{' (' + unit + ')' if unit else ''} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (0-2 = development)")
    ap.add_argument("--scenes", default="room,street", help="comma-separated: room, street")
    ap.add_argument("--world", default="honest", choices=sorted(WORLDS))
    ap.add_argument("--root", default="runs/benchmark", help="parent of the workdirs")
    ap.add_argument("--json", action="store_true", help="print one JSON object at the end")
    ap.add_argument("--no-run", action="store_true", help="only tabulate the finished "
                    "workdirs (a run without eval/metrics.json is listed as missing)")
    ap.add_argument("overrides", nargs="*", help="extra --config.key=value for every run "
                    "(after --)")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    scenes = [s.strip() for s in a.scenes.split(",") if s.strip()]
    bad = [s for s in scenes if s not in SCENES]
    if bad or not seeds:
        ap.error(f"--scenes must name {sorted(SCENES)} (got {bad}) and --seeds at least one seed")
    root = Path(a.root)
    table, failures = {}, []
    for scene in scenes:
        per_seed = {}
        for seed in seeds:
            try:
                workdir = (root / a.world / f"{scene}_s{seed}" if a.no_run
                           else run_one(scene, seed, a.world, root, a.overrides))
                per_seed[seed] = collect(workdir)
            except (RuntimeError, FileNotFoundError) as e:
                failures.append(str(e))
                print(f"error: {e}", file=sys.stderr)
        table[scene] = summarize(per_seed)
    result = {"world": a.world, "world_overrides": WORLDS[a.world], "seeds": seeds,
              "extra_overrides": a.overrides, "machine": machine(), "table": table,
              "failures": failures}
    out = root / a.world
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.json").write_text(json.dumps(result, indent=1))
    md = markdown(table, a.world, seeds)
    (out / "table.md").write_text(md)
    print(json.dumps(result) if a.json else md)
    print(f"(written to {out / 'table.md'} and {out / 'table.json'})", file=sys.stderr)
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
