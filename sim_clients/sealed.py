"""The sealed held-out split (sealed_split.json): the trials and seeds standing figures are measured on, which no
lever may be chosen on. A command that runs trials asks `check` first: trials that touch the sealed split are
refused unless the command declares itself a standing measurement (`--sealed`), which is logged, and the record it
writes says which split its figure came from (`split_record`)."""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from functools import cache
from pathlib import Path

SPLIT_FILE = Path(__file__).resolve().parent / "sealed_split.json"
log = logging.getLogger("contextflow.sealed")


@dataclass(frozen=True)
class Sealed:
    sim: str
    first: int
    stop: int  # exclusive
    seed: int
    purpose: str

    def touches(self, sim: str, first: int, trials: int, seed: int) -> bool:
        return sim == self.sim and seed == self.seed and first < self.stop and self.first < first + trials

    def __str__(self) -> str:
        return f"{self.sim} trials {self.first}-{self.stop - 1} at seed {self.seed}, for {self.purpose}"


@cache
def sealed_splits(path: Path = SPLIT_FILE) -> tuple[Sealed, ...]:
    entries = json.loads(path.read_text())["sealed"]
    return tuple(Sealed(e["sim"], int(e["trials"][0]), int(e["trials"][1]), int(e["seed"]), e["for"])
                 for e in entries)


def check(command: str, sim: str, first: int, trials: int, seed: int, sealed: bool = False) -> str:
    """"sealed" or "open": which split trials first..first+trials-1 at `seed` fall in. Sealed trials without
    `sealed` (a standing measurement, declared) are refused: ValueError naming the split and the flag."""
    hit = [s for s in sealed_splits() if s.touches(sim, first, trials, seed)]
    if hit and not sealed:
        which = f"trial {first}" if trials == 1 else f"trials {first}-{first + trials - 1}"
        verb = "touches" if trials == 1 else "touch"
        raise ValueError(f"{which} at seed {seed} {verb} the sealed held-out split (sim_clients/{SPLIT_FILE.name}: "
                         f"{hit[0]}): standing figures only, nothing is chosen on them; pass --sealed to measure one "
                         "(logged), or tune on other trials or seeds")
    if hit:
        log.warning("%s: measuring on the sealed held-out split (%s): a standing figure; choose nothing on it",
                    command, hit[0])
        return "sealed"
    return "open"


def split_record(split: str) -> dict[str, str]:
    """What a results file says of its trials' split."""
    return {"name": split, "file": f"sim_clients/{SPLIT_FILE.name}"}


def add_sealed_arg(parser) -> None:  # noqa: ANN001 - an argparse parser
    parser.add_argument("--sealed", action="store_true", help="a standing measurement: the trials may touch the "
                        "sealed held-out split (sim_clients/sealed_split.json), refused without it; logged, and the "
                        "record says so")


def sealed_or_exit(command: str, first: int, trials: int, seed: int, sealed: bool, sim: str = "libero") -> str:
    """`check` for a command line: a refusal exits with its message (status 2)."""
    try:
        return check(command, sim, first, trials, seed, sealed)
    except ValueError as exc:
        raise SystemExit(f"{command}: {exc}") from None
