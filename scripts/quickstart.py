"""README command (a): serve the bundled default checkpoint and run one held-out LIBERO episode through the client,
with the task's object moved from where the demo had it.

    python scripts/quickstart.py [--suite libero_object] [--task milk] [--episode 0] [--move-cm 10] [--out quickstart]

`contextflow-serve` starts with no --ckpt (so it serves the bundled `checkpoints/default`), the scripted expert
records one demonstration of a task the checkpoint never trained on (with the camera's calibration), `set_demo`
sends it, and one trial of that task runs in LIBERO's own scene with LIBERO's own success check, the object moved
--move-cm in a seeded direction first (0: where the layout puts it). The server localizes the object in the
trial's first image and moves the demo's path there (docs/PROTOCOL.md §5.1.2). Prints the move, what the server
found and the outcome; writes the video (demo left, trial right, every control step at 256 px) and results.json
under --out.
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
    p.add_argument("--move-cm", type=float, default=10.0, help="move the task's object this far first (0: don't)")
    p.add_argument("--out", type=Path, default=Path("quickstart"))
    args = p.parse_args()

    from contextflow.server.launch import start_server, stop_server
    from contextflow.server.loading import bundled_checkpoint
    from contextflow.sim_clients.displace import Move
    from contextflow.sim_clients.evaluate import EvalConfig, evaluate

    if bundled_checkpoint() is None:
        print("no bundled checkpoint (checkpoints/default): train one with bench/incontext/run.sh", file=sys.stderr)
        return 1
    proc, url = start_server(["--torch-threads", "1"])
    try:
        # The checkpoint saw 64x64 images rendered at 128 without the table's reflection: render the same way.
        move = Move(target_cm=(args.move_cm, args.move_cm), seed=7) if args.move_cm > 0 else None
        res = evaluate(EvalConfig(url, "libero", args.suite, [args.task], trials=1, seed=7, out=args.out,
                                  video_dir=args.out / "videos", render_size=128, fast_render=True,
                                  first_trial=args.episode, progress=False, move=move))
    finally:
        stop_server(proc)
    task = res["tasks"][0]
    if not task["episodes"]:
        print(f"init state {args.episode} leaves no room to move the object {args.move_cm:g} cm: try another "
              "--episode", file=sys.stderr)
        return 1
    trial = task["episodes"][0]
    videos = sorted((args.out / "videos").glob("*.mp4"))
    print(f"\ntask: {task['task']!r} (held out from training; demo: {task['demo']})")
    if "moved" in trial:
        print(f"moved: the object {trial['moved']['target']['shift_cm']} cm (x, y) from where the layout put it")
    if "retarget" in trial:
        print(f"the server found it moved {[round(100 * v, 1) for v in trial['retarget']['object_m'][:2]]} cm "
              "since the demo (x, y)")
    print(f"outcome: {'SUCCESS' if trial['success'] else 'failure'} after {trial['steps']} steps "
          f"({trial['seconds']:.0f} s)")
    print(f"video: {videos[-1] if videos else '(none)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
