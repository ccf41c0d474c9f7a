"""Peak RSS of perception, association and stage-2 training on a long (e.g. 5,000-frame) scene.

Run:  nice -n 19 python experiments/long_scene_memory.py --frames 5000 [--json]
      [--source ../shared/data/redkitchen-50] [--work /tmp/long_scene] [--keep] [--in-memory]

Builds a 7-Scenes folder of `--frames` 640x480 frames by repeating the source scene's frames
(symlinks to its colour and depth files; each repeat's pose moved by 0.1 mm more, so every
frame is its own file set) and precomputed masks for them (`perception.masks.backend=
precomputed`, also repeated). The masks are a STAND-IN that only gives the stages work to do:
connected regions of 0.4 m depth bands, each an instance of a prompt class in turn (no
detector, no ground truth). Then, each stage in a fresh subprocess (its peak RSS its own,
getrusage ru_maxrss: resident pages, memory-mapped file pages included):

  perception   stages.run_perception: precomputed masks and features (the RGB-only
               feature stand-in of features.backend=simulated, computed once per source
               frame and repeated like the masks), PCA into perception/features.npy
  association  stages.run_association on a STAND-IN stage-1 mesh (the back-projected depth
               of a few source frames, grid-meshed; no field is trained), render fallback
               off (it traces the stage-1 field)
  train        stage 2's training as stages.run_stage2 runs it, for `--batches` steps:
               the frames above train.device_frames_gib, so streamed to memory-mapped
               .npy files (associated labels too), features.npy memory-mapped, and each
               step's rays gathered on the host (batcher.sample_batch_host)
  in_memory    (--in-memory) the same data in memory, then as device arrays (all frames):
               what a short scene's training holds, and what bounded memory avoids

Prints a table (or --json) of frames, seconds and peak RSS per stage; removes the work
folder unless --keep.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

# One BLAS thread (before NumPy loads; the stage subprocesses inherit it): on a loaded
# machine OpenBLAS's threads spin (a 35x46x384 PCA transform took 1.8 s with them, 7 ms
# without). It changes no memory figure.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

STAGES = ("perception", "association", "train")
DEPTH_BAND_M = 0.4  # stand-in masks: connected regions of depth bands this wide
MIN_REGION_PX = 1500  # stand-in masks: smaller regions get no mask


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


# ---- the long scene ---------------------------------------------------------------------
def stand_in_masks(depth: np.ndarray, classes: list[str]):
    """(instance uint16 [H, W], items for the JSON) of depth float [H, W] m: regions of
    depth bands, classes in turn (a STAND-IN: it only gives the stages masks to process)."""
    from scipy import ndimage

    inst = np.zeros(depth.shape, np.uint16)
    items = []
    band = np.where(depth > 0, np.floor(depth / DEPTH_BAND_M), -1).astype(np.int64)
    for b in np.unique(band[band >= 0]):
        regions, count = ndimage.label(band == b)
        sizes = np.bincount(regions.ravel(), minlength=count + 1)
        for r in np.flatnonzero(sizes >= MIN_REGION_PX):
            if r == 0:
                continue
            k = len(items) + 1
            inst[regions == r] = k
            items.append({"id": k, "class": classes[(k - 1) % len(classes)], "score": 0.9})
    return inst, items


def make_long_scene(source: Path, folder: Path, frames: int, config) -> Path:
    """folder/scene (7-Scenes layout, `frames` frames) and folder/masks (masks and features
    of the precomputed format); returns the scene folder."""
    from panrecon_jax.config import class_registry
    from panrecon_jax.data.sevenscenes import load_sevenscenes
    from panrecon_jax.perception.pixel_features import PixelFeatures
    from panrecon_jax.workdir import write_json, write_png

    classes = class_registry(config).names
    features = PixelFeatures.from_config(config)  # the RGB-only DINOv2 stand-in

    src = load_sevenscenes(source)
    scene_dir, mask_dir, base = folder / "scene", folder / "masks", folder / "source_masks"
    for d in (scene_dir, mask_dir, base):
        d.mkdir(parents=True, exist_ok=True)
    shutil.copy(source / "camera-intrinsics.txt", scene_dir / "camera-intrinsics.txt")
    for j, name in enumerate(src.names):
        inst, items = stand_in_masks(np.asarray(src.depth[j]), classes)
        write_png(base / f"{name}.instance.png", inst)
        write_json(base / f"{name}.json", {"instances": items})
        np.save(base / f"{name}.npy", features(np.asarray(src.rgb[j]), j, name))
    n_src = src.num_frames
    for k in range(frames):
        j, rep = k % n_src, k // n_src
        name, new = src.names[j], f"frame-{k:06d}"
        for ext in (".color.jpg", ".depth.png"):
            os.symlink((source / f"{name}{ext}").resolve(), scene_dir / f"{new}{ext}")
        c2w = src.c2w[j].copy()
        c2w[0, 3] += 1e-4 * rep  # slightly changed pose: 0.1 mm per repeat
        np.savetxt(scene_dir / f"{new}.pose.txt", c2w)
        for ext in (".instance.png", ".json", ".npy"):
            os.symlink((base / f"{name}{ext}").resolve(), mask_dir / f"{new}{ext}")
    return scene_dir


def run_config(work: Path, stride: int):
    from panrecon_jax.config import load_config

    repo = Path(__file__).resolve().parents[1]
    return load_config(str(repo / "configs" / "base.py"), {
        "name": "long_scene", "workdir": str(work / "run"), "data.source": "sevenscenes",
        "data.path": str(work / "scene"), "data.scene": "",
        "perception.masks.backend": "precomputed", "perception.features.backend": "precomputed",
        "perception.precomputed.path": str(work / "masks"), "perception.overlays": False,
        "association.render_fallback_min_holes": 1.01, "association.pixel_stride": stride})


def stand_in_mesh(scene, count: int = 6, stride: int = 8):
    """A STAND-IN for the stage-1 mesh: the depth of `count` frames spread over the scene,
    back-projected every `stride` pixels and meshed as image grids (world metres)."""
    import trimesh

    from panrecon_jax.data import camera

    verts, faces, offset = [], [], 0
    for i in np.linspace(0, scene.num_frames - 1, count).round().astype(int):
        d = np.asarray(scene.depth[int(i)], np.float32)[::stride, ::stride]
        h, w = d.shape
        uv = camera.pixel_grid(scene.height, scene.width)[::stride, ::stride].reshape(-1, 2)
        dirs = camera.camera_dirs(scene.K[i], uv)
        pts = (dirs * d.reshape(-1, 1)) @ scene.c2w[i, :3, :3].T + scene.c2w[i, :3, 3]
        grid = np.arange(h * w).reshape(h, w)
        a, b, c, e = grid[:-1, :-1], grid[:-1, 1:], grid[1:, :-1], grid[1:, 1:]
        tri = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3),
                              np.stack([b, c, e], -1).reshape(-1, 3)])
        valid = d.reshape(-1) > 0
        tri = tri[valid[tri].all(1)]
        verts.append(pts)
        faces.append(tri + offset)
        offset += pts.shape[0]
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    mesh.remove_unreferenced_vertices()
    return mesh


# ---- one stage in this process ----------------------------------------------------------
def run_stage(stage: str, work: Path, stride: int, batches: int) -> dict:
    import jax

    from panrecon_jax import stages
    from panrecon_jax.pipeline import Run

    r = Run(run_config(work, stride), log=lambda s: print(s, file=sys.stderr))
    after_imports = peak_rss_mb()
    t0 = time.perf_counter()
    extra: dict = {}
    if stage == "perception":
        stages.run_perception(r)
        extra["features_npy_mb"] = round(
            r.path("perception", "features.npy").stat().st_size / 2**20, 1)
    elif stage == "association":
        from panrecon_jax.geometry.mesh import save_mesh_ply

        mesh = stand_in_mesh(stages._train_scene(r))
        save_mesh_ply(mesh, r.path("stage1", "mesh.ply"))
        extra["mesh_vertices"] = int(len(mesh.vertices))
        stages.run_association(r)
    elif stage in ("train", "in_memory"):
        from panrecon_jax.association.store import frame_maps
        from panrecon_jax.perception.stage import load_perception
        from panrecon_jax import workdir as wd
        from panrecon_jax.train import loop

        scene = stages._train_scene(r)
        _, features = load_perception(r.dir, scene.names, lazy=True)
        labels = (frame_maps(r.dir, "semantic"), frame_maps(r.dir, "instance"))
        if stage == "train":  # stage 2 as stages.run_stage2 trains it, for `batches` steps
            r.config.train.steps = batches
            r.config.train.stage2_frozen = False  # no stage-1 field here; the heavier step
            with stages._scratch_dir(r, ".frames_stage2_") as cache:
                data = stages._train_data(r, scene, cache, labels, features)
                extra["stream_s"] = round(time.perf_counter() - t0, 1)
                t1 = time.perf_counter()
                loop.train(r.config, 2, data, r.norm, r.path("stage2"), progress=False,
                           log=lambda s: print(s, file=sys.stderr))
                extra["train_s"] = round(time.perf_counter() - t1, 1)
                # the loop's rate leaves the compiling first step out
                rate = wd.read_jsonl(r.path("stage2", "metrics.jsonl"))[-1]["rays_per_s"]
                extra["step_s"] = round(int(r.config.train.batch_rays) / rate, 2)
                extra["frames_gib"] = round(data.frame_gib, 2)
        else:  # the frames on the device, as training holds a short scene
            r.config.train.device_frames_gib = float("inf")
            data = stages._train_data(r, scene, r.path("unused"), labels, features)
            device = data.to_device(r.norm, thing_mask=r.classes.thing_mask())
            jax.block_until_ready(device.rgb)
        extra["train_frames"] = data.num_frames
    else:
        raise ValueError(f"unknown stage {stage!r}")
    return {"stage": stage, "frames": int(r.scene.num_frames),
            "seconds": round(time.perf_counter() - t0, 1),
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "rss_after_imports_mb": round(after_imports, 1), **extra}


# ---- driver -----------------------------------------------------------------------------
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=5000)
    parser.add_argument("--source", default=str(Path(__file__).resolve().parents[2]
                                                / "shared" / "data" / "redkitchen-50"))
    parser.add_argument("--work", default=None, help="work folder (default: /tmp/long_scene_"
                                                     "<frames>_<pid>)")
    parser.add_argument("--stride", type=int, default=1, help="association.pixel_stride")
    parser.add_argument("--batches", type=int, default=5, help="stage-2 training steps")
    parser.add_argument("--in-memory", action="store_true",
                        help="also measure today's in-memory training data + to_device")
    parser.add_argument("--keep", action="store_true", help="keep the work folder")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--stage", default=None, help=argparse.SUPPRESS)  # child process
    args = parser.parse_args()
    work = Path(args.work or f"/tmp/long_scene_{args.frames}_{os.getpid()}")
    if args.stage:
        print(json.dumps(run_stage(args.stage, work, args.stride, args.batches)))
        return
    if work.exists():
        raise SystemExit(f"{work} exists: pass a new --work folder")
    t0 = time.perf_counter()
    make_long_scene(Path(args.source), work, args.frames, run_config(work, args.stride))
    rows = [{"stage": "make_scene", "frames": args.frames,
             "seconds": round(time.perf_counter() - t0, 1), "peak_rss_mb": round(peak_rss_mb(), 1)}]
    try:
        for stage in STAGES + (("in_memory",) if args.in_memory else ()):
            cmd = [sys.executable, __file__, "--stage", stage, "--work", str(work),
                   "--stride", str(args.stride), "--batches", str(args.batches)]
            out = subprocess.run(cmd, capture_output=True, text=True)
            if out.returncode != 0:
                rows.append({"stage": stage, "error": out.stderr.strip().splitlines()[-1:],
                             "peak_rss_mb": None})
                print(out.stderr[-3000:], file=sys.stderr)
                break
            rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps({"frames": args.frames, "stages": rows}))
        return
    print(f"{'stage':<12} {'frames':>6} {'seconds':>8} {'peak RSS MiB':>13}  notes")
    for row in rows:
        notes = {k: v for k, v in row.items()
                 if k not in ("stage", "frames", "seconds", "peak_rss_mb")}
        rss = "-" if row.get("peak_rss_mb") is None else f"{row['peak_rss_mb']:.0f}"
        print(f"{row['stage']:<12} {row.get('frames', '-'):>6} {row.get('seconds', '-'):>8} "
              f"{rss:>13}  {notes or ''}")


if __name__ == "__main__":
    main()
