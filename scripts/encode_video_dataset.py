"""Re-encode a PNG LeRobot dataset written by contextflow-collect as video (H.264 4:4:4), ~20x smaller: small
enough to commit, so a later session trains without collecting again.

    python scripts/encode_video_dataset.py runs/incontext/data/libero_object data/libero_object
"""

from __future__ import annotations

import argparse
import sys

from contextflow.datasets import reencode_as_video


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("src", help="a PNG dataset folder (contextflow-collect --out)")
    p.add_argument("dst", help="the video dataset folder to write")
    p.add_argument("--overwrite", action="store_true")
    args = p.parse_args()
    info = reencode_as_video(args.src, args.dst, overwrite=args.overwrite)
    print(f"{args.dst}: {info['total_episodes']} episodes, {info['total_frames']} frames as video")
    return 0


if __name__ == "__main__":
    sys.exit(main())
