"""Task split: which tasks train (seen) and which are held out (unseen), by task language.

Presets: `paper` holds out the paper's two tasks per LIBERO suite (Supp. table of unseen tasks); `none` trains on
everything. A file works too: JSON `{"unseen": [task, ...]}` (or `{"seen": [...]}`: every other task is unseen),
or plain text with one unseen task per line. Tasks match by `contextflow.datasets.task_key` (case, underscores,
runs of spaces and a trailing period do not matter), the key demos and `--tasks` match by too. An entry of a file
that names no task of the dataset is an error (`TaskSplit.check`); the `paper` preset spans four suites, so a dataset
of one suite leaves some of its entries unmatched. The split is written beside the checkpoint as split.json.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

from ..datasets import DatasetError, task_key

PAPER_UNSEEN = (
    # libero_spatial
    "pick up the black bowl on the cookie box and place it on the plate",
    "pick up the black bowl next to the plate and place it on the plate",
    # libero_object
    "pick up the milk and place it in the basket",
    "pick up the tomato sauce and place it in the basket",
    # libero_goal
    "put the bowl on the plate",
    "put the bowl on the stove",
    # libero_10
    "put the white mug on the plate and put the chocolate pudding to the right of the plate",
    "put both the alphabet soup and the tomato sauce in the basket",
)

SPLIT_FILE = "split.json"


@dataclass(frozen=True)
class TaskSplit:
    name: str  # "paper", "none" or the file it came from
    unseen: frozenset[str] = frozenset()  # task keys held out
    seen_only: frozenset[str] | None = None  # when given: the only seen tasks
    strict: bool = True  # every entry must name a task of the dataset (not so the paper preset's)

    def is_seen(self, task: str) -> bool:
        t = task_key(task)
        if self.seen_only is not None:
            return t in self.seen_only
        return t not in self.unseen

    def unmatched(self, tasks: list[str]) -> list[str]:
        """The entries (as task keys) that name none of `tasks`."""
        keys = {task_key(t) for t in tasks}
        return sorted((self.unseen | (self.seen_only or frozenset())) - keys)

    def check(self, tasks: list[str]) -> None:
        """Raise DatasetError naming the entries that match no task of `tasks` (a typo would silently hold out
        nothing). The paper preset is not checked."""
        missing = self.unmatched(tasks) if self.strict else []
        if missing:
            shown = "; ".join(sorted(tasks)[:10]) + ("; ..." if len(tasks) > 10 else "")
            raise DatasetError(self.name, f"split: {', '.join(map(repr, missing))} match no task of the dataset "
                               f"(case, underscores and a trailing period do not matter); its tasks: {shown}")

    def describe(self, tasks: list[str]) -> dict:
        """What split.json records: the rule, and the dataset's tasks on each side. Checks the split first."""
        self.check(tasks)
        return {
            "split": self.name,
            "unseen_rule": sorted(self.unseen),
            "seen_rule": None if self.seen_only is None else sorted(self.seen_only),
            "seen_tasks": [t for t in tasks if self.is_seen(t)],
            "unseen_tasks": [t for t in tasks if not self.is_seen(t)],
        }


def load_split(spec: str) -> TaskSplit:
    """`paper`, `none`, or a JSON / text file."""
    if spec == "paper":
        return TaskSplit("paper", frozenset(map(task_key, PAPER_UNSEEN)), strict=False)
    if spec == "none":
        return TaskSplit("none")
    if not os.path.isfile(spec):
        raise DatasetError(spec, "split: neither a preset (paper, none) nor a file")
    try:
        with open(spec, encoding="utf-8") as f:
            text = f.read()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(spec, f"split file not readable ({exc})") from exc
    if spec.endswith(".json") or text.lstrip().startswith("{"):
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise DatasetError(spec, f"split file: not valid JSON ({exc})") from exc
        if not isinstance(d, dict):
            raise DatasetError(spec, "split file: expected a JSON object with 'unseen' or 'seen' (lists of tasks)")
        # a split.json written by training reads back as the same split
        unseen = d.get("unseen", d.get("unseen_rule", d.get("unseen_tasks")))
        seen = d.get("seen", d.get("seen_rule"))
        for name, value in (("unseen", unseen), ("seen", seen)):
            if value is not None and not (isinstance(value, list) and all(isinstance(t, str) for t in value)):
                raise DatasetError(spec, f"split file: {name!r} must be a list of task strings")
        if unseen is None and seen is None:
            raise DatasetError(spec, "split file: expected 'unseen' or 'seen' (lists of tasks)")
        name = str(d.get("split", spec))  # "paper": the preset, read back from a training run's split.json
        return TaskSplit(name, frozenset(map(task_key, unseen or [])),
                         None if seen is None else frozenset(map(task_key, seen)), strict=name != "paper")
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    return TaskSplit(spec, frozenset(map(task_key, lines)))
