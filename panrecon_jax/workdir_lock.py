"""One run per workdir: `<workdir>/.lock` holds the writer's pid and host (docs/workdir.md).

A second run on the same workdir refuses with the holder's pid. The lock is removed when the
run exits (also on an exception); a run killed with SIGKILL leaves it behind, and the next run
on the same host sees that its pid is gone, says so and takes the lock over. A lock from
another host cannot be checked and is never taken over.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from typing import Callable

from panrecon_jax.errors import UserInputError

LOCK_NAME = ".lock"


class WorkdirLocked(UserInputError):
    """Another live run holds the workdir."""


def _pid_alive(pid: int) -> bool:
    """True if a process with this pid exists on this host (signal 0 only checks)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    return True


def _read_holder(path: Path) -> dict | None:
    """The lock's {"pid", "host", "started"}, None when gone or torn (killed while writing)."""
    try:
        holder = json.loads(path.read_text())
        return holder if isinstance(holder, dict) and isinstance(holder.get("pid"), int) else None
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}


class WorkdirLock:
    """Context manager: hold <folder>/.lock for the duration of a run."""

    def __init__(self, folder: str | os.PathLike, *, log: Callable[[str], None] = print):
        self.path = Path(folder) / LOCK_NAME
        self.log = log
        self.me = {"pid": os.getpid(), "host": socket.gethostname(),
                   "started": time.strftime("%Y-%m-%dT%H:%M:%S")}

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(3):  # a stale lock is removed, then the exclusive create is retried
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                self._take_over_if_stale(_read_holder(self.path))
                continue
            with os.fdopen(fd, "w") as f:
                f.write(json.dumps(self.me) + "\n")
            return
        raise WorkdirLocked(f"{self.path}: could not take the workdir lock (other runs keep "
                            f"taking it)")

    def _take_over_if_stale(self, holder: dict | None) -> None:
        """Refuse when a live run holds the lock; remove it when its process is gone."""
        if holder is None:  # vanished between our create and read: just retry
            return
        pid, host = holder.get("pid"), holder.get("host")
        if holder and host != self.me["host"]:
            raise WorkdirLocked(f"{self.path.parent}: in use by pid {pid} on host {host!r} "
                                f"(since {holder.get('started')}); this host cannot check "
                                f"whether it still runs: wait, or delete {self.path} if it "
                                f"does not")
        if holder and _pid_alive(int(pid)):
            raise WorkdirLocked(f"{self.path.parent}: another run (pid {pid}, started "
                                f"{holder.get('started')}) is using this workdir; wait for it "
                                f"to finish or use another --workdir (lock file {self.path})")
        what = f"pid {pid} is not running" if holder else "the lock file is unreadable"
        self.log(f"  warning: stale workdir lock {self.path} ({what}); taking it over")
        self.path.unlink(missing_ok=True)

    def release(self) -> None:
        """Remove the lock if it is still ours."""
        holder = _read_holder(self.path)
        if holder and holder.get("pid") == self.me["pid"] and holder.get("host") == self.me["host"]:
            self.path.unlink(missing_ok=True)

    def __enter__(self) -> "WorkdirLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
