"""Interleaved A/B against another commit, in one process: that commit's ``taichand`` package is
extracted (``git archive``) under another name (``taichand_<rev>``) and imported beside this
checkout's, both run on the same Taichi runtime, and each timing round runs one and then the
other (in alternating order), so both see the same machine. This shared box's speed drifts by
more than most changes between runs made one after the other; interleaved rounds do not.

``objective`` (default): ``Objective.evaluate`` of both on the same tiles and poses (the bench's
scene: frame 100 of the synthetic motion, perturbed poses) per P x V x S cell; prints each side's
fastest and median round, the ratio other / this (> 1: this checkout faster) and whether E agrees
(max |dE|). ``tracker``: the whole tracker on one synthetic RGB-D camera (64 x 25), frame by
frame; prints each side's median per multiframe and the median per-frame ratio.

    python -m kernels.ab_commit 3318d3f --particles 16 128 --views 2 4 8 --tiles 64
    python -m kernels.ab_commit HEAD~1 tracker --frames 60 --tile 32

The other commit must have the same public entry points (``TileRenderer``, ``Objective``,
``Tracker``) and no absolute ``taichand`` imports inside its package (checked).
"""
from __future__ import annotations

import argparse
import importlib
import io
import json
import re
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def extract_package(rev: str, into: Path) -> str:
    """Writes ``rev``'s taichand/ as ``into/taichand_<rev>`` and returns that package's name.
    Raises ValueError naming the problem when the revision or its package cannot be used."""
    try:
        sha = subprocess.run(["git", "rev-parse", "--short", f"{rev}^{{commit}}"], cwd=ROOT, check=True,
                             capture_output=True, text=True).stdout.strip()
        blob = subprocess.run(["git", "archive", "--format=tar", sha, "taichand"], cwd=ROOT, check=True,
                              capture_output=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        err = getattr(e, "stderr", None)
        err = err.decode(errors="replace").strip() if isinstance(err, bytes) else str(err or e)
        raise ValueError(f"cannot read taichand/ at {rev!r}: {err}") from None
    name = f"taichand_{sha}"
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        for m in tar.getmembers():
            if not m.isfile() or not m.name.endswith(".py"):
                continue
            text = tar.extractfile(m).read().decode()
            if re.search(r"^\s*(from|import)\s+taichand\b", text, re.M):
                raise ValueError(f"{m.name} at {sha} imports taichand by its absolute name; it cannot be loaded beside "
                                 "this checkout's")
            out = into / name / Path(m.name).relative_to("taichand")
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(text)
    return name


def interleaved(fns: dict, rounds: int, inner: int) -> dict:
    """Per name, the seconds per call of each round (``inner`` calls, synced); the order of the
    names alternates from round to round."""
    import taichi as ti

    names = list(fns)
    out = {n: [] for n in names}
    for r in range(rounds):
        for n in (names if r % 2 == 0 else names[::-1]):
            ti.sync()
            t0 = time.perf_counter()
            for _ in range(inner):
                fns[n]()
            ti.sync()
            out[n].append((time.perf_counter() - t0) / inner)
    return out


def ab_objective(pkgs: dict, args) -> list[dict]:
    from kernels.bench import Scene

    records = []
    for V in args.views:
        sc = Scene(V)
        for S in args.tiles:
            tiles = sc.tiles(S)
            for P in args.particles:
                poses = sc.poses(P)
                objs = {}
                for label, pkg in pkgs.items():
                    R = importlib.import_module(f"{pkg}.render")
                    O = importlib.import_module(f"{pkg}.objective")
                    H = importlib.import_module(f"{pkg}.hand")
                    r = R.TileRenderer(H.HandModel(), P, V, S)
                    r.set_views(tiles.cameras)
                    r.set_poses(poses)
                    o = O.Objective(r)
                    o.set_observation(tiles.skin, tiles.dist)
                    o.evaluate()
                    objs[label] = o
                E = {k: o.scores() for k, o in objs.items()}
                t0 = time.perf_counter()
                objs["this"].evaluate()
                objs["this"].scores()
                inner = max(1, int(args.min_time / max(time.perf_counter() - t0, 1e-6)))
                t = interleaved({k: o.evaluate for k, o in objs.items()}, args.rounds, inner)
                ratio_min = min(t["other"]) / min(t["this"])
                ratio_med = statistics.median(np.array(t["other"]) / np.array(t["this"]))
                dE = float(np.abs(E["this"] - E["other"]).max())
                rec = {"kernel": "objective-ab", "particles": P, "views": V, "tile": S,
                       "this_min_s": min(t["this"]), "this_median_s": statistics.median(t["this"]),
                       "other_min_s": min(t["other"]), "other_median_s": statistics.median(t["other"]),
                       "other_over_this_min": ratio_min, "other_over_this_median_of_rounds": ratio_med,
                       "rounds": args.rounds, "calls_per_round": inner, "max_abs_dE": dE}
                records.append(rec)
                print(f"  objective P={P:3d} V={V} S={S:3d}: this {1e3 * rec['this_min_s']:.3f} ms (median "
                      f"{1e3 * rec['this_median_s']:.3f}), other {1e3 * rec['other_min_s']:.3f} ms (median "
                      f"{1e3 * rec['other_median_s']:.3f}); other / this: fastest {ratio_min:.3f}, per round "
                      f"{ratio_med:.3f}; max |dE| {dE:.2e}", flush=True)
    return records


def ab_tracker(pkgs: dict, args) -> list[dict]:
    from kernels.bench import rgbd_frames

    this_hand = importlib.import_module("taichand.hand")
    rig, seq, data = rgbd_frames(this_hand.HandModel(), *args.image_size, args.frames + 2)
    trackers = {}
    for label, pkg in pkgs.items():
        T = importlib.import_module(f"{pkg}.tracker")
        H = importlib.import_module(f"{pkg}.hand")
        trackers[label] = T.Tracker(H.HandModel(), rig, T.TrackerSettings(particles=args.particles[0],
                                                                          generations=args.generations, tile=args.tile),
                                    init_pose=seq.poses[0])
    wall = {k: [] for k in trackers}
    names = list(trackers)
    for n in range(args.frames + 2):
        for label in (names if n % 2 == 0 else names[::-1]):
            t0 = time.perf_counter()
            trackers[label].track(images=data[n][0], depths=data[n][1])
            if n >= 2:  # two warm-up frames: compilation, the first search
                wall[label].append(time.perf_counter() - t0)
    ratio = statistics.median(np.array(wall["other"]) / np.array(wall["this"]))
    rec = {"kernel": "tracker-ab-rgbd", "particles": args.particles[0], "generations": args.generations,
           "tile": args.tile, "image": list(args.image_size), "frames": args.frames,
           "this_median_s": statistics.median(wall["this"]), "other_median_s": statistics.median(wall["other"]),
           "other_over_this_median_of_frames": ratio}
    print(f"  tracker 1 RGB-D view {args.image_size[0]}x{args.image_size[1]}, {args.particles[0]} x {args.generations}, "
          f"tile {args.tile}, {args.frames} frames: this {1e3 * rec['this_median_s']:.1f} ms, other "
          f"{1e3 * rec['other_median_s']:.1f} ms per multiframe (medians); other / this per frame: {ratio:.3f}")
    return [rec]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m kernels.ab_commit", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("rev", help="the other commit (anything git rev-parse takes)")
    p.add_argument("what", nargs="?", choices=("objective", "tracker"), default="objective")
    p.add_argument("--particles", type=int, nargs="+", default=[16, 128], help="objective cells (tracker: the first)")
    p.add_argument("--views", type=int, nargs="+", default=[2, 4, 8])
    p.add_argument("--tiles", type=int, nargs="+", default=[64])
    p.add_argument("--rounds", type=int, default=30, help="timing rounds per objective cell (default 30)")
    p.add_argument("--min-time", type=float, default=0.05, help="seconds of calls per round and side (default 0.05)")
    p.add_argument("--frames", type=int, default=60, help="tracker: timed multiframes (default 60)")
    p.add_argument("--generations", type=int, default=25)
    p.add_argument("--tile", type=int, default=32, help="tracker: tile edge (default 32)")
    p.add_argument("--image-size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"))
    p.add_argument("--arch", default="cpu")
    p.add_argument("--json", type=Path, help="also write the records here")
    args = p.parse_args(argv)
    if args.what == "tracker" and "--particles" not in (argv if argv is not None else sys.argv[1:]):
        args.particles = [64]
    for name in ("particles", "views", "tiles"):
        if any(v < 1 for v in getattr(args, name)):
            p.error(f"--{name} must all be >= 1")
    if min(args.rounds, args.frames, args.generations, args.tile) < 1 or args.min_time <= 0:
        p.error("--rounds, --frames, --generations and --tile must be >= 1, --min-time > 0")
    with tempfile.TemporaryDirectory(prefix="taichand-ab-") as tmp:
        try:
            other = extract_package(args.rev, Path(tmp))
        except ValueError as e:
            p.exit(2, f"{p.prog}: {e}\n")
        sys.path.insert(0, tmp)
        import taichand

        # Each package picks its schedules from its own backend module's state, so both are
        # initialized (the second ti.init resets Taichi before anything is made; same arch).
        importlib.import_module(f"{other}.backend").init(args.arch)
        taichand.init(args.arch)
        pkgs = {"this": "taichand", "other": other}
        print(f"this checkout against {other} ({args.arch}), {args.what}:", flush=True)
        records = ab_objective(pkgs, args) if args.what == "objective" else ab_tracker(pkgs, args)
    if args.json:
        from kernels.bench import machine

        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"machine": machine(), "other": other, "records": records}, indent=1))
        print(f"results: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
