"""How often does the automatic start find the hand? The search alone, on chosen frames.

For each dataset (a folder with groundtruth.json), each chosen frame and each tracker seed, a new
tracker with no start pose meets that multiframe cold, as on a first frame or after a loss: the
wide search, then the judged candidates (taichand.tracker.Tracker._initialize and
_track_from_starts). Printed per run: the status, E, the palm centre's error and the mean error
of the six reference points (five fingertips and the palm centre, mm, against groundtruth.json's
reference points, or the tracker's default hand at the true poses where it has none). At the
end, per settings: how many starts put the palm more than 50 mm off (on the forearm, say), the
median and the mean of the runs' mean errors, and the seconds per start.

Each --variant NAME:JSON (repeatable) runs the same starts again with those TrackerSettings
fields overridden: an A/B in one process (docs/results.md, "Orientation from the blob's end").

Example:
  python -m apps.synth data/kinect --rig kinect --depth --forearm --renderer capsules --hand random --seed 2
  python -m apps.init_study data/kinect --frames 0 90 180 270 --seeds 0 1 \\
      --variant old:'{"init_end_quat_sigma": 0}' --json init.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

#: A start whose palm centre lies further than this from the truth's did not find the hand.
MISSED_MM = 50.0


def parse_fields(body: str, what: str) -> dict:
    """A JSON object of TrackerSettings fields; ValueError naming ``what`` otherwise."""
    try:
        over = json.loads(body)
    except json.JSONDecodeError as e:
        raise ValueError(f"{what}: not JSON ({e})") from None
    if not isinstance(over, dict):
        raise ValueError(f"{what}: JSON must be an object of TrackerSettings fields")
    return over


def parse_variant(text: str) -> tuple[str, dict]:
    name, sep, body = text.partition(":")
    if not sep or not name:
        raise ValueError(f"--variant needs NAME:JSON, got {text!r}")
    return name, parse_fields(body, f"--variant {name}")


def summarize_runs(rows: list) -> dict:
    """Per variant: starts, missed (palm > MISSED_MM), median / mean of the runs' mean errors, s."""
    out = {}
    for name in dict.fromkeys(r["variant"] for r in rows):
        rs = [r for r in rows if r["variant"] == name]
        mean = np.array([r["mean_mm"] for r in rs])
        out[name] = {"starts": len(rs), "missed": int(sum(r["palm_mm"] > MISSED_MM for r in rs)),
                     "median_mean_mm": float(np.median(mean)), "mean_mean_mm": float(mean.mean()),
                     "seconds_per_start": float(np.mean([r["seconds"] for r in rs]))}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m apps.init_study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("datasets", nargs="+", type=Path, help="dataset folders with groundtruth.json")
    p.add_argument("--frames", type=int, nargs="+", default=[0], help="multiframes to start on (default 0)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="tracker seeds (default 0)")
    p.add_argument("--particles", type=int, default=64)
    p.add_argument("--generations", type=int, default=25)
    p.add_argument("--tile", type=int, default=None, help="tile edge (default: TrackerSettings.tile)")
    p.add_argument("--settings", default="{}", metavar="JSON",
                   help="TrackerSettings overrides for every variant, e.g. '{\"init_particles\": 64}'")
    p.add_argument("--variant", action="append", default=[], metavar="NAME:JSON",
                   help="also run with these TrackerSettings overrides (repeatable); 'default' always runs")
    p.add_argument("--json", type=Path, default=None, help="write the rows and the summary here")
    p.add_argument("--arch", default=None, help="Taichi backend (default: $TAICHAND_ARCH or auto)")
    args = p.parse_args(argv)

    def fail(msg):
        print(f"error: {msg}", file=sys.stderr)
        return 2

    try:
        common = parse_fields(args.settings, "--settings")
        variants = [("default", {})] + [parse_variant(v) for v in args.variant]
    except ValueError as e:
        return fail(str(e))
    if args.json is not None and args.json.is_dir():
        return fail(f"--json {args.json} is a folder; name a file")

    import taichand
    from taichand.hand import HandModel
    from taichand.io import Dataset, DatasetError
    from taichand.tracker import Tracker, TrackerSettings

    base = {"particles": args.particles, "generations": args.generations, **common}
    if args.tile is not None:
        base["tile"] = args.tile
    try:
        settings = {name: [TrackerSettings(**{**base, **over, "seed": s}) for s in args.seeds]
                    for name, over in variants}
    except (TypeError, ValueError) as e:
        return fail(f"settings: {e}")
    sets = []
    model = HandModel()
    for d in args.datasets:
        try:
            ds = Dataset(d)
        except DatasetError as e:
            return fail(str(e))
        gt_path = d / "groundtruth.json"
        if not gt_path.is_file():
            return fail(f"{d}: no groundtruth.json (the study compares with the truth)")
        gt = json.loads(gt_path.read_text())
        ref = (np.asarray(gt["reference_points"], np.float64) if "reference_points" in gt
               else model.reference_points(np.asarray(gt["poses"], np.float64)))
        bad = [f for f in args.frames if not 0 <= f < min(ds.num_frames, len(ref))]
        if bad:
            return fail(f"{d}: frames {bad} out of range 0..{min(ds.num_frames, len(ref)) - 1}")
        sets.append((d, ds, ref))

    arch = taichand.init(args.arch)
    rows = []
    for d, ds, ref in sets:
        for f in args.frames:
            item = ds.frame(f)
            for name, _ in variants:
                for st in settings[name]:
                    tracker = Tracker(model, ds.rig, st)
                    tracker.frame = f  # the seeds a start on this frame would draw
                    t0 = time.perf_counter()
                    est = tracker.track(item.images, item.masks, item.edges, item.depths)
                    dt = time.perf_counter() - t0
                    err = np.linalg.norm(est.reference_points - ref[f], axis=1)
                    rows.append({"variant": name, "dataset": str(d), "frame": f, "seed": st.seed,
                                 "status": est.status, "E": est.score, "palm_mm": float(err[5]),
                                 "mean_mm": float(err.mean()), "seconds": dt})
                    print(f"{name:>10} {d.name} frame {f} seed {st.seed}: {est.status}, E "
                          f"{'-' if est.score is None else format(est.score, '.2f')}, palm {err[5]:.1f} mm, "
                          f"mean {err.mean():.1f} mm ({dt:.1f} s)", flush=True)
            if args.json is not None:  # what is done so far, in case a later frame fails
                args.json.parent.mkdir(parents=True, exist_ok=True)
                args.json.write_text(json.dumps({"arch": arch, "rows": rows, "summary": summarize_runs(rows)},
                                                indent=1) + "\n")
    for name, s in summarize_runs(rows).items():
        print(f"{name}: {s['missed']} of {s['starts']} starts more than {MISSED_MM:.0f} mm off; mean error median "
              f"{s['median_mean_mm']:.1f} mm, mean {s['mean_mean_mm']:.1f} mm; {s['seconds_per_start']:.1f} s per start")
    return 0


if __name__ == "__main__":
    sys.exit(main())
