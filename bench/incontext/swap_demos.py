"""Demos for the swapped-demo ablation (issue 23, part 6): each held-out task gets the other held-out task of its
suite's demo (frames, states, actions) under its own prompt, so that `contextflow-eval --demo-from OUT/SUITE` runs
the right task string with the wrong demonstration. Success that stays up says the policy goes by the prompt and the
scene; success that falls says it goes by the demo.

    python -m bench.incontext.swap_demos --demos runs/s17d/demos --out runs/s18d/demos_swapped

The pairs are the paper's four held-out tasks: milk <-> tomato sauce (LIBERO-Object), the bowl next to the plate
<-> the bowl on the cookie box (LIBERO-Spatial). Demos are bench/incontext/run.sh's `demos` folders (Episode .npz).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from contextflow.datasets import task_key
from contextflow.sim_clients.evaluate import load_demos

PAIRS = {"libero_object": ("pick up the milk and place it in the basket",
                           "pick up the tomato sauce and place it in the basket"),
         "libero_spatial": ("pick up the black bowl next to the plate and place it on the plate",
                            "pick up the black bowl on the cookie box and place it on the plate")}


def swap_suite(src: Path, dst: Path, pair: tuple[str, str]) -> list[str]:
    """Write pair[0]'s prompt over pair[1]'s demo and the other way round into dst; -> the files written."""
    demos = load_demos(src)
    missing = [p for p in pair if task_key(p) not in demos]
    if missing:
        raise SystemExit(f"{src}: no demo for {missing} (has {sorted(demos)})")
    dst.mkdir(parents=True, exist_ok=True)
    written = []
    for task, other in (pair, pair[::-1]):
        demo = replace(demos[task_key(other)][0], prompt=task, _hash=None)
        path = dst / f"{task_key(task).replace(' ', '_')}_swapped.npz"
        demo.save(path)
        written.append(f"{path}: the demo of {other!r}")
    return written


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demos", type=Path, required=True, help="run.sh's demos folder (one subfolder per suite)")
    ap.add_argument("--out", type=Path, required=True, help="where the swapped demos go (one subfolder per suite)")
    args = ap.parse_args()
    for suite, pair in PAIRS.items():
        for line in swap_suite(args.demos / suite, args.out / suite, pair):
            print(line)


if __name__ == "__main__":
    main()
