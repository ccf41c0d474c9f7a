"""Per-file readers the dataset loaders hand to `LazyFrames`, and their small text parsers.

Every reader is a picklable callable `reader(path) -> array` so a loader keeps only paths in
memory. Images come out at the depth resolution H x W: colour is resized (area / linear),
labels nearest-neighbour. Depth is float32 metres, z-depth, 0 = no measurement. Errors name
the file and what was expected (never a bare OpenCV message).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Iterator, Mapping, Sequence

import cv2
import numpy as np

from panrecon_jax.data.classes import ClassRegistry
from panrecon_jax.data.scene import LazyFrames
from panrecon_jax.errors import UserInputError
from panrecon_jax.workdir import read_image


# ---- text files ---------------------------------------------------------------------------
def read_matrix(path: str | Path, shape: tuple[int, int], *, what: str = "matrix") -> np.ndarray:
    """float64 `shape` matrix from a whitespace text file (e.g. a 4x4 pose, a 3x3 K)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} file not found")
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise ValueError(f"{path}: {what} file must hold {shape[0]}x{shape[1]} numbers, "
                         f"found text that is not a number") from None
    if values.size != shape[0] * shape[1]:
        raise ValueError(f"{path}: {what} file must hold {shape[0]}x{shape[1]} = "
                         f"{shape[0] * shape[1]} numbers, found {values.size}")
    return values.reshape(shape)


def read_matrices(paths: Sequence[Path], shape: tuple[int, int], *, what: str) -> np.ndarray:
    """float64 [N, *shape] from one text file per frame; every bad or missing file is named."""
    out, problems = [], []
    for path in paths:
        try:
            out.append(read_matrix(path, shape, what=what))
        except (FileNotFoundError, ValueError) as e:
            problems.append(str(e))
    if problems:
        raise UserInputError(problems)
    return np.stack(out)


def text_lines(path: Path, *, comment: str | None = None) -> Iterator[tuple[int, str]]:
    """(1-based line number, stripped line) of each non-empty line not starting with `comment`."""
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if line and not (comment and line.startswith(comment)):
            yield lineno, line


