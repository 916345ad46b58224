"""Can the objective see the thumb? Re-fit a clip's poses with chosen hand shapes, from two starts.

For a random hand (HandShape.random with seed --hand, as apps.synth --hand random) seen by the
first --views cameras of the 8-ring, the default hand tracks the first --frames multiframes from
the true first pose (calibration's first pass: taichand.calibrate.Calibrator, fingers never
held); every --every-th frame is kept. Then for each probed shape (the default; the default
with the true hand's thumb: its lengths, base position, base rotation and radius; the true
hand), every kept frame's pose is re-fitted twice (Calibrator.pose_step: the tracker's per-frame
PSO) from two starts: the poses as tracked, and the same with the thumb's four angles at rest
(0, the open hand). Printed per shape and start: the summed E over the kept frames and the
thumb tip's and the other tips' mean errors (mm) against the true hand's.

Reading it: where a start gives a much lower thumb error at about the same summed E, the
objective cannot tell the thumb's configurations apart at this rig and tile, and no search over
E can (docs/design.md section 10, "Why the thumb fails").

Example:
  python -m apps.thumb_probe --hand 1 --views 2
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np


def probe_shapes(default, true) -> dict:
    """name -> HandShape: the default, the default with the true thumb, the true hand."""
    thumb = {}
    for field in ("lengths", "bases", "base_rotations"):
        a = np.array(getattr(default, field))
        a[0] = getattr(true, field)[0]
        thumb[field] = a
    r = np.array(default.radius_scale)
    r[0] = true.radius_scale[0]
    return {"default": default, "true thumb": replace(default, radius_scale=r, **thumb), "true": true}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m apps.thumb_probe", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hand", type=int, default=0, help="random hand seed (default 0)")
    p.add_argument("--views", type=int, default=2, help="cameras of the 8-ring (default 2)")
    p.add_argument("--frames", type=int, default=30, help="multiframes tracked (default 30)")
    p.add_argument("--every", type=int, default=3, help="keep every k-th of them (default 3)")
    p.add_argument("--particles", type=int, default=64)
    p.add_argument("--generations", type=int, default=25)
    p.add_argument("--json", type=Path, default=None, help="also write the rows here")
    p.add_argument("--arch", default=None, help="Taichi backend (default: $TAICHAND_ARCH or auto)")
    args = p.parse_args(argv)
    if not 1 <= args.views <= 8 or args.frames < 2 or args.every < 1:
        print("error: need --views in 1..8, --frames >= 2, --every >= 1", file=sys.stderr)
        return 2

    import taichand
    from taichand import pose as P
    from taichand.calibrate import CalibrationSettings, Calibrator
    from taichand.hand import HandModel
    from taichand.shape import HandShape
    from taichand.synth import SyntheticSequence, default_rig
    from taichand.tracker import TrackerSettings

    arch = taichand.init(args.arch)
    true = HandShape.random(np.random.default_rng([args.hand, 15]))  # = apps.synth --hand random --seed h
    true_model = HandModel(shape=true)
    rig = default_rig(args.views)
    seq = SyntheticSequence(true_model, rig, num_frames=args.frames)
    clip = [seq.frame(n).observations for n in range(args.frames)]
    cal = Calibrator(rig, TrackerSettings(particles=args.particles, generations=args.generations),
                     CalibrationSettings(rounds=1, every=args.every))
    kept, poses = cal.first_pass(clip, seq.poses[0])
    kept, obs_of = kept.tolist(), [clip[n] for n in kept]
    truth = true_model.reference_points(seq.poses[kept])
    ts = P.finger_slice("thumb")
    rest = poses.copy()
    rest[:, ts] = P.clip_to_bounds(np.zeros(P.NUM_PARAMS))[ts]

    def errors(shape, ps):
        d = np.linalg.norm(HandModel(shape=shape).reference_points(ps) - truth, axis=-1)
        return float(d[:, 0].mean()), float(d[:, 1:5].mean())

    rows = []
    print(f"hand {args.hand}, {args.views} views, {len(kept)} frames, {args.particles} x {args.generations} ({arch}); "
          f"thumb base {np.round(np.subtract(true.bases[0], HandShape().bases[0]), 1).tolist()} mm from the default's")
    print("| shape | start | summed E | thumb tip (mm) | other tips (mm) |\n| --- | --- | --- | --- | --- |")
    for name, shape in probe_shapes(HandShape(), true).items():
        for start_name, start in (("as tracked", poses), ("thumb at rest", rest)):
            ps, _ = cal.pose_step(shape, start, obs_of)
            ps, e = cal.pose_step(shape, ps, obs_of)
            th, other = errors(shape, ps)
            rows.append({"shape": name, "start": start_name, "E": e, "thumb_tip_mm": th, "other_tips_mm": other})
            print(f"| {name} | {start_name} | {e:.2f} | {th:.1f} | {other:.1f} |", flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"hand": args.hand, "views": args.views, "frames": kept, "arch": arch,
                                         "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
