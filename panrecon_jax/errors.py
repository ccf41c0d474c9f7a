"""The error a user can fix: bad input files, config values or a busy workdir (docs/stages.md).

`experiments/reconstruct.py` prints it as `error: ...` lines without a traceback.
"""

from __future__ import annotations

from typing import Iterable


class UserInputError(ValueError):
    """Every problem found in a run's inputs, one line each, naming the file or config key."""

    def __init__(self, problems: str | Iterable[str]):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("\n".join(self.problems))