def read_rows(path: str | Path, width: int, *, what: str) -> np.ndarray:
    """float64 [rows, width]: one record of `width` numbers per non-empty line."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} file not found")
    rows = []
    for lineno, line in text_lines(path):
        try:
            row = [float(v) for v in line.split()]
        except ValueError:
            raise ValueError(f"{path}:{lineno}: {what}: expected {width} numbers, "
                             f"got {line[:80]!r}") from None
        if len(row) != width:
            raise ValueError(f"{path}:{lineno}: {what}: expected {width} numbers, got {len(row)}")
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: {what} file is empty")
    return np.asarray(rows, np.float64)


def numbered_files(folder: Path, pattern: str) -> dict[int, Path]:
    """{index: path} of the files in `folder` whose name matches `pattern` (one int group)."""
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: folder not found")
    rx = re.compile(pattern)
    out = {}
    for p in folder.iterdir():
        m = rx.fullmatch(p.name)
        if m:
            out[int(m.group(1))] = p
    return dict(sorted(out.items()))


def require_files(paths: Sequence[Path], where: Path, what: str) -> None:
    """Name the first missing files of a listing before any is read (`what`: 'listed files')."""
    lacking = [str(p) for p in paths if not p.is_file()]
    if lacking:
        raise FileNotFoundError(f"{where}: {len(lacking)} {what} are missing: {lacking[:10]}")


def frame_indices(n: int, *, stride: int = 1, max_frames: int = 0) -> np.ndarray:
    """int [M]: every `stride`-th of n frames, the first `max_frames` of those (0 = all)."""
    if stride < 1:
        raise ValueError(f"data.frame_stride must be >= 1, got {stride}")
    if max_frames < 0:
        raise ValueError(f"data.max_frames must be >= 0 (0 = all), got {max_frames}")
    idx = np.arange(0, n, stride)
    return idx[:max_frames] if max_frames else idx


def intrinsics_matrix(fx_fy_cx_cy: Sequence[float], *, what: str) -> np.ndarray:
    """K [3, 3] from (fx, fy, cx, cy) in pixels; `what` names the source in errors."""
    try:
        fx, fy, cx, cy = (float(v) for v in fx_fy_cx_cy)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected 4 numbers (fx, fy, cx, cy) in pixels, got "
                         f"{fx_fy_cx_cy!r}") from None
    if not (np.isfinite([fx, fy, cx, cy]).all() and fx > 0 and fy > 0):
        raise ValueError(f"{what}: fx, fy must be > 0 and all finite, got {(fx, fy, cx, cy)}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, src_hw: tuple[int, int], dst_hw: tuple[int, int]) -> np.ndarray:
    """K [3, 3] of an image resized from src_hw to dst_hw (pixel-centre convention, as cv2)."""
    sy, sx = dst_hw[0] / src_hw[0], dst_hw[1] / src_hw[1]
    K = np.asarray(K, np.float64).copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return K


def ids_by_name(classes: ClassRegistry, names: Sequence[str]) -> np.ndarray:
    """int [len(names)]: our class id of each dataset class name (exact class name or prompt
    word, case-insensitive; no substring guesses), 0 where none matches."""
    words = {}
    for i, c in enumerate(classes.classes):
        for w in (c.name, *c.prompts):
            words.setdefault(w.strip().lower(), i + 1)
    return np.array([words.get(str(n).strip().lower(), 0) for n in names], dtype=np.int64)


def image_hw(path: Path) -> tuple[int, int]:
    """(H, W) of an image file, read once."""
    img = read_image(path, unchanged=True)
    return int(img.shape[0]), int(img.shape[1])


def files_without_depth(folders: Sequence[Path]) -> list[str]:
    """Problems for 7-Scenes-style frames that have a colour or pose file but no depth PNG
    (the frame list comes from the depth files, so such frames would vanish silently)."""
    out = []
    for folder in folders:
        others = numbered_files(folder, r"frame-(\d+)\.(?:color\.(?:png|jpg)|pose\.txt)")
        depth = numbered_files(folder, r"frame-(\d+)\.depth\.png")
        lacking = [f"frame-{i:06d}" for i in others if i not in depth]
        if lacking:
            more = " ..." if len(lacking) > 10 else ""
            out.append(f"{folder}: {len(lacking)} frames have a colour or pose file but no "
                       f"frame-XXXXXX.depth.png: {lacking[:10]}{more}")
    return out


# ---- cheap file checks: header and end marker, no decode ----------------------------------
@dataclasses.dataclass(frozen=True)
class ImageHeader:
    """What an image file says about itself without decoding its pixels."""

    height: int
    width: int
    channels: int
    bit_depth: int  # bits per sample
    complete: bool  # the file ends with its format's end marker (PNG IEND, JPEG EOI)

    @property
    def hw(self) -> tuple[int, int]:
        return self.height, self.width


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}  # PNG colour type -> channels (palette: RGB)
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_header(data: bytes) -> tuple[int, int, int, int] | None:
    """(H, W, channels, bits) from the first SOF segment of JPEG bytes, None if not found."""
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2:pos + 4], "big")
        if marker in _JPEG_SOF and pos + 10 <= len(data):
            bits = data[pos + 4]
            h = int.from_bytes(data[pos + 5:pos + 7], "big")
            w = int.from_bytes(data[pos + 7:pos + 9], "big")
            return h, w, data[pos + 9], bits
        pos += 2 + length
    return None


def image_header(path: str | Path) -> ImageHeader:
    """Size, channels, bit depth and completeness of a PNG or JPEG from its first and last
    bytes (other formats are decoded); ValueError naming the file when it is not an image."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image file not found")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(1 << 16)
        f.seek(max(0, size - 64))
        tail = f.read()
    if head.startswith(_PNG_SIGNATURE) and head[12:16] == b"IHDR" and len(head) >= 26:
        w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        return ImageHeader(h, w, _PNG_CHANNELS.get(head[25], 0), head[24],
                           b"IEND" in tail[-16:])
    if head.startswith(b"\xff\xd8"):
        found = _jpeg_header(head)
        if found is None and size > len(head):  # large EXIF block before the frame header
            found = _jpeg_header(path.read_bytes())
        if found is None:
            raise ValueError(f"{path}: JPEG without a frame header (corrupt file)")
        h, w, c, bits = found
        return ImageHeader(h, w, c, bits, b"\xff\xd9" in tail.rstrip(b"\x00")[-4:])
    img = read_image(path, unchanged=True)  # any other format OpenCV reads: decode it
    bits = 8 * img.dtype.itemsize
    return ImageHeader(img.shape[0], img.shape[1], 1 if img.ndim == 2 else img.shape[2], bits,
                       True)


