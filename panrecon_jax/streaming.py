"""Long scenes in bounded memory: lazy per-frame sequences and .npy files written a frame at a time.

Per-frame labels of a long scene (5,000 frames of 640 x 480 are 6 GB as uint16 maps) are
passed between stages as a `LazySequence`: a pass over the frames holds one frame at a time.
Stacks too large to hold (stage 2's frames, perception's features) are written by
`save_npy_frames` with plain file writes, not through a writable memory map, whose dirty
pages would count in the writer's resident memory until the file is closed; they are read
back memory-mapped (np.load(mmap_mode="r")), which reads only the pages indexed; a reader
that gathers scattered pixels (the host batcher) calls `release_pages` after each gather, as
the kernel maps up to 64 KB of cached file around every page touched (fault-around), so a few
random batches would otherwise leave the whole file resident.
"""

from __future__ import annotations

import collections
import mmap
import os
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Generic, TypeVar

import numpy as np

T = TypeVar("T")
U = TypeVar("U")


class LazySequence(Sequence, Generic[T]):
    """`length` items, item i = read(i); the last item read is kept, so reading the same
    index twice in a row (e.g. two views of one computation, `map`) computes it once."""

    def __init__(self, length: int, read: Callable[[int], T]):
        self._length = int(length)
        self._read = read
        self._last: tuple[int, T] | None = None

    def __len__(self) -> int:
        return self._length

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(self._length))]
        i = int(index)
        if i < 0:
            i += self._length
        if not 0 <= i < self._length:
            raise IndexError(f"index {index} out of range for {self._length} items")
        last = self._last  # one read of the shared slot: threads may read items at once
        if last is None or last[0] != i:
            last = (i, self._read(i))
            self._last = last
        return last[1]

    def map(self, fn: Callable[[T], U]) -> "LazySequence[U]":
        """The lazy sequence of fn(item)."""
        return LazySequence(self._length, lambda i: fn(self[i]))


MAX_THREADS = 4  # threaded_map's default cap: each thread holds a frame's temporaries
# (a mesh raster's are ~300 MB), and the GIL-bound parts of NumPy gain little past a few


def usable_cores() -> int:
    """The cores this process may run on (its affinity mask: a Slurm or container limit)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def thread_count() -> int:
    """threaded_map's default number of threads: the usable cores, at most MAX_THREADS."""
    return min(usable_cores(), MAX_THREADS)


def threaded_map(fn: Callable[[int], T], n: int, *, workers: int | None = None) -> Iterator[T]:
    """fn(0), ..., fn(n - 1) in order, computed by `workers` threads (default: the usable
    cores, at most MAX_THREADS), at most two items a thread ahead of the reader, so memory
    stays that of a few items. Much of NumPy's array work releases the GIL, so independent
    frames' NumPy work runs on several cores at once. An item's exception is raised when
    the reader reaches it; a reader that stops early cancels the items not yet started."""
    workers = max(1, min(int(n), workers or thread_count()))
    if workers == 1:
        yield from (fn(i) for i in range(n))
        return
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        ahead: collections.deque = collections.deque()
        for i in range(n):
            ahead.append(pool.submit(fn, i))
            if len(ahead) > 2 * workers:
                yield ahead.popleft().result()
        while ahead:
            yield ahead.popleft().result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def checked_frames(n: int, read: Callable[[int], np.ndarray], dtype, what: str, *,
                   threads: bool = False) -> Iterator[np.ndarray]:
    """read(0), ..., read(n - 1) as `dtype`, one at a time, each checked to have frame 0's
    shape; `what` names the source in the errors. threads: read by `threaded_map` (read must
    be thread-safe NumPy work)."""
    if n < 1:
        raise ValueError(f"{what}: no frames")
    items = threaded_map(read, n, workers=None if threads else 1)
    try:
        first = None
        for k, item in enumerate(items):
            frame = np.asarray(item, dtype)
            if first is None:
                first = frame
            elif frame.shape != first.shape:
                raise ValueError(f"{what}: frame {k} has shape {frame.shape}, frame 0 "
                                 f"{first.shape}")
            yield frame
    finally:
        items.close()  # a bad frame or an early stop: the frames read ahead are dropped


def save_npy_frames(path: str | os.PathLike, n: int, read: Callable[[int], np.ndarray],
                    dtype, *, threads: bool = False) -> tuple[int, ...]:
    """Write read(0..n-1) (equal shapes) as one .npy array [n, ...] of `dtype`, a frame at a
    time and atomically (workdir.atomic_path); returns its shape. threads: checked_frames'."""
    from panrecon_jax.workdir import atomic_path

    dtype = np.dtype(dtype)
    frames = checked_frames(n, read, dtype, str(path), threads=threads)
    first = next(frames)
    shape = (int(n), *first.shape)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.lib.format.write_array_header_1_0(f, {"descr": np.lib.format.dtype_to_descr(dtype),
                                                     "fortran_order": False, "shape": shape})
            f.write(np.ascontiguousarray(first).tobytes())
            for frame in frames:
                f.write(np.ascontiguousarray(frame).tobytes())
    return shape


def release_pages(array: np.ndarray) -> None:
    """Unmap the resident pages of a memory-mapped array (np.memmap or a view of one) from
    this process (MADV_DONTNEED: the file and the page cache are untouched, the next read
    faults them back in); a no-op for in-memory arrays."""
    mapped = getattr(array, "_mmap", None)
    if isinstance(mapped, mmap.mmap) and not mapped.closed:
        mapped.madvise(mmap.MADV_DONTNEED)


def frames_bincount(array: np.ndarray, minlength: int, block: int = 64) -> np.ndarray:
    """int64 [>= minlength] counts of each value of a non-negative integer frame stack
    [N, ...], `block` frames at a time with pages dropped after each (like frames_max)."""
    out = np.zeros(int(minlength), np.int64)
    for start in range(0, array.shape[0], block):
        c = np.bincount(np.asarray(array[start:start + block]).reshape(-1), minlength=out.size)
        out = c + np.pad(out, (0, c.size - out.size))
        release_pages(array)
    return out


def frames_max(array: np.ndarray, block: int = 64) -> int:
    """The largest value of a frame stack [N, ...] (0 if empty), `block` frames at a time
    with a memory-mapped stack's pages dropped after each block (release_pages), so
    checking a long scene's labels does not map all of them into memory."""
    top = 0
    for start in range(0, array.shape[0], block):
        top = max(top, int(np.max(array[start:start + block], initial=0)))
        release_pages(array)
    return top
