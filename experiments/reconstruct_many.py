"""Many scenes per job: one workdir per scene, each scene in its own reconstruct.py process.

  python experiments/reconstruct_many.py --config configs/scannet.py \
      --scenes scene0011_00,scene0015_00 --workdir-root runs/scannet_val \
      --config.data.path=/data/scannet/scans
  python experiments/reconstruct_many.py --config configs/smoke.py --scenes 0,1 \
      --scene-key seed --workdir-root /tmp/smoke_seeds
  # SLURM job array, one shard per task (every n-th scene, starting at i):
  python experiments/reconstruct_many.py --config configs/scannet.py --scenes @val.txt \
      --shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT --workdir-root runs/scannet_val

A scene goes to the config as its argument (`configs/x.py:<scene>`) when the config's
get_config takes one, else to `--config.<scene-key>=<scene>` (default data.scene). Every
other unknown flag (`--config.a.b=v`) is passed on to each scene. A failed scene is logged
and the others go on; the exit status is 1 if any failed. A re-run skips the scenes whose
last stage (eval, or pipeline.stop_after) has its stage.json, and the pipeline resumes the
others. At the end, <root>/summary.md and summary.json hold every scene's eval/metrics.json
values and their mean (scenes of other shards included once they are done); `--aggregate-only`
only rebuilds them, e.g. after a job array.
"""

from __future__ import annotations

import argparse
import ast
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from panrecon_jax.pipeline import STAGES  # noqa: E402
from panrecon_jax.workdir import read_json, write_bytes, write_json  # noqa: E402

Runner = Callable[[list[str], Path], int]  # (command, log file) -> exit status


def parse_scenes(spec: str) -> list[str]:
    """'a,b,c' or '@list.txt' (one scene a line, '#' comments) -> scene names, in order."""
    if spec.startswith("@"):
        path = Path(spec[1:])
        try:
            text = path.read_text()
        except OSError as e:
            raise SystemExit(f"--scenes {spec}: cannot read the scene list ({e})")
        names = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    else:
        names = [s.strip() for s in spec.split(",")]
    names = [n for n in names if n]
    if not names:
        raise SystemExit(f"--scenes {spec!r}: no scene names")
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise SystemExit(f"--scenes: scenes listed twice: {dupes}")
    bad = [n for n in names if n in (".", "..") or "/" in n or "\\" in n]
    if bad:
        raise SystemExit(f"--scenes: scene names become folder names, no '/' allowed: {bad}")
    return names


def parse_shard(spec: str) -> tuple[int, int]:
    """'i/n' -> (i, n) with 0 <= i < n."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", spec)
    if not m or not int(m.group(1)) < int(m.group(2)):
        raise SystemExit(f"--shard {spec!r}: expected i/n with 0 <= i < n (0-based, e.g. "
                         "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT)")
    return int(m.group(1)), int(m.group(2))


def config_takes_argument(config_path: str) -> bool:
    """Whether the config file's get_config has a parameter (`configs/x.py:<arg>` form)."""
    path = Path(config_path)
    try:
        tree = ast.parse(path.read_text(), str(path))
    except (OSError, SyntaxError) as e:
        raise SystemExit(f"--config {config_path}: cannot read the config file ({e})")
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == "get_config":
            return bool(node.args.args)
    raise SystemExit(f"--config {config_path}: no get_config() in the file")


def last_stage(extra: Sequence[str]) -> str:
    """The stage whose marker says a scene is done: pipeline.stop_after if passed, else eval."""
    stop = ""
    for arg in extra:
        m = re.fullmatch(r"--config\.pipeline\.stop_after=(.*)", arg)
        if m:
            stop = m.group(1).strip().strip("'\"")
    if stop and stop not in STAGES:
        raise SystemExit(f"--config.pipeline.stop_after={stop}: expected one of {STAGES}")
    return stop or STAGES[-1]


def is_done(workdir: Path, stage: str) -> bool:
    return (workdir / stage / "stage.json").is_file()


def scene_command(args, scene: str, workdir: Path, extra: Sequence[str]) -> list[str]:
    """The reconstruct.py command line of one scene."""
    config = Path(args.config).resolve()  # the job may run from another folder
    cmd = [sys.executable, str(Path(args.script).resolve()), f"--workdir={workdir.resolve()}"]
    if config_takes_argument(args.config):
        cmd.append(f"--config={config}:{scene}")
    else:
        cmd += [f"--config={config}", f"--config.{args.scene_key}={scene}"]
    # the ScanNet benchmark files are named by the scene (a later flag in extra wins)
    return cmd + [f"--config.export.scannet_scene={scene}", *extra]


