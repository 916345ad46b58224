"""Is a finger's error observable? Track the synthetic sequence and, frame by frame, ask the views.

For every multiframe it tracks, this reports each reference point's error and, per finger, how
many full-frame pixels of the rig change (silhouette, or depth by more than --depth-mm) when
that finger alone is moved from the estimate's angles to the true ones. A finger whose swap
changes no pixel is hidden from every view: no objective can tell where it is, and its error is
the tracker's guess (the hold keeps it where it was last seen). It also scores the true pose on
the tiles the tracker compared against: E(true) above E(estimate) means the objective itself
prefers the estimate (sampling, noise, the model), E(true) below it means the search missed.

    python -m apps.observability --views 1 --depth --frames 360 --out recordings/observability

writes frames.csv (one row per multiframe) and summary.json, and prints the per-finger summary:
mean error over all frames and over the frames where the finger was hidden (swap below
--hidden-px pixels), and how often E(true) < E(estimate).
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from apps import file_in_the_way
from apps.experiments import DEPTH_CAMERAS, POINT_NAMES, ObservationCache, apply_overrides, parse_overrides

FINGERS = POINT_NAMES[:5]


def finger_swap_pixels(scene, truth, estimate, depth_mm: float = 5.0) -> np.ndarray:
    """(5,) per finger (thumb..little): pixels, summed over the scene's views, whose silhouette
    differs, or whose depth differs by more than ``depth_mm``, between ``truth`` (27,) and
    ``truth`` with that finger's angles taken from ``estimate``. 0 = the finger's error is
    invisible to every view; -1 = the angles are the same."""
    from taichand import pose as P

    base = scene.render(truth)
    s0, z0 = base.silhouette[0], base.depth[0]
    out = np.zeros(len(FINGERS), np.int64)
    for f, finger in enumerate(FINGERS):
        fs = P.finger_slice(finger)
        x = np.array(truth, np.float64)
        x[fs] = estimate[fs]
        if np.array_equal(x, truth):
            out[f] = -1  # the same angles: nothing to see
            continue
        b = scene.render(x)
        s1, z1 = b.silhouette[0], b.depth[0]
        both = s0 & s1
        moved = np.zeros_like(both)
        moved[both] = np.abs(z0[both] - z1[both]) > depth_mm
        out[f] = int((s0 ^ s1).sum() + moved.sum())
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m apps.observability", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--views", type=int, default=1, help="views of the 8-camera ring (default 1)")
    p.add_argument("--depth", action="store_true",
                   help=f"the synthetic depth sensor in cameras {DEPTH_CAMERAS} (the depth study's)")
    p.add_argument("--frames", type=int, default=360, help="multiframes (default 360)")
    p.add_argument("--particles", type=int, default=64)
    p.add_argument("--generations", type=int, default=25)
    p.add_argument("--tile", type=int, default=None, help="tile edge (default 64, the tracker's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                   help="a numeric TrackerSettings field, as in apps.experiments")
    p.add_argument("--hidden-px", type=int, default=0, help="a finger whose swap changes at most this many pixels is hidden")
    p.add_argument("--depth-mm", type=float, default=5.0, help="a depth change above this counts as a changed pixel")
    p.add_argument("--arch", default=None, help="Taichi backend (default: $TAICHAND_ARCH or auto)")
    p.add_argument("--out", type=Path, default=Path("recordings/observability"), help="output folder")
    args = p.parse_args(argv)
    try:
        if not 1 <= args.views <= 8:
            raise ValueError(f"--views must be 1-8, got {args.views}")
        if args.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {args.frames}")
        overrides = parse_overrides(args.overrides)
        if problem := file_in_the_way(args.out):
            raise ValueError(problem)
        from taichand.tracker import TrackerSettings

        settings = apply_overrides(TrackerSettings(particles=args.particles, generations=args.generations,
                                                   tile=TrackerSettings.tile if args.tile is None else args.tile,
                                                   seed=args.seed), overrides)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    import taichand
    from tqdm import tqdm

    taichand.init(args.arch)
    from taichand.hand import HandModel
    from taichand.metrics import point_errors
    from taichand.synth import DepthSensor, SceneRenderer, view_subset
    from taichand.tracker import Tracker

    model = HandModel()
    cache = ObservationCache(model, args.frames)
    idx = view_subset(args.views)
    rig = cache.rig8.subset(idx)
    sensor = DepthSensor() if args.depth else None
    tracker = Tracker(model, rig, settings, init_pose=cache.seq.poses[0])
    scene = SceneRenderer(model, rig)
    args.out.mkdir(parents=True, exist_ok=True)
    cols = (["frame", "status", "E_estimate", "E_true"] + [f"{n}_mm" for n in POINT_NAMES]
            + [f"{f}_swap_px" for f in FINGERS])
    rows = []
    with open(args.out / "frames.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for n in tqdm(range(args.frames), desc="observability", unit="frame"):
            est = tracker.step(cache.observations(n, idx, 0.0, args.seed, sensor))
            truth = cache.seq.poses[n]
            err = point_errors(est.reference_points, model.reference_points(truth))
            e_true = float(tracker.score_poses(truth[None])[0]) if est.score is not None else np.nan
            swap = finger_swap_pixels(scene, truth, est.pose, args.depth_mm)
            row = [n, est.status, est.score if est.score is not None else np.nan, e_true, *err, *swap]
            w.writerow(row)
            fh.flush()  # a long run that fails keeps what it measured
            rows.append(row)
    err = np.array([r[4:10] for r in rows], np.float64)
    swap = np.array([r[10:] for r in rows], np.int64)
    e_est, e_true = np.array([r[2] for r in rows], float), np.array([r[3] for r in rows], float)
    summary = {"views": idx, "depth": bool(args.depth), "particles": args.particles, "generations": args.generations,
               "tile": settings.tile, "seed": args.seed, "frames": args.frames, "overrides": overrides,
               "mean_error_mm": float(err.mean()),
               "share_true_scores_better": float(np.mean(e_true < e_est)),
               "mean_E_estimate": float(np.nanmean(e_est)), "mean_E_true": float(np.nanmean(e_true)), "fingers": {}}
    print(f"mean error {err.mean():.2f} mm over {args.frames} frames; E(true) < E(estimate) in "
          f"{100 * summary['share_true_scores_better']:.0f} % of them (mean E {summary['mean_E_estimate']:.3f} estimate, "
          f"{summary['mean_E_true']:.3f} true pose)")
    print(f"{'finger':8s} {'mean mm':>8s} {'hidden frames':>14s} {'mm when hidden':>15s} {'mm when seen':>13s} "
          f"{'share of the error from hidden frames':>38s}")
    for f, finger in enumerate(FINGERS):
        hidden = (swap[:, f] >= 0) & (swap[:, f] <= args.hidden_px)
        e = err[:, f]
        share = float(e[hidden].sum() / max(e.sum(), 1e-12))
        summary["fingers"][finger] = {"mean_mm": float(e.mean()), "hidden_frames": int(hidden.sum()),
                                      "mean_mm_hidden": float(e[hidden].mean()) if hidden.any() else None,
                                      "mean_mm_seen": float(e[~hidden].mean()) if (~hidden).any() else None,
                                      "error_share_hidden": share}
        fmt = lambda v: f"{v:.2f}" if v is not None else "-"  # noqa: E731
        d = summary["fingers"][finger]
        print(f"{finger:8s} {e.mean():8.2f} {int(hidden.sum()):14d} {fmt(d['mean_mm_hidden']):>15s} "
              f"{fmt(d['mean_mm_seen']):>13s} {100 * share:37.0f} %")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {args.out / 'frames.csv'} and {args.out / 'summary.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
