"""KITTI-360 sequences: rectified camera 0 images, Velodyne depth, optional 2D semantics.

Layout under the dataset root (frame f as 10 digits):
  data_2d_raw/<seq>/image_00/data_rect/<f>.png          rectified RGB
  calibration/perspective.txt                           lines 'P_rect_00: 12 numbers',
                                                        'R_rect_00: 9 numbers'
  calibration/calib_cam_to_velo.txt                     3x4 camera 0 (unrectified) -> Velodyne
  data_poses/<seq>/cam0_to_world.txt                    'frame 16 numbers': 4x4 rectified
                                                        camera 0 -> world (OpenCV axes, metres)
  data_3d_raw/<seq>/velodyne_points/data/<f>.bin        float32 x y z reflectance
  data_2d_semantics/train/<seq>/image_00/{semantic,instance}/<f>.png   optional GT; instance
                                                        = semanticId * 1000 + id
Frames without a pose or a scan are skipped. Depth is the z of the scan points projected
into the rectified camera (velo -> cam0 -> R_rect -> P_rect), the nearest point per pixel.
A segment is chosen by frame number: `first_frame` (config.data.first_frame) drops the frames
numbered below it, then frame_stride and max_frames (e.g. 200) apply. `save_kitti360` writes a
Scene in this layout (test folders).
"""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np

from panrecon_jax.data import readers
from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import LazyFrames, Scene
from panrecon_jax.workdir import write_bytes, write_png

# KITTI-360 semantic ids -> label names (kitti360scripts/helpers/labels.py).
KITTI360_LABELS = {
    0: "unlabeled", 1: "ego vehicle", 2: "rectification border", 3: "out of roi",
    4: "static", 5: "dynamic", 6: "ground", 7: "road", 8: "sidewalk", 9: "parking",
    10: "rail track", 11: "building", 12: "wall", 13: "fence", 14: "guard rail", 15: "bridge",
    16: "tunnel", 17: "pole", 18: "polegroup", 19: "traffic light", 20: "traffic sign",
    21: "vegetation", 22: "terrain", 23: "sky", 24: "person", 25: "rider", 26: "car",
    27: "truck", 28: "bus", 29: "caravan", 30: "trailer", 31: "train", 32: "motorcycle",
    33: "bicycle", 34: "garage", 35: "gate", 36: "stop", 37: "smallpole", 38: "lamp",
    39: "trash bin", 40: "vending machine", 41: "box", 42: "unknown construction",
    43: "unknown vehicle", 44: "unknown object",
}
PANOPTIC_BASE = 1000  # instance png = semanticId * 1000 + id


def read_perspective(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(P_rect_00 [3, 4], R_rect_00 [3, 3]) from calibration/perspective.txt."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: KITTI-360 perspective calibration not found")
    entries = {}
    for line in path.read_text().splitlines():
        key, sep, rest = line.partition(":")
        if sep:
            entries[key.strip()] = rest.split()
    out = []
    for key, shape in (("P_rect_00", (3, 4)), ("R_rect_00", (3, 3))):
        if key not in entries:
            raise ValueError(f"{path}: no '{key}:' line")
        try:
            vals = np.array(entries[key], np.float64)
        except ValueError:
            raise ValueError(f"{path}: '{key}' must hold numbers") from None
        if vals.size != shape[0] * shape[1]:
            raise ValueError(f"{path}: '{key}' must hold {shape[0] * shape[1]} numbers, "
                             f"got {vals.size}")
        out.append(vals.reshape(shape))
    P, R = out
    if np.abs(P[:, 3]).max() > 1e-6:
        raise ValueError(f"{path}: P_rect_00 has a non-zero 4th column {P[:, 3]}; camera 0 "
                         f"(the pose reference) must have none")
    return P, R


