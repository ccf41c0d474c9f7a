"""Write a tiny example of every input layout and mask format the importers read, to try them.

  python experiments/make_format_examples.py --out /tmp/formats

writes, from one 4-frame 32x24 synthetic room (tests/test_loaders_formats.py and
tests/test_import_masks.py use the same writers):
  room_flat/                        7-Scenes flat layout (save_sevenscenes), the reference
  3dmatch_scene/seq-01, seq-02/     3DMatch / 7-Scenes as published, intrinsics in the scene folder
  rgbd_dataset_freiburg1_room/      TUM RGB-D (rgb.txt, depth.txt, groundtruth.txt)
  nerfstudio_scan/                  transforms.json with depth, colour at 2x the depth size
  Replica/room0/                    Replica as NICE-SLAM ships it (cam_params.json in Replica/)
  masks_grounded_sam/, masks_instance_pngs/, masks_instance_pngs.csv, masks_coco.json
                                    hand-drawn example masks (not a model's output) for the
                                    room's frames frame-000000 and frame-000001, in each format
and prints the command that loads or imports each one. The layouts are written from the
published format descriptions, not from the loaders' code.
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from panrecon_jax.config import load_config  # noqa: E402
from panrecon_jax.data.scene import Scene  # noqa: E402
from panrecon_jax.data.sevenscenes import load_sevenscenes, save_sevenscenes  # noqa: E402
from panrecon_jax.data.synthetic import make_room  # noqa: E402
from panrecon_jax.workdir import write_png  # noqa: E402

N, H, W = 4, 24, 32
TUM_T0 = 1305031102.0  # seconds; frame i's depth at TUM_T0 + 0.1 i, its colour 7 ms later


def mat_rows(mats) -> str:
    return "".join(" ".join(f"{v:.17g}" for v in m.ravel()) + "\n" for m in mats)


def write_flat_room(folder: Path, seed: int = 0) -> tuple[Path, Scene]:
    """(folder, Scene re-read from it): a tiny room in the flat 7-Scenes layout."""
    config = load_config(str(REPO / "configs" / "smoke.py"), {"data.synthetic.num_frames": N,
                                              "data.synthetic.height": H,
                                              "data.synthetic.width": W})
    save_sevenscenes(make_room(config.data.synthetic, seed=seed), folder)
    return folder, load_sevenscenes(folder)


# ---- input layouts ------------------------------------------------------------------------
def write_sequences(flat: Path, dest: Path) -> Path:
    """dest/seq-01 (frames 0, 1) and dest/seq-02 (2, 3); K and classes.json in dest."""
    for seq, frames in (("seq-01", (0, 1)), ("seq-02", (2, 3))):
        (dest / seq).mkdir(parents=True)
        for i in frames:
            for f in flat.glob(f"frame-{i:06d}.*"):
                shutil.copy(f, dest / seq / f.name)
    for name in ("camera-intrinsics.txt", "classes.json"):
        shutil.copy(flat / name, dest)
    return dest


def write_tum(scene: Scene, folder: Path) -> Path:
    """A TUM sequence of `scene`: depth at t_i, rgb 7 ms later, a decoy pose 9 ms after t_i,
    and one colour frame with no depth near it."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    header = "# {}\n# file: 'rgbd_dataset_freiburg1_xyz.bag'\n# timestamp filename\n"
    rgb_lines, depth_lines, gt = [header.format("color images")], [header.format("depth")], []
    decoy = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    for i in range(scene.num_frames):
        t = TUM_T0 + 0.1 * i
        stamp = f"{t + 0.007:.6f}"
        cv2.imwrite(str(folder / "rgb" / f"{stamp}.png"), scene.rgb[i][..., ::-1])
        write_png(folder / "depth" / f"{t:.6f}.png",
                  np.rint(scene.depth[i] * 5000).astype(np.uint16))
        rgb_lines.append(f"{stamp} rgb/{stamp}.png\n")
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png\n")
        for dt, R in ((0.0, scene.c2w[i, :3, :3]), (0.009, decoy), (-0.05, decoy)):
            q = Rotation.from_matrix(R).as_quat()  # x y z w, as TUM writes them
            gt.append(f"{t + dt:.4f} " + " ".join(f"{v:.9f}" for v in scene.c2w[i, :3, 3])
                      + " " + " ".join(f"{v:.9f}" for v in q) + "\n")
    rgb_lines.append(f"{t + 0.5:.6f} rgb/late.png\n")  # no depth within 0.02 s
    (folder / "rgb.txt").write_text("".join(rgb_lines))
    (folder / "depth.txt").write_text("".join(depth_lines))
    (folder / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(gt))
    return folder


