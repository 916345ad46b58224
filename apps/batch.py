"""Track many sequences at once: one task per dataset folder, in process or on Ray workers.

Inputs (any mix, in order):
  DATASET             a dataset folder (it holds calibration.json; README, "Dataset format")
  PARENT              a folder of datasets: every subfolder not starting with '.' or '_' is one
  MANIFEST.json       [{"path": "take1", "name": "t1", "particles": 64}, "take2", ...]
                      (or {"datasets": [...]}); paths relative to the manifest's folder
  MANIFEST.csv        a header row with path[,name] and any settings columns; empty cell = default
A manifest entry may override particles, generations, tile, seed, init, frames,
depth_view_edges, log, log_every, segment, side, depth_erode, depth_offset, depth_scale, calibrate,
smooth and smooth_lag; the command line's options are
everyone else's defaults.

Outputs, per sequence, in --out DIR:
  DIR/<name>/poses.jsonl     one JSON object per multiframe (apps.track's pose file)
  DIR/<name>/recording.rrd   the run's rerun recording (--log full | scalars | none)
  DIR/<name>/summary.json    frames, fps, statuses, mean error (where ground truth exists),
                             settings, timings, worker; written last: it marks the task complete
  DIR/<name>/error.txt       instead of summary.json when the task failed (with the traceback)
and over all of them DIR/summary.csv and DIR/summary.md (failed ones with their one-line error).
Files are written under a *.partial name and moved into place when complete. Running the same
command again skips every sequence whose summary.json records the same settings (--redo: none).
Exit status: 0 all tracked, 1 some failed (see DIR/summary.md), 2 bad input, 130 interrupted.

Where it runs: --workers 1 (default) tracks in this process, without Ray. --workers N starts a
local Ray instance with N worker processes (pip install 'taichand[ray]'); --address auto or
HOST:PORT joins a running Ray cluster (every node needs taichand installed and DIR mounted at
the same path). Each worker initializes its Taichi backend once and keeps it, compiled kernels
included, for all its tasks; with --arch cuda each worker asks Ray for a GPU. Ray costs a few
seconds per batch and per worker (docs/batch.md): it pays off for batches of long sequences.

Examples:
  python -m apps.batch data/session1 --out out/session1                  # every take in a folder
  python -m apps.batch data/take1 data/take2 --out out/b --workers 2 --particles 64 --generations 25
  python -m apps.batch manifest.json --out out/m --log scalars --rerun-scalars out/m/scalars.rrd
  python -m apps.batch data/session1 --out out/s1 --workers 8 --threads-per-worker 1   # 8 cores, 1 thread each
  python -m apps.batch data/session1 --out out/s1 --address auto --arch cuda   # on a Ray cluster
  python -m apps.batch data/session1 --out out/s1 --dry-run                   # list the tasks only
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

from apps import file_in_the_way

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m apps.batch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", help="dataset folders, folders of datasets, or manifests (.json / .csv)")
    p.add_argument("--out", type=Path, default=Path("recordings/batch"), help="output folder (default recordings/batch)")
    t = p.add_argument_group("tracking (as apps.track; every task, unless its manifest entry overrides)")
    t.add_argument("--arch", default=None, help="Taichi backend: auto, cpu, vulkan, cuda (default: $TAICHAND_ARCH or auto)")
    t.add_argument("--particles", type=int, default=64,
                   help="PSO particles per generation (default 64, apps.track's for a recorded source)")
    t.add_argument("--generations", type=int, default=25, help="PSO generations per multiframe (default 25)")
    t.add_argument("--tile", type=int, default=None,
                   help="tile edge in pixels (default 64)")
    t.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    t.add_argument("--init", default=None, help="first-frame pose: 'auto', 'truth' or a JSON file {'pose': [27]} "
                   "(default: each dataset's init_pose.json, else auto)")
    t.add_argument("--frames", type=int, default=None, help="track at most this many multiframes per sequence")
    t.add_argument("--depth-view-edges", type=float, default=None, metavar="W",
                   help="weight of Eq. 4's edge term in depth views (default: ObjectiveSettings')")
    t.add_argument("--segment", choices=("auto", "skin", "depth"), default="auto",
                   help="what depth views find the hand in: skin colour within the depth band, the depth alone, or "
                   "'auto' (default): skin unless the skin map misses the hand (as apps.track --segment)")
    t.add_argument("--depth-erode", type=int, default=0, metavar="PX",
                   help="with --segment depth: erode the depth-only hand mask by PX pixels, for a camera that fattens "
                        "depth edges (as apps.track --depth-erode; default 0)")
    t.add_argument("--depth-offset", type=int, nargs=2, default=None, metavar=("DX", "DY"),
                   help="every depth map lies DX right, DY down of its colour image: move it back (what apps.track "
                        "reports for a misregistered camera; a manifest's depth_offset sets it per sequence)")
    t.add_argument("--depth-scale", type=float, default=1.0, metavar="S",
                   help="every depth map times S, for depth in another unit than mm (0.1 for tenths of a millimetre; "
                        "as apps.track --depth-scale; a manifest's depth_scale sets it per sequence)")
    t.add_argument("--side", choices=("right", "left"), default="right",
                   help="the hand tracked (default right; a manifest's 'side' sets it per sequence)")
    t.add_argument("--smooth", type=float, default=1.0, metavar="SIGMA",
                   help="smooth the written poses over time, as apps.track --smooth (a Gaussian window of SIGMA "
                        "multiframes; default 1.0; 0 = off, the poses as tracked)")
    t.add_argument("--smooth-lag", type=int, default=3, metavar="N",
                   help="later multiframes a smoothed pose's window reads (default 3)")
    t.add_argument("--log", choices=("full", "scalars", "none"), default="full",
                   help="each recording.rrd: full (as apps.track), scalars (E, error, fps, timings, status), none")
    t.add_argument("--log-every", type=int, default=1, help="with --log full: images and tiles every N frames")
    t.add_argument("--hand", type=Path, default=None, metavar="HAND_JSON",
                   help="track with this hand shape (a hand.json, e.g. from apps.track --calibrate; default: the average hand)")
    t.add_argument("--calibrate", type=int, default=None, metavar="N",
                   help="fit each sequence's hand shape to N of its first 3N multiframes first, write it to "
                        "<out>/<name>/hand.json and track with it; 0 = never (default: as apps.track, N = 10 for a "
                        "sequence of one or two cameras, all with depth, and no --hand, none otherwise; a manifest's "
                        "'calibrate' sets it per sequence)")
    r = p.add_argument_group("running")
    r.add_argument("--workers", type=int, default=None,
                   help="worker processes: 1 = in this process (default; also without Ray); N > 1 = a local Ray "
                        "instance; with --address, default: as many as the cluster's CPUs (GPUs for cuda) allow")
    r.add_argument("--address", default=None, metavar="auto|HOST:PORT", help="join this Ray cluster")
    r.add_argument("--ray", action="store_true", help="use Ray even with --workers 1: the tracking runs in a worker "
                   "process (a crash there fails its task only; also measures Ray's own overhead)")
    r.add_argument("--cpus-per-worker", type=float, default=1, help="Ray CPUs each worker reserves (default 1)")
    r.add_argument("--gpus-per-worker", type=float, default=None,
                   help="Ray GPUs each worker reserves (default 1 with --arch cuda, else 0; 0.5 = two per GPU)")
    r.add_argument("--threads-per-worker", type=int, default=None,
                   help="Taichi CPU threads per Ray worker (TI_CPU_MAX_NUM_THREADS; default Taichi's: all cores)")
    r.add_argument("--redo", action="store_true", help="track every sequence, finished ones too")
    r.add_argument("--rerun-scalars", type=Path, default=None, metavar="FILE",
                   help="also write every sequence's per-frame error, E and fps into one recording, as "
                        "sequences/<name>/error_mm, .../E, .../fps")
    r.add_argument("--dry-run", action="store_true", help="list the tasks (and which would be skipped), run nothing")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(EXIT_BAD_INPUT)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.workers is not None and args.workers < 1:
        fail("--workers must be >= 1")
    if problem := file_in_the_way(args.out):
        fail(problem)
    from taichand import batch

    arch = (args.arch or os.environ.get("TAICHAND_ARCH") or "auto").lower()
    from taichand.backend import VALID_ARCHS

    if arch not in VALID_ARCHS:
        fail(f"unknown --arch {arch!r}; valid names are {', '.join(VALID_ARCHS)}")
    try:
        settings = batch.SequenceSettings(particles=args.particles, generations=args.generations, tile=args.tile,
                                          seed=args.seed, init=args.init, frames=args.frames,
                                          depth_view_edges=args.depth_view_edges, log=args.log, log_every=args.log_every,
                                          segment=args.segment, side=args.side, depth_erode=args.depth_erode,
                                          depth_offset=None if args.depth_offset is None else tuple(args.depth_offset),
                                          depth_scale=args.depth_scale, calibrate=args.calibrate,
                                          smooth=args.smooth, smooth_lag=args.smooth_lag,
                                          hand=None if args.hand is None else str(Path(args.hand).resolve()))
        if settings.hand is not None:
            from taichand.shape import HandShape

            HandShape.load(settings.hand)  # a bad file stops the batch before any task starts
        if args.init not in (None, "auto", "truth"):
            settings = dataclasses.replace(settings, init=str(Path(args.init).resolve()))
            if not Path(settings.init).is_file():
                fail(f"--init: file not found: {args.init}")
        entries = batch.find_datasets(args.inputs, exclude=[args.out])
        specs = batch.plan(entries, args.out, settings, arch)
    except ValueError as e:  # BatchInputError and the settings' own checks
        fail(str(e))
    if args.dry_run:
        for s in specs:
            done = None if args.redo else batch.finished_summary(s)
            print(f"{s.name}\t{s.dataset}\t{'skip (finished)' if done else 'track'}\t"
                  f"{s.settings.particles}x{s.settings.generations} tile {s.settings.tile or 'default'} seed {s.settings.seed}")
        return 0
    workers = args.workers if args.workers is not None else (None if args.address else 1)
    try:
        report = batch.track_batch(specs, workers=workers, address=args.address, redo=args.redo,
                                   rerun_scalars=args.rerun_scalars, out=args.out, progress=not args.no_progress,
                                   cpus_per_worker=args.cpus_per_worker, gpus_per_worker=args.gpus_per_worker,
                                   threads_per_worker=args.threads_per_worker, use_ray=True if args.ray else None)
    except (RuntimeError, ValueError, ConnectionError) as e:  # Ray missing for --address, no cluster there, no GPU
        fail(str(e))
    rows = report.rows
    n_ok = sum(r["result"] == "ok" for r in rows)
    n_skip = sum(r["result"] == "skipped" for r in rows)
    frames = sum(r["frames"] or 0 for r in rows if r["result"] == "ok")
    n_stop = sum(r["result"] == "interrupted" for r in rows)
    msg = (f"{len(rows)} sequences: {n_ok} tracked, {n_skip} skipped (finished earlier), {len(report.failed)} failed"
           + (f", {n_stop} not finished" if n_stop else "") + f"; {frames} multiframes in {report.wall_s:.1f} s")
    if frames and report.wall_s > 0:
        msg += f" ({frames / report.wall_s:.2f} fps overall)"
    print(msg + f" on {report.workers}")  # each failure was printed as it happened; summary.md lists them
    print(f"summary: {Path(args.out) / 'summary.md'}")
    if report.interrupted:
        print("interrupted: what finished is saved; run the same command again to do the rest", file=sys.stderr)
    return report.exit_code


if __name__ == "__main__":
    sys.exit(main())
