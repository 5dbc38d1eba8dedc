"""README command (a): serve the bundled default checkpoint and run one held-out LIBERO episode through the client.

    python scripts/quickstart.py [--suite libero_object] [--task milk] [--episode 0] [--out quickstart]

`contextflow-serve` starts with no --ckpt (so it serves the bundled `checkpoints/default`), the scripted expert
records one demonstration of a task the checkpoint never trained on, `set_demo` sends it, and one trial of that
task runs in LIBERO's own scene with LIBERO's own success check. Prints the outcome; writes the video (demo left,
rollout right) and results.json under --out.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--task", default="milk", help="index, id or words of the task (default: a held-out one)")
    p.add_argument("--episode", type=int, default=0, help="which of the suite's initial states the trial starts from")
    p.add_argument("--out", type=Path, default=Path("quickstart"))
    args = p.parse_args()

    from contextflow.server.launch import start_server, stop_server
    from contextflow.server.loading import bundled_checkpoint
    from contextflow.sim_clients.evaluate import evaluate

    if bundled_checkpoint() is None:
        print("no bundled checkpoint (checkpoints/default): train one with bench/incontext/run.sh", file=sys.stderr)
        return 1
    proc, url = start_server(["--torch-threads", "1"])
    try:
        # The checkpoint saw 64x64 images rendered at 128 without the table's reflection: render the same way.
        res = evaluate(url, "libero", args.suite, [args.task], trials=1, seed=7, out=args.out,
                       video_dir=args.out / "videos", render_size=128, fast_render=True, first_trial=args.episode,
                       progress=False)
    finally:
        stop_server(proc)
    task = res["tasks"][0]
    trial = task["episodes"][0]
    videos = sorted((args.out / "videos").glob("*.mp4"))
    print(f"\ntask: {task['task']!r} (held out from training; demo: {task['demo']})")
    print(f"outcome: {'SUCCESS' if trial['success'] else 'failure'} after {trial['steps']} steps "
          f"({trial['seconds']:.0f} s)")
    print(f"video: {videos[-1] if videos else '(none)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