def write_nerfstudio(scene: Scene, folder: Path, *, npy: bool = False) -> Path:
    """transforms.json of `scene`, colour at 2x the depth size, frames listed out of order;
    depth as mm PNGs (default unit) or, with npy, cm .npy and per-frame intrinsics."""
    (folder / "images").mkdir(parents=True)
    (folder / "depth").mkdir()
    K = scene.K[0]
    h, w = scene.height, scene.width
    # 2x the depth size (centres scale as (c + 0.5) * 2 - 0.5), then nerfstudio's +0.5 centres
    cam = {"fl_x": 2 * K[0, 0], "fl_y": 2 * K[1, 1], "cx": 2 * K[0, 2] + 0.5 + 0.5,
           "cy": 2 * K[1, 2] + 0.5 + 0.5, "w": 2 * w, "h": 2 * h}
    flip = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes -> OpenGL (its own inverse)
    frames = []
    for i in reversed(range(scene.num_frames)):
        stem = f"frame_{i + 1:05d}"
        write_png(folder / "images" / f"{stem}.png",
                  cv2.resize(scene.rgb[i], (2 * w, 2 * h), interpolation=cv2.INTER_NEAREST))
        frame = {"file_path": f"images/{stem}.png",
                 "transform_matrix": (scene.c2w[i] @ flip).tolist()}
        if npy:
            np.save(folder / "depth" / f"{stem}.npy", scene.depth[i] * 100.0)
            frame["depth_file_path"] = f"depth/{stem}.npy"
            frame.update(cam)
        else:
            write_png(folder / "depth" / f"{stem}.png",
                      np.rint(scene.depth[i] * 1000).astype(np.uint16))
            frame["depth_file_path"] = f"depth/{stem}.png"
        frames.append(frame)
    meta = {"camera_model": "OPENCV", "frames": frames}
    meta.update({"depth_unit_scale_factor": 0.01} if npy else cam)
    (folder / "transforms.json").write_text(json.dumps(meta, indent=1))
    return folder


def write_replica_nice(scene: Scene, root: Path) -> Path:
    """root/Replica/room0/{results/, traj.txt} and root/Replica/cam_params.json."""
    folder = root / "Replica" / "room0"
    (folder / "results").mkdir(parents=True)
    K = scene.K[0]
    cam = {"camera": {"w": scene.width, "h": scene.height, "fx": K[0, 0], "fy": K[1, 1],
                      "cx": K[0, 2], "cy": K[1, 2], "scale": 6553.5}}
    (root / "Replica" / "cam_params.json").write_text(json.dumps(cam))
    for i in range(scene.num_frames):
        cv2.imwrite(str(folder / "results" / f"frame{i:06d}.jpg"), scene.rgb[i][..., ::-1])
        write_png(folder / "results" / f"depth{i:06d}.png",
                  np.rint(scene.depth[i] * 6553.5).astype(np.uint16))
    (folder / "traj.txt").write_text(mat_rows(scene.c2w))
    return folder


# ---- mask formats -------------------------------------------------------------------------
def example_masks(h: int = H, w: int = W) -> dict[str, list[tuple[np.ndarray, str, float]]]:
    """Hand-drawn masks per frame: (bool [h, w], tool label, score). The chair overlaps the
    table (the chair scores higher), 'couch' is a prompt word of sofa, 'lampshade' is in no
    prompt list, 'wall' is stuff."""
    def box(r0, r1, c0, c1):
        m = np.zeros((h, w), bool)
        m[r0:r1, c0:c1] = True
        return m
    return {"frame-000000": [(box(0, 8, 0, w), "wall", 0.55), (box(10, 20, 4, 14), "chair", 0.9),
                             (box(12, 22, 10, 24), "table", 0.6),
                             (box(2, 6, 26, 30), "lampshade", 0.4)],
            "frame-000001": [(box(8, 18, 16, 30), "couch", 0.75),
                             (box(14, 23, 2, 9), "chair", 0.35)]}


def write_grounded_sam(frames, folder: Path, *, per_object: bool = False) -> Path:
    """One folder per frame: mask.json {value, label, logit} and a mask.png id image; with
    per_object, label.json {"mask": [...]} in the 'chair(0.45)' form and mask_<value>.png."""
    for name, masks in frames.items():
        d = folder / name
        d.mkdir(parents=True)
        entries = [{"value": 0, "label": "background"}]
        ids = np.zeros(masks[0][0].shape, np.uint8)
        for k in sorted(range(len(masks)), key=lambda k: masks[k][2]):  # higher score on top
            ids[masks[k][0]] = k + 1
        for k, (m, label, score) in enumerate(masks, 1):
            if per_object:
                write_png(d / f"mask_{k}.png", m.astype(np.uint8) * 255)
                entries.append({"value": k, "label": f"{label}({score:.2f})", "box": [0, 0, 1, 1]})
            else:
                entries.append({"value": k, "label": label, "logit": score, "box": [0, 0, 1, 1]})
        if per_object:
            (d / "label.json").write_text(json.dumps({"tags": "", "mask": entries}))
        else:
            write_png(d / "mask.png", ids)
            (d / "mask.json").write_text(json.dumps(entries))
    return folder