def subprocess_runner(cmd: list[str], log: Path) -> int:
    """Run one scene in its own process, its output appended to the scene's log."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"\n$ {' '.join(cmd)}\n")
        f.flush()
        return subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT).returncode


def aggregate(root: Path, scenes: Sequence[str], status: dict[str, str]) -> dict:
    """summary.json / summary.md under root: per scene eval/metrics.json numbers and means."""
    rows, keys = {}, []
    for scene in scenes:
        path = root / scene / "eval" / "metrics.json"
        metrics = read_json(path) if path.is_file() else {}
        rows[scene] = {k: v for k, v in metrics.items()
                       if isinstance(v, (int, float)) and not isinstance(v, bool)}
        timings = root / scene / "eval" / "timings.json"
        if rows[scene] and timings.is_file() and "total" in read_json(timings):
            rows[scene]["seconds"] = float(read_json(timings)["total"])  # all stages of the run
        keys += [k for k in rows[scene] if k not in keys and k != "seconds"]
    keys += ["seconds"] if any("seconds" in r for r in rows.values()) else []
    mean = {}
    for k in keys:
        vals = [rows[s][k] for s in scenes if k in rows[s] and math.isfinite(rows[s][k])]
        if vals:
            mean[k] = sum(vals) / len(vals)
    summary = {"scenes": {s: {"status": status.get(s, "not done"), "metrics": rows[s]}
                          for s in scenes},
               "mean": mean, "mean_over": sum(1 for s in scenes if rows[s]),
               "failed": [s for s in scenes if status.get(s) == "failed"]}
    write_json(root / "summary.json", summary)
    header = "| scene | status | " + " | ".join(keys) + " |\n|---|---|" + "---|" * len(keys)
    lines = [f"| {s} | {status.get(s, 'not done')} | "
             + " | ".join(_fmt(rows[s].get(k)) for k in keys) + " |" for s in scenes]
    lines.append(f"| **mean** ({summary['mean_over']} scenes) | | "
                 + " | ".join(_fmt(mean.get(k)) for k in keys) + " |")
    write_bytes(root / "summary.md", (
        f"# {len(scenes)} scenes\n\nValues of each scene's eval/metrics.json (units as "
        "there: percent, cm, F-score a fraction) and `seconds`, the run's total of "
        "eval/timings.json; the mean is over the scenes that have the key.\n\n" + header + "\n" + "\n".join(lines) + "\n").encode())
    return summary


def _fmt(v) -> str:
    if v is None:
        return ""
    return f"{v:.3f}" if isinstance(v, float) and abs(v) < 1 else \
        f"{v:.2f}" if isinstance(v, float) else str(v)


def main(argv: Sequence[str] | None = None, *, runner: Runner = subprocess_runner) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", required=True, help="configs/x.py (without :arg)")
    parser.add_argument("--scenes", required=True, help="a,b,c or @list.txt")
    parser.add_argument("--shard", default="0/1", help="i/n: every n-th scene from the i-th")
    parser.add_argument("--workdir-root", default="",
                        help="one workdir per scene under it (default runs/<config stem>_scenes)")
    parser.add_argument("--scene-key", default="data.scene",
                        help="config key set to the scene when get_config takes no argument")
    parser.add_argument("--script", default=str(REPO / "experiments" / "reconstruct.py"),
                        help="the per-scene job (reconstruct.py or a wrapper of your own)")
    parser.add_argument("--aggregate-only", action="store_true",
                        help="only rebuild summary.md / summary.json from the workdirs")
    args, extra = parser.parse_known_args(argv)
    if ":" in Path(args.config).name:
        raise SystemExit(f"--config {args.config}: give the file without ':arg'; each scene "
                         "fills the argument")
    bad = [a for a in extra if not a.startswith("--config.")]
    if bad:
        raise SystemExit(f"unknown arguments {bad} (only --config.<key>=<value> are passed on)")
    scenes = parse_scenes(args.scenes)
    index, count = parse_shard(args.shard)
    mine = scenes[index::count]
    root = Path(args.workdir_root or REPO / "runs" / f"{Path(args.config).stem}_scenes")
    stage = last_stage(extra)
    status = {s: "done" for s in scenes if is_done(root / s, stage)}
    if args.aggregate_only:
        aggregate(root, scenes, status)
        print(f"summary of {len(status)}/{len(scenes)} done scenes -> {root / 'summary.md'}")
        return 0
    print(f"shard {index}/{count}: {len(mine)} of {len(scenes)} scenes -> {root}")
    for k, scene in enumerate(mine):
        workdir = root / scene
        if status.get(scene) == "done":
            print(f"[{k + 1}/{len(mine)}] {scene}: done ({stage}/stage.json), skipped")
            continue
        log = workdir / "reconstruct.log"
        print(f"[{k + 1}/{len(mine)}] {scene} ... (log {log})", flush=True)
        t0 = time.perf_counter()
        try:
            rc = runner(scene_command(args, scene, workdir, extra), log)
        except OSError as e:  # the job could not even start
            rc = f"not started: {e}"
        took = time.perf_counter() - t0
        if rc == 0 and is_done(workdir, stage):
            status[scene] = "done"
            print(f"[{k + 1}/{len(mine)}] {scene}: done in {took:.0f} s", flush=True)
        else:
            status[scene] = "failed"
            why = f"exit status {rc}" if rc != 0 else f"exit 0 but no {stage}/stage.json"
            print(f"[{k + 1}/{len(mine)}] {scene}: FAILED ({why}) after {took:.0f} s; see "
                  f"{log}", flush=True)
    aggregate(root, scenes, status)
    print(f"summary -> {root / 'summary.md'}")
    failed = [s for s in mine if status.get(s) == "failed"]
    if failed:
        print(f"{len(failed)} of {len(mine)} scenes failed: {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
