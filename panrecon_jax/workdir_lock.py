"""One run per workdir: `<workdir>/.lock`, held with an exclusive flock (docs/workdir.md).

The run keeps the lock file open with `fcntl.flock(LOCK_EX)` and writes its pid and host into
it; a second run's non-blocking flock fails and it refuses, naming the holder's pid. The
kernel drops the flock when the holder exits however it dies (SIGKILL included), so a lock
file that nobody holds is stale by definition, whatever pid it names (no pid checks, no
races between two runs taking over one stale lock). The file is removed on a clean exit; a
run that took the lock re-checks that the path still is the file it locked (another run may
have removed it in between) and retries otherwise.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Callable

from panrecon_jax.errors import UserInputError

LOCK_NAME = ".lock"
RETRIES = 5  # the path was replaced between open and flock: try again


class WorkdirLocked(UserInputError):
    """Another live run holds the workdir."""


def _read_holder(fd: int) -> dict:
    """The lock file's {"pid", "host", "started"} ({} when empty or torn)."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        holder = json.loads(os.read(fd, 4096).decode() or "{}")
        return holder if isinstance(holder, dict) else {}
    except (OSError, ValueError):
        return {}


class WorkdirLock:
    """Context manager: hold <folder>/.lock for the duration of a run."""

    def __init__(self, folder: str | os.PathLike, *, log: Callable[[str], None] = print):
        self.path = Path(folder) / LOCK_NAME
        self.log = log
        self.fd: int | None = None
        self.me = {"pid": os.getpid(), "host": socket.gethostname(),
                   "started": time.strftime("%Y-%m-%dT%H:%M:%S")}

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(RETRIES):
            fd = os.open(self.path, os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise WorkdirLocked(
                    f"{self.path.parent}: another run (pid {holder.get('pid', '?')} on host "
                    f"{holder.get('host', '?')!r}, started {holder.get('started', '?')}) is "
                    f"using this workdir; wait for it to finish or use another --workdir "
                    f"(lock file {self.path})") from None
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # removed by its previous holder after we opened it
                os.close(fd)
                continue
            old = _read_holder(fd)
            if old:
                self.log(f"  warning: stale workdir lock {self.path} (pid {old.get('pid')} on "
                         f"{old.get('host')!r} no longer holds it); taking it over")
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, (json.dumps(self.me) + "\n").encode())
            self.fd = fd
            return
        raise WorkdirLocked(f"{self.path}: could not take the workdir lock (other runs keep "
                            f"replacing it)")

    def release(self) -> None:
        """Remove the lock file and drop the flock (the file first: no one can lock it then)."""
        if self.fd is None:
            return
        self.path.unlink(missing_ok=True)
        os.close(self.fd)
        self.fd = None

    def __enter__(self) -> "WorkdirLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