def project_lidar(points: np.ndarray, velo_to_rect: np.ndarray, K: np.ndarray,
                  hw: tuple[int, int], *, depth_max: float = 0.0) -> np.ndarray:
    """float32 [H, W] z-depth (m) of Velodyne points [N, >=3]; nearest point wins, 0 = none.

    velo_to_rect: float [4, 4] Velodyne -> rectified camera; K: float [3, 3].
    """
    h, w = hw
    pc = points[:, :3].astype(np.float64) @ velo_to_rect[:3, :3].T + velo_to_rect[:3, 3]
    z = pc[:, 2]
    front = z > 1e-3
    if depth_max > 0:
        front &= z <= depth_max
    pc, z = pc[front], z[front]
    uvw = pc @ np.asarray(K, np.float64).T
    u = np.floor(uvw[:, 0] / z + 0.5).astype(np.int64)
    v = np.floor(uvw[:, 1] / z + 0.5).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    depth = np.full(h * w, np.inf)
    np.minimum.at(depth, v[inside] * w + u[inside], z[inside])
    depth[~np.isfinite(depth)] = 0.0
    return depth.reshape(h, w).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class LidarDepthReader:
    """Depth float32 [H, W] m of one Velodyne .bin scan, projected into the rectified camera."""

    velo_to_rect: np.ndarray  # float [4, 4]
    K: np.ndarray  # float [3, 3]
    height: int
    width: int
    depth_max: float = 0.0

    def file_problem(self, path: Path) -> str | None:
        """What is wrong with the scan file (readers.stack_problems: it is not an image)."""
        path = Path(path)
        if not path.is_file():
            return "Velodyne scan not found"
        size = path.stat().st_size
        if size % 16:
            return (f"Velodyne scan must hold float32 x y z reflectance records (a multiple "
                    f"of 16 bytes), got {size} bytes")
        return None

    def __call__(self, path: Path) -> np.ndarray:
        path = Path(path)
        problem = self.file_problem(path)
        if problem:
            raise (FileNotFoundError if not path.is_file() else ValueError)(f"{path}: {problem}")
        raw = np.fromfile(path, dtype=np.float32)
        return project_lidar(raw.reshape(-1, 4), self.velo_to_rect, self.K,
                             (self.height, self.width), depth_max=self.depth_max)


def label_table(classes: ClassRegistry) -> np.ndarray:
    """int [45]: our class id of each KITTI-360 semantic id (by label name)."""
    table = np.zeros(max(KITTI360_LABELS) + 1, np.int64)
    ids = np.array(list(KITTI360_LABELS))
    table[ids] = readers.ids_by_name(classes, list(KITTI360_LABELS.values()))
    return table


def segment_start(frames: list[int], first_frame: int, *, where: str) -> list[int]:
    """The frame numbers of `frames` (ascending) from `first_frame` on (config.data.first_frame)."""
    if first_frame < 0:
        raise ValueError(f"config.data.first_frame must be >= 0, got {first_frame}")
    kept = [f for f in frames if f >= first_frame]
    if not kept:
        raise ValueError(f"{where}: config.data.first_frame={first_frame} is past the last "
                         f"usable frame ({frames[0]}..{frames[-1]} have a pose and a scan)")
    return kept


