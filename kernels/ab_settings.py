"""Tracking accuracy of two TrackerSettings on one dataset, side by side in one process: the same
frames, the same tracker seeds, the default settings ("a") against the defaults with ``--set``
applied ("b", or ``--a`` changed too). Per tracker seed it prints the first multiframe's error,
the mean over the first ten and over the run (fingertips + palm centre, mm, against the
dataset's ground truth) and how many frames were lost or re-initialized; ``--json`` writes the
per-frame errors. Both runs of a seed see the same per-frame random streams (they are seeded by
seed, frame and stage), so a difference between them starts from a difference in what they did.

``--start-shift MM`` runs a third, "a" from the true first pose moved MM along world x: how far
a hair's change of start moves the means (the runs part after their first frames, and that
spread is the yardstick a difference between "a" and "b" has to beat).

    python -m kernels.ab_settings D --set init_judge_passes=1 --init auto --seeds 0 1 2
    python -m kernels.ab_settings D --set finger_prior=0.1 --frames 120 --json out.json
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np


def track(model, source, n_frames: int, settings, init_pose, truth: dict) -> dict:
    """Per-frame mean point error (mm) and status counts of one run over the first n_frames."""
    from taichand.metrics import frame_point_errors
    from taichand.tracker import LOST, REINITIALIZED, Tracker

    tracker = Tracker(model, source.rig, settings, init_pose=init_pose)
    errors, lost, reinit = [], 0, 0
    for n in range(n_frames):
        f = source.frame(n)
        est = tracker.track(images=f.images, masks=f.masks, edges=f.edges, depths=f.depths)
        errors.append(float(frame_point_errors(model, est, truth, n)[1].mean()))
        lost += est.status == LOST
        reinit += est.status == REINITIALIZED
    e = np.array(errors)
    return {"frame0_mm": float(e[0]), "first10_mm": float(e[:10].mean()), "mean_mm": float(e.mean()),
            "lost": int(lost), "reinitialized": int(reinit), "per_frame_mm": e.round(3).tolist()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m kernels.ab_settings", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dataset", help="a dataset folder with groundtruth.json (apps.synth writes one)")
    p.add_argument("--set", dest="b", action="append", default=[], metavar="NAME=VALUE",
                   help="side b: a numeric TrackerSettings field, or objective.NAME / depth.NAME (repeatable)")
    p.add_argument("--a", dest="a", action="append", default=[], metavar="NAME=VALUE",
                   help="side a: the same, applied to the defaults (default: none)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="tracker seeds (default 0)")
    p.add_argument("--frames", type=int, default=60, help="multiframes from the start (default 60)")
    p.add_argument("--init", choices=("auto", "true"), default="auto",
                   help="first pose: found automatically (default) or the ground truth's")
    p.add_argument("--particles", type=int, default=64)
    p.add_argument("--generations", type=int, default=25)
    p.add_argument("--tile", type=int, default=None, help="tile edge (default: the tracker's)")
    p.add_argument("--start-shift", type=float, default=None, metavar="MM",
                   help="also run side a from the true first pose moved MM along world x")
    p.add_argument("--arch", default="cpu")
    p.add_argument("--json", type=Path, help="also write every run's figures here")
    args = p.parse_args(argv)

    from apps.experiments import apply_overrides, parse_overrides
    from taichand.io import Dataset, DatasetError

    try:
        over = {"a": parse_overrides(args.a), "b": parse_overrides(args.b)}
        ds = Dataset(args.dataset)
    except (ValueError, DatasetError) as e:
        p.exit(2, f"{p.prog}: {e}\n")
    truth = ds.groundtruth
    if truth is None or "poses" not in truth:
        p.exit(2, f"{p.prog}: {args.dataset} has no ground-truth poses (groundtruth.json)\n")
    if min(args.frames, args.particles, args.generations, 1 if args.tile is None else args.tile) < 1 or args.frames > len(ds):
        p.exit(2, f"{p.prog}: --frames must be in 1..{len(ds)}, --particles, --generations and --tile >= 1\n")

    import taichand
    from taichand.hand import HandModel
    from taichand.tracker import TrackerSettings

    taichand.init(args.arch)
    hand = Path(args.dataset) / "hand_true.json"
    model = HandModel()  # the average hand, uncalibrated (apps.track --calibrate 0)
    base = TrackerSettings(particles=args.particles, generations=args.generations,
                           tile=args.tile if args.tile is not None else TrackerSettings.tile)
    try:
        sides = {k: apply_overrides(base, v) for k, v in over.items()}
    except ValueError as e:
        p.exit(2, f"{p.prog}: {e}\n")
    start = None if args.init == "auto" else np.asarray(truth["poses"][0], np.float64)
    print(f"{args.dataset}: {args.frames} frames, {args.particles} x {args.generations}, start {args.init}; "
          f"a: {args.a or 'defaults'}, b: {args.b or 'defaults'}"
          + (" (the dataset's hand is not the default; errors against its own points)" if hand.is_file() else ""),
          flush=True)
    records = []
    for seed in args.seeds:
        runs = {k: (replace(s, seed=seed), start) for k, s in sides.items()}
        if args.start_shift is not None:
            shifted = np.asarray(truth["poses"][0], np.float64).copy()
            shifted[0] += args.start_shift
            runs[f"a, true start {args.start_shift:+g} mm"] = (replace(sides["a"], seed=seed), shifted)
        line = []
        for label, (settings, init) in runs.items():
            r = track(model, ds, args.frames, settings, init, truth)
            records.append({"seed": seed, "side": label, **r})
            line.append(f"{label}: first {r['frame0_mm']:.2f}, first 10 {r['first10_mm']:.2f}, mean {r['mean_mm']:.2f}"
                        f" (lost {r['lost']}, re-init {r['reinitialized']})")
        print(f"  seed {seed}: " + " | ".join(line), flush=True)
    for label in dict.fromkeys(r["side"] for r in records):
        m = [r["mean_mm"] for r in records if r["side"] == label]
        print(f"  {label}: mean over seeds {np.mean(m):.2f} mm")
    if args.json:
        from kernels.bench import machine

        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"machine": machine(), "dataset": str(args.dataset), "frames": args.frames,
                                         "init": args.init, "a": args.a, "b": args.b, "records": records}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
