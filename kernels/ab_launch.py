"""Interleaved A/B of the whole tracker: two trackers on one synthetic RGB-D camera (64 x 25 by
default), the same frames and seed, each frame tracked by one and then the other, so both see the
same machine (this shared box's speed drifts by more than most changes; runs made one after the
other do not compare). Prints the median time per multiframe of each and the ratio.

``--compare launch`` (default): prepared launches (taichand.launch) against Taichi's per-call
path, switched per call with TAICHAND_FAST_LAUNCH. The two must give identical poses (the same
kernel, the same arguments); the exit status is 1 when they do not.

``--compare forearm-cut``: the forearm cut per hypothesis (DepthSettings.forearm_cut, the
default) against no cut, on frames with a forearm in view (``--no-forearm`` drops it). The poses
differ; each side's mean error (fingertips + palm centre, mm) is printed beside its time.

    python -m kernels.ab_launch --tile 32 --frames 60
    python -m kernels.ab_launch --compare forearm-cut --tile 32 --frames 60 --image-size 640 480
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m kernels.ab_launch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--compare", choices=("launch", "forearm-cut"), default="launch",
                   help="what the two trackers differ in (default: launch)")
    p.add_argument("--tile", type=int, default=32)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--particles", type=int, default=64)
    p.add_argument("--generations", type=int, default=25)
    p.add_argument("--image-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    p.add_argument("--no-forearm", action="store_true", help="with --compare forearm-cut: no arm in the frames")
    p.add_argument("--json", metavar="FILE", help="also write the result here")
    p.add_argument("--arch", default="cpu")
    args = p.parse_args(argv)
    if args.frames < 1 or args.tile < 8 or min(args.image_size) < 16:
        print("error: --frames must be >= 1, --tile >= 8 and --image-size >= 16 px", file=sys.stderr)
        return 2

    import taichand

    taichand.init(args.arch)
    from tqdm import tqdm

    from kernels.bench import rgbd_frames
    from taichand.cues import DepthSettings
    from taichand.hand import HandModel
    from taichand.launch import fast_launch
    from taichand.metrics import summarize
    from taichand.synth import Forearm
    from taichand.tracker import Tracker, TrackerSettings

    model = HandModel()
    W, H = args.image_size
    arm = Forearm() if args.compare == "forearm-cut" and not args.no_forearm else None
    rig, seq, data = rgbd_frames(model, W, H, args.frames + 1, forearm=arm)
    base = dict(particles=args.particles, generations=args.generations, tile=args.tile)
    if args.compare == "launch":
        sides = {"prepared": (TrackerSettings(**base), True), "taichi": (TrackerSettings(**base), False)}
    else:
        sides = {cut: (TrackerSettings(**base, depth=DepthSettings(forearm_cut=cut)), True)
                 for cut in ("hypothesis", "off")}
    trackers = {m: Tracker(model, rig, s, init_pose=seq.poses[0]) for m, (s, _) in sides.items()}
    times = {m: [] for m in sides}
    poses = {m: [] for m in sides}
    for n in tqdm(range(args.frames + 1), desc="A/B", unit="frame"):
        for m, tr in trackers.items():
            with fast_launch(sides[m][1]):
                t = time.perf_counter()
                e = tr.track(images=data[n][0], depths=data[n][1])
            if n:  # frame 0 warms up (compiles or loads the kernels)
                times[m].append(time.perf_counter() - t)
                poses[m].append(e.pose)
    med = {m: statistics.median(t) for m, t in times.items()}
    truth = model.reference_points(np.asarray(seq.poses[1:args.frames + 1]))
    err = {m: summarize(model.reference_points(np.array(poses[m])), truth).mean_mm for m in sides}
    a, b = list(sides)
    same = np.array_equal(np.array(poses[a]), np.array(poses[b]))
    what = f"1 RGB-D view {W}x{H}{', forearm in view' if arm else ''}, {args.particles} x {args.generations}, " \
           f"tile {args.tile}, {args.frames} frames ({args.arch})"
    print(f"{what}: " + ", ".join(f"{m} {1e3 * med[m]:.1f} ms ({1 / med[m]:.2f} /s, error {err[m]:.2f} mm)" for m in sides)
          + f"; {a} {med[b] / med[a]:.2f}x as fast as {b}; identical poses: {same}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"compare": args.compare, "setting": what, "identical_poses": bool(same),
                       "sides": {m: {"ms_per_multiframe_median": 1e3 * med[m], "per_frame_ms": [1e3 * t for t in times[m]],
                                     "mean_error_mm": err[m]} for m in sides}}, f, indent=1)
    return 0 if same or args.compare != "launch" else 1


if __name__ == "__main__":
    sys.exit(main())