def load_kitti360(root: str | Path, sequence: str, *, classes: ClassRegistry | None = None,
                  frame_stride: int = 1, max_frames: int = 0, depth_max: float = 0.0,
                  first_frame: int = 0) -> Scene:
    """A KITTI-360 sequence (the segment from frame number `first_frame` on) as a lazy outdoor
    Scene (sparse LiDAR depth)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: KITTI-360 root folder not found")
    if not sequence:
        raise ValueError("KITTI-360 needs a sequence name (config.data.scene), e.g. "
                         "2013_05_28_drive_0000_sync")
    images = readers.numbered_files(root / "data_2d_raw" / sequence / "image_00" / "data_rect",
                                    r"(\d+)\.png")
    if not images:
        raise FileNotFoundError(f"{root / 'data_2d_raw' / sequence / 'image_00' / 'data_rect'}: "
                                f"no images")
    P, R_rect = read_perspective(root / "calibration" / "perspective.txt")
    cam_to_velo = np.eye(4)
    cam_to_velo[:3] = readers.read_matrix(root / "calibration" / "calib_cam_to_velo.txt", (3, 4),
                                          what="camera-to-Velodyne (3x4)")
    rect = np.eye(4)
    rect[:3, :3] = R_rect
    velo_to_rect = rect @ np.linalg.inv(cam_to_velo)

    rows = readers.read_rows(root / "data_poses" / sequence / "cam0_to_world.txt", 17,
                             what="cam0_to_world pose (frame index + 16 numbers)")
    poses = {int(r[0]): r[1:].reshape(4, 4) for r in rows}
    scans = root / "data_3d_raw" / sequence / "velodyne_points" / "data"
    if not scans.is_dir():
        raise FileNotFoundError(f"{scans}: Velodyne folder not found")
    with_pose = [f for f in images if f in poses]
    frames = [f for f in with_pose if (scans / f"{f:010d}.bin").is_file()]
    if len(with_pose) < len(images) or len(frames) < len(with_pose):
        warnings.warn(f"{root}/{sequence}: skipping {len(images) - len(with_pose)} images without "
                      f"a pose and {len(with_pose) - len(frames)} without a Velodyne scan",
                      stacklevel=2)
    if not frames:
        raise ValueError(f"{root}/{sequence}: no image has both a pose and a Velodyne scan")
    frames = segment_start(frames, first_frame, where=f"{root}/{sequence}")
    frames = np.array(frames)[readers.frame_indices(len(frames), stride=frame_stride,
                                                    max_frames=max_frames)]
    names = [f"{f:010d}" for f in frames]
    hw = readers.image_hw(images[frames[0]])
    K = P[:, :3]
    rgb = LazyFrames([images[f] for f in frames], readers.ColorReader(*hw), (*hw, 3), np.uint8)
    depth = LazyFrames([scans / f"{n}.bin" for n in names],
                       LidarDepthReader(velo_to_rect, K, *hw, depth_max), hw, np.float32)

    semantic = instance = None
    gt = root / "data_2d_semantics" / "train" / sequence / "image_00"
    if gt.is_dir() and classes is not None:
        sem_paths = [gt / "semantic" / f"{n}.png" for n in names]
        inst_paths = [gt / "instance" / f"{n}.png" for n in names]
        lacking = [str(p.relative_to(gt)) for p in sem_paths + inst_paths if not p.is_file()]
        if lacking:
            raise FileNotFoundError(f"{gt}: {len(lacking)} label files missing for the selected "
                                    f"frames: {lacking[:10]}")
        semantic, instance = readers.label_stacks(sem_paths, inst_paths, label_table(classes),
                                                  classes.thing_mask(), hw,
                                                  panoptic_base=PANOPTIC_BASE)
    return Scene(rgb=rgb, depth=depth, K=K, c2w=np.stack([poses[f] for f in frames]),
                 names=names, classes=classes, semantic=semantic, instance=instance,
                 name=sequence, outdoor=True, source=str(root))


# A KITTI-like rig for written folders: camera 0 (x right, y down, z forward) to the Velodyne
# (x forward, y left, z up), mounted 0.8 m ahead and 0.3 m above, with a small rectification.
WRITER_CAM_TO_VELO = np.array([[0.0, 0.0, 1.0, 0.8], [-1.0, 0.0, 0.0, 0.0],
                               [0.0, -1.0, 0.0, 0.3], [0.0, 0.0, 0.0, 1.0]])
WRITER_R_RECT = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.01), -np.sin(0.01)],
                          [0.0, np.sin(0.01), np.cos(0.01)]])


def _numbers(values: np.ndarray) -> str:
    return " ".join(f"{v:.17g}" for v in np.asarray(values, np.float64).ravel())


def lidar_points(depth: np.ndarray, K: np.ndarray, rect_to_velo: np.ndarray) -> np.ndarray:
    """float32 [P, 4] Velodyne records (x y z reflectance 0) of the pixels with depth > 0.

    depth: float [H, W] z-depth m; the points are the pixel centres at that depth, so
    `project_lidar` puts each one back on its pixel; rect_to_velo: float [4, 4].
    """
    v, u = np.nonzero(np.asarray(depth) > 0)
    z = np.asarray(depth, np.float64)[v, u]
    pix = np.stack([u, v, np.ones_like(u)], axis=1).astype(np.float64)
    rect = (pix @ np.linalg.inv(np.asarray(K, np.float64)).T) * z[:, None]
    velo = rect @ rect_to_velo[:3, :3].T + rect_to_velo[:3, 3]
    return np.hstack([velo, np.zeros((len(z), 1))]).astype(np.float32)


def save_kitti360(scene: Scene, root: str | Path, sequence: str, *,
                  first_number: int = 0) -> Path:
    """Write `scene` in the KITTI-360 layout above (frames numbered from first_number); root.

    One K for all frames (P_rect_00); depth becomes Velodyne points through the WRITER_* rig;
    labels (by class name, instances as KITTI semanticId * 1000 + id) when the scene has them.
    """
    root = Path(root)
    K = np.asarray(scene.K, np.float64)
    if not np.allclose(K, K[:1], rtol=0, atol=1e-9):
        raise ValueError(f"{root}: KITTI-360 has one P_rect_00, but the scene's frames have "
                         f"different K")
    rect = np.eye(4)
    rect[:3, :3] = WRITER_R_RECT
    rect_to_velo = WRITER_CAM_TO_VELO @ np.linalg.inv(rect)
    P = np.hstack([K[0], np.zeros((3, 1))])
    write_bytes(root / "calibration" / "perspective.txt", (
        f"S_rect_00: {scene.width} {scene.height}\nP_rect_00: {_numbers(P)}\n"
        f"R_rect_00: {_numbers(WRITER_R_RECT)}\n").encode())
    write_bytes(root / "calibration" / "calib_cam_to_velo.txt",
                (_numbers(WRITER_CAM_TO_VELO[:3]) + "\n").encode())
    numbers = first_number + np.arange(scene.num_frames)
    write_bytes(root / "data_poses" / sequence / "cam0_to_world.txt", "".join(
        f"{n} {_numbers(c2w)}\n" for n, c2w in zip(numbers, scene.c2w)).encode())
    kitti_id = _kitti_ids(scene) if scene.has_labels else None
    gt = root / "data_2d_semantics" / "train" / sequence / "image_00"
    for i, n in enumerate(numbers):
        name = f"{n:010d}"
        write_png(root / "data_2d_raw" / sequence / "image_00" / "data_rect" / f"{name}.png",
                  np.asarray(scene.rgb[i], np.uint8))
        write_bytes(root / "data_3d_raw" / sequence / "velodyne_points" / "data" / f"{name}.bin",
                    lidar_points(scene.depth[i], K[0], rect_to_velo).tobytes())
        if kitti_id is not None:
            sem = kitti_id[np.asarray(scene.semantic[i], np.int64)]
            ins = np.asarray(scene.instance[i], np.int64)
            write_png(gt / "semantic" / f"{name}.png", sem.astype(np.uint8))
            write_png(gt / "instance" / f"{name}.png",
                      (sem * PANOPTIC_BASE + np.where(ins > 0, ins, 0)).astype(np.uint16))
    return root


def _kitti_ids(scene: Scene) -> np.ndarray:
    """int [C + 1]: the KITTI-360 semantic id of each of the scene's class ids (0 = unlabeled)."""
    by_name = {name: k for k, name in KITTI360_LABELS.items()}
    names = scene.classes.names
    lacking = [n for n in names if n not in by_name]
    if lacking:
        raise ValueError(f"classes {lacking} have no KITTI-360 label of that name")
    top = int(np.asarray(scene.instance[:]).max(initial=0))
    if top >= PANOPTIC_BASE:
        raise ValueError(f"instance id {top} does not fit KITTI-360's semanticId * "
                         f"{PANOPTIC_BASE} + id")
    return np.array([0] + [by_name[n] for n in names], np.int64)