def _aspect_problem(hw: tuple[int, int], ref_hw: tuple[int, int], what: str,
                    tol: float = 0.01) -> str | None:
    """Why an image of hw cannot be resized onto ref_hw, or None when the aspects agree."""
    a, b = hw[1] / hw[0], ref_hw[1] / ref_hw[0]
    if abs(a / b - 1) <= tol:
        return None
    return (f"{what} is {hw[1]}x{hw[0]} (aspect {a:.3f}) but the depth frames are "
            f"{ref_hw[1]}x{ref_hw[0]} (aspect {b:.3f}); resizing would distort it")


# ---- frame readers ------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class ColorReader:
    """uint8 RGB [H, W, 3] resized to (height, width)."""

    height: int
    width: int
    # True when the loader has the intrinsics of both cameras (then another aspect is its
    # business); False: a colour image of another aspect ratio than depth is an error
    both_intrinsics: bool = False

    def header_problem(self, h: ImageHeader) -> str | None:
        """Why this colour file cannot be read onto the depth frames, None if it can."""
        if h.channels not in (1, 2, 3, 4):  # OpenCV reads any of these as RGB
            return f"colour must be an RGB or grey image, got {h.channels} channels"
        problem = None if self.both_intrinsics else _aspect_problem(
            h.hw, (self.height, self.width), "colour")
        return problem and (problem + "; register the colour to the depth camera first (only "
                            "a loader given both cameras' intrinsics may resize across aspects)")

    def __call__(self, path: Path) -> np.ndarray:
        img = read_image(path)
        if img.shape[:2] != (self.height, self.width):
            shrink = img.shape[0] > self.height
            img = cv2.resize(img, (self.width, self.height),
                             interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return img


def clear_invalid_depth(depth: np.ndarray, depth_max: float,
                        invalid: np.ndarray | None = None) -> np.ndarray:
    """depth float32 [H, W] metres with non-finite, negative, > depth_max (if > 0) and
    `invalid` (bool [H, W]) pixels set to 0 = no measurement, in place."""
    bad = ~np.isfinite(depth) | (depth < 0)
    if invalid is not None:
        bad |= invalid
    if depth_max > 0:
        bad |= depth > depth_max
    depth[bad] = 0.0
    return depth


@dataclasses.dataclass(frozen=True)
class DepthPNGReader:
    """float32 [H, W] metres from an integer depth PNG of `scale` units per metre."""

    scale: float = 1000.0
    depth_max: float = 0.0  # metres; beyond -> 0 (0 = keep all)
    invalid: int | None = None  # raw value meaning "no measurement" besides 0 (7-Scenes: 65535)

    def header_problem(self, h: ImageHeader) -> str | None:
        """Why this file is not integer depth, None if it is (8-bit PNGs hold at most 255 units)."""
        if h.channels != 1:
            return f"depth must be a single-channel 16-bit PNG, got {h.channels} channels"
        if h.bit_depth != 16:
            return (f"depth PNG is {h.bit_depth}-bit; depth must be 16-bit (uint16, "
                    f"{self.scale:g} units per metre = config.data.depth_scale): an 8-bit PNG "
                    f"holds at most 255 units ({255 / self.scale:.3f} m)")
        return None

    def __call__(self, path: Path) -> np.ndarray:
        raw = read_image(path, unchanged=True)
        if raw.ndim != 2 or raw.dtype not in (np.uint16, np.uint8, np.int32, np.float32):
            raise ValueError(f"{path}: depth must be a single-channel 16-bit PNG, got "
                             f"{raw.dtype} of shape {raw.shape}")
        depth = raw.astype(np.float32) / np.float32(self.scale)
        return clear_invalid_depth(depth, self.depth_max,
                                   None if self.invalid is None else raw == self.invalid)


def lookup(table: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """table[ids] with ids outside the table mapped to 0."""
    ids = ids.astype(np.int64)
    ok = (ids >= 0) & (ids < len(table))
    return np.where(ok, table[np.where(ok, ids, 0)], 0)


def _read_label(path: Path, height: int, width: int) -> np.ndarray:
    raw = read_image(path, unchanged=True)
    if raw.ndim != 2:
        raise ValueError(f"{path}: label image must be single-channel (8 or 16 bit), "
                         f"got shape {raw.shape}")
    if raw.shape != (height, width):
        raw = cv2.resize(raw, (width, height), interpolation=cv2.INTER_NEAREST)
    return raw


@dataclasses.dataclass(frozen=True)
class SemanticReader:
    """uint16 [H, W] our class ids: raw dataset ids mapped through `table` (outside -> 0)."""

    table: np.ndarray  # int [R]: our id of raw id r
    height: int
    width: int

    def header_problem(self, h: ImageHeader) -> str | None:
        """Why this label file cannot be read onto the frames (nearest resize keeps the aspect)."""
        if h.channels != 1:
            return f"label image must be single-channel (8 or 16 bit), got {h.channels} channels"
        return _aspect_problem(h.hw, (self.height, self.width), "label image")

    def __call__(self, path: Path) -> np.ndarray:
        return lookup(self.table, _read_label(path, self.height, self.width)).astype(np.uint16)


@dataclasses.dataclass(frozen=True)
class InstanceReader:
    """uint16 [H, W] GT instance ids, 0 on stuff / unknown classes (read beside the semantics).

    `semantic_of` maps each instance file to its semantic file; `thing` is bool [C + 1].
    With `panoptic_base` > 0 the instance PNG holds class * base + id (KITTI-360: 1000) and
    pixels whose id part is 0 have no instance.
    """

    semantic_of: Mapping[Path, Path]
    semantic: SemanticReader
    thing: np.ndarray
    panoptic_base: int = 0

    def header_problem(self, h: ImageHeader) -> str | None:
        return self.semantic.header_problem(h)

    def __call__(self, path: Path) -> np.ndarray:
        sem = self.semantic(self.semantic_of[Path(path)])
        raw = _read_label(path, self.semantic.height, self.semantic.width).astype(np.int64)
        keep = self.thing[sem] & (raw > 0)
        if self.panoptic_base:
            keep &= (raw >= self.panoptic_base) & (raw % self.panoptic_base > 0)
        if raw.max(initial=0) > np.iinfo(np.uint16).max:
            raise ValueError(f"{path}: instance ids above 65535 do not fit uint16")
        return np.where(keep, raw, 0).astype(np.uint16)


def label_stacks(sem_paths: Sequence[Path], inst_paths: Sequence[Path], table: np.ndarray,
                 thing: np.ndarray, hw: tuple[int, int], *, panoptic_base: int = 0):
    """(semantic, instance) LazyFrames uint16 [N, H, W] for paired label files."""
    sem = SemanticReader(np.asarray(table, np.int64), *hw)
    inst = InstanceReader(dict(zip(map(Path, inst_paths), map(Path, sem_paths))), sem,
                          np.asarray(thing, bool), panoptic_base)
    return (LazyFrames(sem_paths, sem, hw, np.uint16), LazyFrames(inst_paths, inst, hw, np.uint16))


def stack_problems(stack, what: str) -> tuple[dict[str, list[Path]], list[str]]:
    """Cheap checks of every file of a LazyFrames stack: a readable header, the format's end
    marker (a truncated file), the reader's expectations (`reader.header_problem`), and one
    size for all frames. Returns ({problem: [files]}, notes); in-memory stacks have none."""
    problems: dict[str, list[Path]] = {}
    notes: list[str] = []
    if not isinstance(stack, LazyFrames):
        return problems, notes
    own_check = getattr(stack.reader, "file_problem", None)  # frames that are not images
    if own_check is not None:
        for path in stack.paths:
            problem = own_check(path)
            if problem:
                problems.setdefault(problem, []).append(path)
        return problems, notes
    check = getattr(stack.reader, "header_problem", None)
    sizes: dict[tuple[int, int], list[Path]] = {}
    for path in stack.paths:
        try:
            h = image_header(path)
        except (FileNotFoundError, ValueError) as e:
            problems.setdefault(str(e).split(": ", 1)[-1], []).append(path)
            continue
        if not h.complete:
            problems.setdefault(f"{what} file is truncated (no end marker): re-export or "
                                f"remove the frame", []).append(path)
        problem = check(h) if check else None
        if problem:
            problems.setdefault(problem, []).append(path)
        sizes.setdefault(h.hw, []).append(path)
    if len(sizes) > 1:
        common = max(sizes, key=lambda hw: len(sizes[hw]))
        flagged = {p for paths in problems.values() for p in paths}
        for hw, paths in sizes.items():
            odd = [p for p in paths if p not in flagged]
            if hw != common and odd:
                problems.setdefault(f"{what} frame is {hw[1]}x{hw[0]} but the other {what} "
                                    f"frames are {common[1]}x{common[0]}", []).extend(odd)
    frame_hw = tuple(stack.shape[1:3])
    flagged = {p for paths in problems.values() for p in paths}
    for hw, paths in sizes.items():
        if hw != frame_hw and not flagged.intersection(paths):
            k_note = "; the depth camera's K is used" if what == "colour" else ""
            notes.append(f"{what}: {len(paths)} frames of {hw[1]}x{hw[0]} are resized to the "
                         f"depth size {frame_hw[1]}x{frame_hw[0]}{k_note}")
    return problems, notes
