"""Atomic file writes and readers for the run's workdir (docs/workdir.md).

Everything is written to a temporary name beside the target and renamed into place, so a
run killed mid-write never leaves a half-written file that a resume would trust.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import signal
import tempfile
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np


# errors of the disk or the workdir's permissions, not of the data: said as such
_DISK_ERRORS = {errno.ENOSPC, errno.EDQUOT, errno.EACCES, errno.EPERM, errno.EROFS}
# testing hooks of experiments/fault_campaign.py (unset in normal runs): log every atomic
# write's path to a file; SIGKILL this process in its n-th atomic write (torn temporary file)
WRITE_LOG_ENV, KILL_WRITE_ENV = "PANRECON_FAULT_WRITE_LOG", "PANRECON_FAULT_KILL_WRITE"
_writes = 0


class WorkdirWriteError(OSError):
    """The disk is full or the workdir not writable; the message names the file."""


@contextlib.contextmanager
def disk_errors_named(path: str | os.PathLike) -> Iterator[None]:
    """Re-raise a full disk / permission OSError as WorkdirWriteError naming `path`."""
    try:
        yield
    except OSError as e:
        if e.errno not in _DISK_ERRORS or isinstance(e, WorkdirWriteError):
            raise
        raise WorkdirWriteError(e.errno, f"{path}: cannot write ({os.strerror(e.errno)}); "
                                "free disk space or make the workdir writable and run the "
                                "same command again (files already written are intact)") from e


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


FILE_MODE = 0o666 & ~_umask()  # what open() would give a new file (mkstemp gives 0600)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto `path` on success."""
    path = Path(path)
    with disk_errors_named(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix or ".tmp",
                                   dir=path.parent)
        os.close(fd)
        tmp = Path(tmp)
        try:
            yield tmp
            _fault_hooks(path, tmp)
            os.chmod(tmp, FILE_MODE)  # mkstemp makes 0600: outputs are for the group too
            os.replace(tmp, path)
        finally:
            if tmp.exists():
                tmp.unlink()


def _fault_hooks(path: Path, tmp: Path) -> None:
    """Testing hooks (WRITE_LOG_ENV, KILL_WRITE_ENV): cost nothing when the variables are unset."""
    global _writes
    _writes += 1
    log = os.environ.get(WRITE_LOG_ENV)
    if log:
        with open(log, "a") as f:
            f.write(f"{path}\n")
    if os.environ.get(KILL_WRITE_ENV) == str(_writes):
        with open(tmp, "r+b") as f:  # a torn temporary file, as a kill mid-write leaves
            f.truncate(tmp.stat().st_size // 2)
        os.kill(os.getpid(), signal.SIGKILL)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes (stage markers and checkpoints record their outputs')."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def copy_file(src: str | os.PathLike, dst: str | os.PathLike) -> None:
    """Copy src's bytes to dst atomically (a kill leaves dst as it was, or absent)."""
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def write_json(path: str | os.PathLike, obj: Any) -> None:
    write_bytes(path, (json.dumps(obj, indent=2, default=_jsonable) + "\n").encode())


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None


def append_jsonl(path: str | os.PathLike, record: dict) -> None:
    """Append one JSON line (a torn last line is skipped by `read_jsonl`)."""
    path = Path(path)
    with disk_errors_named(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as f:
            f.write(json.dumps(record, default=_jsonable) + "\n")


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    out = []
    path = Path(path)
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """uint8 RGB [H, W, 3] or grey [H, W], or uint16 labels [H, W]; RGB is stored as RGB."""
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"{path}: PNG needs uint8 or uint16, got {image.dtype}")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise ValueError(f"{path}: could not encode PNG of shape {image.shape}")
    write_bytes(path, buf.tobytes())


def read_image(path: str | os.PathLike, *, unchanged: bool = False) -> np.ndarray:
    """Read an image (RGB for colour files; raw depth/labels with unchanged=True)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image file not found")
    flag = cv2.IMREAD_UNCHANGED if unchanged else cv2.IMREAD_COLOR
    image = cv2.imread(str(path), flag)
    if image is None:
        raise ValueError(f"{path}: unreadable or corrupt image")
    if image.ndim == 3 and not unchanged:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image


def save_npz(path: str | os.PathLike, **arrays: np.ndarray) -> None:
    with atomic_path(Path(path).with_suffix(".npz")) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)


def load_npz(path: str | os.PathLike) -> dict[str, np.ndarray]:
    path = Path(path).with_suffix(".npz")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