def write_instance_pngs(frames, folder: Path) -> Path:
    """<frame>_<k>_<class>_<score>.png per instance (0 / 255), Detectron2-export style."""
    folder.mkdir(parents=True)
    for name, masks in frames.items():
        for k, (m, label, score) in enumerate(masks):
            write_png(folder / f"{name}_{k}_{label}_{score:.3f}.png", m.astype(np.uint8) * 255)
    return folder


def write_instance_csv(frames, path: Path) -> Path:
    """A CSV file,frame,class,score with the masks in masks/<frame>/<k>.png beside it."""
    rows = []
    for name, masks in frames.items():
        for k, (m, label, score) in enumerate(masks):
            rel = f"masks/{name}/{k}.png"
            write_png(path.parent / rel, m.astype(np.uint8) * 255)
            rows.append({"file": rel, "frame": name, "class": label, "score": score})
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, ["file", "frame", "class", "score"])
        writer.writeheader()
        writer.writerows(rows)
    return path


def write_coco(frames, path: Path, *, rle: bool = True) -> Path:
    """A COCO JSON: RLE masks (pycocotools) or, rle=False, polygons of the box outlines."""
    cats = sorted({label for masks in frames.values() for _, label, _ in masks})
    doc = {"images": [], "annotations": [],
           "categories": [{"id": i + 1, "name": c} for i, c in enumerate(cats)]}
    for image_id, (name, masks) in enumerate(frames.items(), 1):
        h, w = masks[0][0].shape
        doc["images"].append({"id": image_id, "file_name": f"images/{name}.color.png",
                              "height": h, "width": w})
        for m, label, score in masks:
            if rle:
                from pycocotools import mask as mask_utils

                seg = mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))
                seg["counts"] = seg["counts"].decode("ascii")
            else:  # pixel (u, v) covers [u, u + 1) x [v, v + 1) in COCO coordinates
                rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
                x0, x1, y0, y1 = cols[0], cols[-1] + 1, rows[0], rows[-1] + 1
                seg = [[float(v) for v in (x0, y0, x1, y0, x1, y1, x0, y1)]]
            doc["annotations"].append({"id": len(doc["annotations"]) + 1, "image_id": image_id,
                                       "category_id": cats.index(label) + 1,
                                       "segmentation": seg, "score": score,
                                       "area": int(m.sum()), "iscrowd": 0})
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return path


def write_examples(out: Path) -> dict[str, Path]:
    """Every example above under `out`; returns {what: path}."""
    out.mkdir(parents=True, exist_ok=True)
    flat, scene = write_flat_room(out / "room_flat")
    masks = example_masks(scene.height, scene.width)
    return {"flat": flat, "3dmatch": write_sequences(flat, out / "3dmatch_scene"),
            "tum": write_tum(scene, out / "rgbd_dataset_freiburg1_room"),
            "nerfstudio": write_nerfstudio(scene, out / "nerfstudio_scan"),
            "replica_nice": write_replica_nice(scene, out),
            "grounded_sam": write_grounded_sam(masks, out / "masks_grounded_sam"),
            "instance_pngs": write_instance_pngs(masks, out / "masks_instance_pngs"),
            "instance_csv": write_instance_csv(masks, out / "masks_csv" / "masks.csv"),
            "coco": write_coco(masks, out / "masks_coco.json",  # RLE where pycocotools is
                               rle=importlib.util.find_spec("pycocotools") is not None)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="empty folder to write the examples into")
    out = Path(ap.parse_args().out)
    if out.exists() and any(out.iterdir()):
        sys.exit(f"error: {out} is not empty")
    paths = write_examples(out)
    K = load_sevenscenes(paths["flat"]).K[0]
    k = f"({K[0, 0]:.6f}, {K[1, 1]:.6f}, {K[0, 2]}, {K[1, 2]})"
    run = "python experiments/reconstruct.py"
    print(f"wrote {out}; try:")
    for what, cfg in (("3dmatch", f"configs/sevenscenes.py:{paths['3dmatch']}"),
                      ("tum", f"configs/tum.py:{paths['tum']} --config.data.intrinsics=\"{k}\""),
                      ("nerfstudio", f"configs/nerfstudio.py:{paths['nerfstudio']}"),
                      ("replica_nice", f"configs/base.py --config.data.source=replica_nice "
                                       f"--config.data.path={paths['replica_nice']}")):
        print(f"  {run} --config {cfg} --config.pipeline.stop_after=stage1 "
              f"--config.train.stage1_steps=20 --workdir {out}/run_{what}")
    for what, fmt in (("grounded_sam", "grounded_sam"), ("instance_pngs", "instance_pngs"),
                      ("instance_csv", "instance_pngs"), ("coco", "coco")):
        print(f"  python experiments/import_masks.py --format {fmt} --in {paths[what]} "
              f"--out {out}/imported_{what} --classes configs/synthetic_room.py")


if __name__ == "__main__":
    main()
