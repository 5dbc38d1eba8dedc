"""Dataset errors: the file at fault and what was wrong with it, in one line a user can act on."""

from __future__ import annotations

import os


class DatasetError(ValueError):
    """A dataset file is missing or malformed. `path` names the file; `problem` says what was expected."""

    def __init__(self, path: str | os.PathLike, problem: str) -> None:
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


def need_file(path: str | os.PathLike, what: str) -> None:
    """Raise DatasetError unless `path` is an existing file (`what` says what it should hold)."""
    if not os.path.isfile(path):
        raise DatasetError(path, f"missing ({what})")
