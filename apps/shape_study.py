"""Hand-shape study (docs/design.md, "Hand shape"): calibration on hands that are not the default.

For each random hand (HandShape.random with seed h, the ranges of apps.synth --hand random) and
each rig (the 8-camera ring, or its complementary subsets of fewer views), on the synthetic motion
rendered with that hand:
  1. calibrate (taichand.calibrate) on the first --calib-frames multiframes from the true first pose;
  2. track --frames multiframes three times from the true first pose, with the default model, the
     calibrated model and the true model, at --particles x --generations.
Reported per run: the recovered shape's bone-length and base-position errors (mm), the tracking
error (fingertips + palm centre, mm) of each model, the thumb tip's error against the mean of the
other four tips, and the wall times. Writes results.json, results.csv and table.md into --out.

Example:
  python -m apps.shape_study --hands 0 1 2 3 4 --views 8 2 --out recordings/experiments/shape
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from apps import file_in_the_way
from apps.synth import RENDERERS
from apps.track import CALIBRATION_PARTS


TRACKS = ("default", "calibrated", "true", "refined", "calibrated_refined")


def shape_errors(fit, true) -> dict:
    dl = np.abs(fit.bone_lengths_mm() - true.bone_lengths_mm())
    db = np.linalg.norm(fit.base_positions_mm() - true.base_positions_mm(), axis=1)
    return {"bone_mean_mm": float(dl.mean()), "bone_max_mm": float(dl.max()), "base_mean_mm": float(db.mean()),
            "base_max_mm": float(db.max()), "thumb_base_mm": float(db[0]),
            "bone_err_per_finger_mm": dl.max(axis=1).round(2).tolist(), "base_err_per_finger_mm": db.round(2).tolist()}


def track(model, rig, clip, init, truth_ref, settings, label, refine=None, true_shape=None):
    """Track ``clip`` from ``init``; with ``refine`` (RefineSettings) the shape is refined online
    (taichand.calibrate.OnlineRefiner) and the result has its shape errors against ``true_shape``."""
    from tqdm import tqdm

    from taichand.calibrate import OnlineRefiner
    from taichand.tracker import Tracker

    tr = Tracker(model, rig, settings, init_pose=init)
    refiner = OnlineRefiner(tr, refine) if refine is not None else None
    est = []
    t0 = time.perf_counter()
    for obs in tqdm(clip, desc=label, unit="frame", leave=False):
        e = tr.step(obs)
        if refiner is not None:
            refiner.update(obs, e)
        est.append(e.reference_points)
    wall = time.perf_counter() - t0
    d = np.linalg.norm(np.array(est) - truth_ref, axis=-1)  # (F, 6): five tips, palm centre
    out = {"error_mm": float(d.mean()), "thumb_tip_mm": float(d[:, 0].mean()),
           "other_tips_mm": float(d[:, 1:5].mean()), "per_point_mm": d.mean(axis=0).round(2).tolist(), "fps": len(clip) / wall,
           "per_frame_mm": d.mean(axis=1).round(2).tolist()}
    if refiner is not None:
        out.update(refine_steps=refiner.steps, refine_changes=refiner.changes, refine_s=refiner.seconds,
                   shape=shape_errors(refiner.shape, true_shape))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m apps.shape_study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hands", type=int, nargs="+", default=[0, 1, 2, 3, 4], help="random hand seeds (default 0..4)")
    p.add_argument("--views", type=int, nargs="+", default=[8, 2], help="rigs: cameras of the 8-ring (default 8 2)")
    p.add_argument("--frames", type=int, default=90, help="multiframes tracked per model (default 90)")
    p.add_argument("--calib-frames", type=int, default=30, help="the first multiframes calibration reads (default 30)")
    p.add_argument("--calib-every", type=int, default=3, help="calibration uses every k-th of them (default 3)")
    p.add_argument("--rounds", type=int, default=3, help="calibration rounds (default 3)")
    p.add_argument("--search", choices=("groups", "all"), default="groups", help="calibration's shape step (default groups)")
    p.add_argument("--candidates", type=int, default=None, help="calibration: pose candidates per frame (default: the library's)")
    p.add_argument("--wide-candidates", type=int, default=None,
                   help="calibration: of them, drawn anywhere in a finger's bounds (default: the library's)")
    p.add_argument("--calib-tile", type=int, default=None,
                   help="calibration's tile edge (default: the library's, i.e. the tracking tile)")
    p.add_argument("--thumb-sweep", type=float, default=None, metavar="MM",
                   help="calibration: try the thumb's base on a 3 x 3 x 3 grid within +-MM first "
                        "(CalibrationSettings.thumb_sweep_mm; default: the library's)")
    p.add_argument("--calibrate-groups", nargs="+", default=None, metavar="PART", choices=CALIBRATION_PARTS,
                   help="calibration: the parts fitted (CalibrationSettings.groups; default: every part)")
    p.add_argument("--calibrate-prior", type=float, default=None, metavar="W",
                   help="calibration: the prior toward the starting hand (CalibrationSettings.shape_prior; default: "
                        "the library's, by rig)")
    p.add_argument("--depth", action="store_true", help="every camera RGB-D (the synthetic sensor model, "
                   "taichand.synth.DepthSensor): calibration and tracking use the depth views' objective")
    p.add_argument("--tracks", nargs="+", choices=TRACKS, default=list(TRACKS[:3]),
                   help="which trackings to run: with the default, the calibrated (runs the calibration), the true "
                        "hand, the default refined online (taichand.calibrate.OnlineRefiner, its defaults) and the "
                        "calibrated refined online. Default: default calibrated true")
    p.add_argument("--renderer", choices=RENDERERS, default=RENDERERS[0],
                   help="what draws the hands: the tracker's own quadrics (default) or taichand.capsules' other "
                        "geometry on the same skeleton (then the 'true' hand is the true skeleton's shape, which "
                        "the model cannot draw exactly)")
    p.add_argument("--particles", type=int, default=64)
    p.add_argument("--generations", type=int, default=25)
    p.add_argument("--out", type=Path, default=Path("recordings/experiments/shape"))
    p.add_argument("--arch", default=None, help="Taichi backend (default: $TAICHAND_ARCH or auto)")
    args = p.parse_args(argv)
    if (args.frames < 2 or args.calib_frames < 2 or not all(1 <= v <= 8 for v in args.views) or args.calib_every < 1
            or args.rounds < 1):
        print("error: need --frames, --calib-frames >= 2, views in 1..8, --calib-every, --rounds >= 1", file=sys.stderr)
        return 2
    if any(h < 0 for h in args.hands):
        print(f"error: --hands are hand seeds, each >= 0, got {args.hands}", file=sys.stderr)
        return 2
    if problem := file_in_the_way(args.out):
        print(f"error: {problem}", file=sys.stderr)
        return 2
    from taichand.calibrate import CalibrationSettings, Calibrator, RefineSettings
    from taichand.tracker import TrackerSettings

    # The options given, the library's defaults for the rest.
    given = {"candidates": args.candidates, "wide_candidates": args.wide_candidates, "thumb_sweep_mm": args.thumb_sweep,
             "tile": args.calib_tile, "groups": None if args.calibrate_groups is None else tuple(args.calibrate_groups)}
    try:  # refused before any work: the tracker's and calibration's own checks
        settings = TrackerSettings(particles=args.particles, generations=args.generations)
        cs = CalibrationSettings(rounds=args.rounds, every=args.calib_every, search=args.search,
                                 shape_prior=args.calibrate_prior, **{k: v for k, v in given.items() if v is not None})
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    import taichand
    from taichand.hand import HandModel
    from taichand.shape import HandShape
    from taichand.synth import DepthSensor, SyntheticSequence, default_rig

    arch = taichand.init(args.arch)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    n_render = max(args.frames, args.calib_frames)
    for h in args.hands:
        true = HandShape.random(np.random.default_rng([h, 15]))  # = apps.synth --hand random --seed h
        true_model = HandModel(shape=true)
        for V in args.views:
            rig = default_rig(V)
            seq = SyntheticSequence(true_model, rig, num_frames=n_render, depth=DepthSensor() if args.depth else None,
                                    renderer=args.renderer)
            clip = [seq.frame(n).observations for n in range(n_render)]
            truth_ref = true_model.reference_points(seq.poses[:args.frames])
            row = {"hand": h, "views": V, "depth": bool(args.depth), "renderer": args.renderer, "arch": arch,
                   "frames": args.frames, "hand_length_mm": true.hand_length_mm(), "default": shape_errors(HandShape(), true)}
            models = {"default": HandModel(), "true": true_model}
            if "calibrated" in args.tracks or "calibrated_refined" in args.tracks:
                t0 = time.perf_counter()
                res = Calibrator(rig, settings, cs).fit(clip[:args.calib_frames], seq.poses[0],
                                                        progress=lambda m: print(f"  hand {h} V{V}: {m}", flush=True))
                row.update(calibration=asdict(cs), calib_frames=len(res.frames), calib_s=time.perf_counter() - t0,
                           calibrated=shape_errors(res.shape, true),
                           calibration_E=[res.initial_E] + [r["E_after_poses"] for r in res.history])
                res.shape.save(args.out / f"hand{h}_V{V}{'_depth' if args.depth else ''}.json")
                models["calibrated"] = models["calibrated_refined"] = HandModel(shape=res.shape)
            for name in TRACKS:
                if name in args.tracks:
                    refine = RefineSettings(calibration=replace(cs, rounds=1)) if name.endswith("refined") else None
                    row[f"track_{name}"] = track(models.get(name, HandModel()), rig, clip[:args.frames], seq.poses[0],
                                                 truth_ref, settings, f"hand {h} V{V} {name}", refine, true)
            rows.append(row)
            print(f"hand {h} V={V}{' RGB-D' if args.depth else ''}: "
                  + (f"bones {row['default']['bone_mean_mm']:.2f} -> {row['calibrated']['bone_mean_mm']:.2f} mm (max "
                     f"{row['calibrated']['bone_max_mm']:.2f}), bases {row['default']['base_mean_mm']:.2f} -> "
                     f"{row['calibrated']['base_mean_mm']:.2f} mm, calibration {row['calib_s']:.0f} s; "
                     if "calibrated" in row else "")
                  + "tracking " + ", ".join(f"{n} {row[f'track_{n}']['error_mm']:.2f}" for n in TRACKS if f"track_{n}" in row)
                  + " mm", flush=True)
            write(args.out, rows)
    return 0


def write(out: Path, rows) -> None:
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    flat = []
    for r in rows:
        f = {k: r.get(k) for k in ("hand", "views", "arch", "frames", "calib_frames", "calib_s", "hand_length_mm")}
        f["depth"] = r.get("depth", False)
        for part in ("default", "calibrated"):
            for k in ("bone_mean_mm", "bone_max_mm", "base_mean_mm", "base_max_mm", "thumb_base_mm"):
                f[f"{part}_{k}"] = r[part][k] if part in r else None
        for t in TRACKS:
            for k in ("error_mm", "thumb_tip_mm", "other_tips_mm", "fps"):
                f[f"track_{t}_{k}"] = r[f"track_{t}"][k] if f"track_{t}" in r else None
        if "track_refined" in r:
            f["refined_bone_mean_mm"] = r["track_refined"]["shape"]["bone_mean_mm"]
            f["refined_base_mean_mm"] = r["track_refined"]["shape"]["base_mean_mm"]
        flat.append(f)
    names = list(dict.fromkeys(k for f in flat for k in f))
    with open(out / "results.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        w.writerows(flat)
    fmt = lambda v, spec=".2f": "-" if v is None else format(v, spec)  # noqa: E731
    md = ["| hand | views | bones default -> calibrated (mean / max, mm) | bases default -> calibrated (mean / max, mm) "
          "| tracking " + " / ".join(TRACKS) + " (mm) | calibrated / true | thumb tip / other tips, calibrated (mm) "
          "| calibration (s) |",
          "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r, f in zip(rows, flat):
        err = {t: f[f"track_{t}_error_mm"] for t in TRACKS}
        ratio = err["calibrated"] / err["true"] if err["calibrated"] is not None and err["true"] else None
        md.append(f"| {r['hand']} | {r['views']} | {fmt(f['default_bone_mean_mm'])} / {fmt(f['default_bone_max_mm'])} -> "
                  f"{fmt(f['calibrated_bone_mean_mm'])} / {fmt(f['calibrated_bone_max_mm'])} | {fmt(f['default_base_mean_mm'])} / "
                  f"{fmt(f['default_base_max_mm'])} -> {fmt(f['calibrated_base_mean_mm'])} / {fmt(f['calibrated_base_max_mm'])} | "
                  + " / ".join(fmt(err[t]) for t in TRACKS) + f" | {fmt(ratio)} | "
                  f"{fmt(f['track_calibrated_thumb_tip_mm'])} / {fmt(f['track_calibrated_other_tips_mm'])} | "
                  f"{fmt(f['calib_s'], '.0f')} |")
    (out / "table.md").write_text("\n".join(md) + "\n")


if __name__ == "__main__":
    sys.exit(main())
