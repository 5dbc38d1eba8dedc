"""README command (c): serve the bundled ALOHA checkpoint and run one held-out ALOHA configuration end to end.

    python scripts/aloha_quickstart.py [--config pick_place/banana/left] [--layout 0] [--out aloha_quickstart]

`contextflow-serve --ckpt checkpoints/aloha` starts; the scripted expert records one demonstration of a
configuration the checkpoint never trained on (sim_clients/aloha_splits.json "unseen"), with the top camera's
calibration, on a layout of its own; `set_demo` sends it, and one trial runs on another seeded layout of gym-aloha's
bimanual scene, where the object and the basket stand elsewhere. The server finds how far they moved in the trial's
first top image and moves the demo's arm path there (retarget/joints.py). Prints what the server found and the
outcome; writes the video (the demo left, the trial right, three cameras at 256 px, 50 Hz), a contact sheet and
results.json under --out.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", type=Path, default=ROOT / "checkpoints" / "aloha")
    p.add_argument("--config", default="pick_place/banana/left", help="a configuration (default: a held-out one)")
    p.add_argument("--layout", type=int, default=0, help="the trial's seeded layout")
    p.add_argument("--out", type=Path, default=Path("aloha_quickstart"))
    args = p.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")

    from contextflow.server.launch import start_server, stop_server
    from contextflow.sim_clients.evaluate import EvalConfig, evaluate

    if not (args.ckpt / "model.safetensors").is_file():
        print(f"no checkpoint in {args.ckpt}: make checkpoint RECIPE=aloha builds runs/recipes/aloha", file=sys.stderr)
        return 1
    proc, url = start_server(["--ckpt", str(args.ckpt), "--torch-threads", "1"])
    try:
        res = evaluate(EvalConfig(url, "aloha", None, [args.config], trials=1, seed=7, out=args.out, replan=25,
                                  video_dir=args.out / "videos", first_trial=args.layout, progress=False))
    finally:
        stop_server(proc)
    task = res["tasks"][0]
    trial = task["episodes"][0]
    print(f"\nconfiguration: {task['id']}: {task['task']!r} (held out from training; demo: {task['demo']})")
    if "retarget" in trial:
        found = trial["retarget"]
        print(f"the server found the object moved {[round(100 * v, 1) for v in found['object_m'][:2]]} cm and the "
              f"basket {[round(100 * v, 1) for v in found['destination_m'][:2]]} cm since the demo (x, y): "
              f"{found['status']}")
    print(f"outcome: {'SUCCESS' if trial['success'] else 'failure'} in {trial['steps']} steps")
    for path in sorted((args.out / "videos").iterdir()):
        print(f"wrote {path}")
    return 0 if trial["success"] else 3


if __name__ == "__main__":
    sys.exit(main())
