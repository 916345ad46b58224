"""A/B of the whole tracker with prepared launches (taichand.launch) against Taichi's per-call path.

Two trackers on one synthetic RGB-D camera (64 x 25 by default), the same frames and seed, each
frame tracked by one and then the other, so both see the same machine; the launch path is
switched per call with TAICHAND_FAST_LAUNCH. Prints the median time per multiframe of each, the
ratio, and whether the two gave identical poses (they must: the same kernel, the same arguments).

    python -m kernels.ab_launch --tile 32 --frames 60
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m kernels.ab_launch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tile", type=int, default=32)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--particles", type=int, default=64)
    p.add_argument("--generations", type=int, default=25)
    p.add_argument("--arch", default="cpu")
    args = p.parse_args(argv)
    if args.frames < 1 or args.tile < 8:
        print("error: --frames must be >= 1 and --tile >= 8", file=sys.stderr)
        return 2

    import taichand

    taichand.init(args.arch)
    from tqdm import tqdm

    from kernels.bench import rgbd_frames
    from taichand.hand import HandModel
    from taichand.launch import fast_launch
    from taichand.tracker import Tracker, TrackerSettings

    model = HandModel()
    rig, seq, data = rgbd_frames(model, 320, 240, args.frames + 1)
    settings = TrackerSettings(particles=args.particles, generations=args.generations, tile=args.tile)
    modes = {"prepared": True, "taichi": False}
    trackers = {m: Tracker(model, rig, settings, init_pose=seq.poses[0]) for m in modes}
    times = {m: [] for m in modes}
    poses = {m: [] for m in modes}
    for n in tqdm(range(args.frames + 1), desc="A/B", unit="frame"):
        for m, tr in trackers.items():
            with fast_launch(modes[m]):
                t = time.perf_counter()
                e = tr.track(images=data[n][0], depths=data[n][1])
                if n:  # frame 0 warms up (compiles or loads the kernels)
                    times[m].append(time.perf_counter() - t)
                    poses[m].append(e.pose)
    med = {m: statistics.median(t) for m, t in times.items()}
    same = np.array_equal(np.array(poses["prepared"]), np.array(poses["taichi"]))
    print(f"1 RGB-D view, {args.particles} x {args.generations}, tile {args.tile}, {args.frames} frames ({args.arch}): "
          f"prepared {1e3 * med['prepared']:.1f} ms ({1 / med['prepared']:.2f} /s), Taichi's path "
          f"{1e3 * med['taichi']:.1f} ms ({1 / med['taichi']:.2f} /s), {med['taichi'] / med['prepared']:.2f}x; "
          f"identical poses: {same}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
