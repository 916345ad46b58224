"""taichand live-style tracker: frames in, one multiframe at a time; poses and a rerun recording out.

Sources (pick one):
  (none)                      the built-in synthetic sequence (the paper's Sec. 3.1 protocol)
  DATASET                     a dataset folder (see README, "Dataset format")
  VIDEO VIDEO ...             one video file per camera, with --calibration
  --live INDEX [INDEX ...]    live OpenCV cameras, with --calibration
  --realsense [SERIAL]        a live Intel RealSense camera: colour + depth aligned to it, the
                              intrinsics read from the device (pip install 'taichand[realsense]')
  --realsense-bag FILE        a RealSense .bag recording, played back

A dataset camera with a depth/ folder, the RealSense, and the synthetic source with --depth are
depth views: they are scored with BMVC 2011's depth discrepancy (docs/design.md, "Depth views").
One camera is a legal rig.

Examples:
  python -m apps.track                                    # synthetic demo -> recordings/synthetic.rrd
  python -m apps.track --views 1 --depth --init auto      # one synthetic RGB-D camera, found automatically
  python -m apps.track data/seq1 --out poses.jsonl --save recordings/seq1.rrd
  python -m apps.track --live 0 1 --calibration calib.json --connect
  python -m apps.track --realsense --connect
"""
from __future__ import annotations

import argparse
import contextlib
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

# Nothing here imports taichi at module level: its import prints a banner to stdout, which must
# not land in a --stdout stream (see main).

EXIT_BAD_INPUT = 2


#: The parts --calibrate-groups accepts: taichand.pose.PARTS, spelled out so that --help
#: needs no Taichi (tests/test_calibrate.py checks that they agree).
CALIBRATION_PARTS = ("palm", "thumb", "index", "middle", "ring", "little")


def build_parser() -> argparse.ArgumentParser:
    import rerun as rr

    p = argparse.ArgumentParser(prog="python -m apps.track", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("sources", nargs="*", help="a dataset folder, or one video file per camera (default: synthetic)")
    p.add_argument("--live", nargs="+", type=int, metavar="INDEX", help="live OpenCV camera indices, one per calibrated camera")
    p.add_argument("--realsense", nargs="?", const="", default=None, metavar="SERIAL",
                   help="live RealSense camera (optionally its serial number); needs pyrealsense2")
    p.add_argument("--realsense-bag", type=Path, default=None, metavar="FILE", help="a RealSense .bag recording to play back")
    p.add_argument("--rs-size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"),
                   help="RealSense colour / depth stream size (default 640 480)")
    p.add_argument("--calibration", type=Path, help="calibration.json for video files or live cameras")
    p.add_argument("--out", type=Path, help="pose file: one JSON object per multiframe (default: beside the recording)")
    p.add_argument("--arch", default=None, help="Taichi backend: auto, cpu, vulkan, cuda (default: $TAICHAND_ARCH or auto)")
    p.add_argument("--particles", type=int, default=None,
                   help=f"PSO particles per generation (default {RECORDED_BUDGET[0]} for a recorded source, "
                        f"{LIVE_BUDGET[0]} for live capture: --live, --realsense, --realtime; docs/results.md, 'Search budget')")
    p.add_argument("--generations", type=int, default=None,
                   help=f"PSO generations per multiframe (default {RECORDED_BUDGET[1]} recorded, {LIVE_BUDGET[1]} live)")
    p.add_argument("--tile", type=int, default=None,
                   help="tile edge in pixels (default 64; 32 is about 1.5x faster with one depth camera and "
                        "less accurate on hands the model did not draw: docs/results.md, \"Tile size for one depth camera\")")
    p.add_argument("--roi-margin", type=float, default=None, metavar="F",
                   help="padding of each view's region of interest around the hand, as a fraction of its box "
                        "(default: TrackerSettings.roi_margin)")
    p.add_argument("--finger-prior", type=float, default=None, metavar="W",
                   help="weight of the pull toward the last frame's finger angles, per seeing depth view and "
                        "rad^2 (colour views do not count): what keeps a finger no camera sees where it was last "
                        "seen (default: TrackerSettings.finger_prior; 0 = off, the paper's objective; 0.1 helped "
                        "the ring's depth camera and a Kinect-like camera's automatic starts, and hurt that camera "
                        "from its true first pose and short clips: docs/results.md)")
    p.add_argument("--thumb-recheck", type=int, default=None, metavar="N",
                   help="per tracked multiframe a depth view sees, N estimates with the thumb redrawn at random are "
                        "scored and the best replaces the estimate where it fits clearly better: what brings back a "
                        "thumb lost behind the palm (default: TrackerSettings.thumb_recheck, capped at --particles; "
                        "0 = off)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--init", default=None,
                   help="first-frame pose: a JSON file {'pose': [27]}, 'auto' (find the hand), or 'truth' (synthetic / "
                        "ground truth). Default: the dataset's init_pose.json, the truth for the synthetic sequence, else auto")
    p.add_argument("--frames", type=int, default=None, help="process at most this many multiframes")
    p.add_argument("--hand", type=Path, default=None, metavar="HAND_JSON",
                   help="track with this hand shape (a hand.json, e.g. from --calibrate; default: the average adult hand, fitted to "
                        "the data first with one or two depth cameras: --calibrate)")
    p.add_argument("--left-hand", action="store_true",
                   help="the hand is a left hand (the model mirrored; poses keep their meaning, docs/design.md section 3; "
                        "default: a right hand)")
    p.add_argument("--calibrate", type=int, default=None, metavar="N",
                   help="first fit the hand's shape to N multiframes of the source (every --calibrate-every-th of its "
                        "first frames; any poses), write it to --hand-out, then track the whole source with it; "
                        "0 = off (default: 10 for a recorded source of one or two "
                        "cameras, all with depth, and no --hand; off otherwise; docs/results.md 'Hand shape')")
    p.add_argument("--calibrate-every", type=int, default=3, metavar="K",
                   help="with --calibrate: use every K-th multiframe of the first N x K (default 3)")
    p.add_argument("--calibrate-rounds", type=int, default=3, metavar="R",
                   help="with --calibrate: shape / pose alternations (default 3)")
    p.add_argument("--calibrate-thumb-sweep", type=float, default=None, metavar="MM",
                   help="with --calibrate: first try the thumb's base on a 3 x 3 x 3 grid within +-MM, each with "
                        "the poses re-fitted from the thumb at rest (default: 10 with two cameras or more, 0 = off with one; "
                        "docs/design.md section 10)")
    p.add_argument("--calibrate-scale-sweep", type=float, default=0.0, metavar="F",
                   help="with --calibrate: first try the hand's global scale at 9 factors within 1 +- F (at most 0.4), "
                        "each with the poses re-fitted, and keep the best (default 0 = off)")
    p.add_argument("--calibrate-groups", nargs="+", default=None, metavar="PART", choices=CALIBRATION_PARTS,
                   help="with --calibrate / --refine: the parts whose dimensions are fitted, out of palm thumb index "
                        "middle ring little (default: all six; see --calibrate-thumb-seen)")
    p.add_argument("--calibrate-thumb-seen", type=float, default=0.0, metavar="SHARE",
                   help="with --calibrate and one camera: fit the thumb only if it makes at least this share of the "
                        "hand the camera shows (median over the calibration frames; 0.07 was tried, docs/design.md "
                        "section 10); default 0 = always fit it")
    p.add_argument("--calibrate-prior", type=float, default=None, metavar="W",
                   help="with --calibrate: a prior toward the starting hand; moving one dimension by its whole search "
                        "margin costs W per frame and view in the summed E (default: 0.05 with one camera, where the "
                        "frames leave the shape under-determined, 0 = none with more)")
    p.add_argument("--refine", action="store_true",
                   help="keep refining the hand's shape while tracking (taichand.calibrate.OnlineRefiner: a calibration "
                        "round on the last --refine-frames kept frames, every --refine-every-th tracked one, every "
                        "--refine-interval tracked frames; slow, off by default); the result goes to --hand-out")
    p.add_argument("--refine-every", type=int, default=3, metavar="K",
                   help="with --refine: keep every K-th tracked multiframe for the fit (default 3)")
    p.add_argument("--refine-frames", type=int, default=10, metavar="N",
                   help="with --refine: frames the shape is fitted on (default 10)")
    p.add_argument("--refine-interval", type=int, default=30, metavar="K",
                   help="with --refine: tracked frames between refinements (default 30)")
    p.add_argument("--hand-out", type=Path, default=None, metavar="HAND_JSON",
                   help="with --calibrate / --refine: where to write the fitted hand (default: beside the pose file, .hand.json)")
    p.add_argument("--views", type=int, default=4, help="synthetic source: number of cameras of the 8-camera ring (default 4)")
    p.add_argument("--noise", type=float, default=0.0, help="synthetic source: fraction of skin pixels flipped (default 0)")
    p.add_argument("--depth", action="store_true", help="synthetic source: every camera is an RGB-D camera (sensor model "
                   "of taichand.synth.DepthSensor)")
    p.add_argument("--depth-noise", type=float, default=1.0, help="synthetic source with --depth: scale of the depth "
                   "sensor's noise and dropouts (default 1; 0 = exact)")
    p.add_argument("--depth-view-edges", type=float, default=None, metavar="W",
                   help="weight of Eq. 4's edge term in depth views (default: ObjectiveSettings'; 0 drops it)")
    p.add_argument("--occlusion-margin", type=float, default=None, metavar="MM",
                   help="depth views: a rendered pixel behind the forearm (observed hand behind the hypothesis' "
                        "wrist) nearer by more than MM counts as hidden, not as a miss: a camera on the elbow's side "
                        "(default: ObjectiveSettings.occlusion_margin_mm, 40; 0 = off, BMVC 2011's D)")
    p.add_argument("--forearm-cut", choices=("hypothesis", "estimate", "off"), default=None,
                   help="how depth views keep the forearm out of the hand mask: 'hypothesis' (default): each "
                   "hypothesis drops the skin behind its own wrist; 'estimate': the skin behind the previous "
                   "estimate's wrist is dropped once per frame; 'off' (docs/design.md section 9)")
    p.add_argument("--forearm-margin", type=float, default=None, metavar="MM",
                   help="how far behind the wrist plane skin still counts as hand (default: DepthSettings')")
    p.add_argument("--band-margin", type=float, default=None, metavar="MM",
                   help="while tracking, a depth view's hand is what lies within the estimated hand's depth range "
                   "grown by this (default: DepthSettings': 60 mm by skin, 20 by depth alone)")
    p.add_argument("--segment", choices=("auto", "skin", "depth"), default=None,
                   help="what depth views find the hand in: 'skin': skin colour (or --mask files) within the depth "
                   "band; 'depth': the depth alone, no colour (gloves, skin tones or lighting the skin model misses); "
                   "the hand must then be the nearest thing in view when it is found; 'auto' (default): skin, unless "
                   "at the first frame or a re-initialization the skin map misses the hand-sized nearest surface "
                   "(docs/design.md section 9)")
    p.add_argument("--depth-offset", type=int, nargs=2, default=None, metavar=("DX", "DY"),
                   help="the depth maps lie DX, DY whole pixels right / down of their colour images (a misregistered "
                   "camera): move them back before tracking; apps.track says when the first frames suggest it")
    p.add_argument("--depth-scale", type=float, default=None, metavar="S",
                   help="multiply every depth map by S before tracking, for depth stored in another unit than "
                   "millimetres (0.1 for tenths of a millimetre, as a RealSense D405 counts); apps.track says when the "
                   "first frame's hand looks the wrong size at its depth")
    p.add_argument("--depth-erode", type=int, default=None, metavar="PX",
                   help="while depth views find the hand by depth alone, erode its mask by PX pixels: for a stereo "
                   "camera whose depth edges spread outwards (default 0; docs/results.md 'Depth artefacts of real sensors')")
    p.add_argument("--image-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"), help="synthetic image size")
    p.add_argument("--realtime", action="store_true", help="pace to the source frame rate; frames that arrive while "
                   "the tracker is busy are dropped (and counted)")
    p.add_argument("--fps", type=float, default=None, help="source frame rate for --realtime (default: the source's, or 30)")
    p.add_argument("--log-every", type=int, default=1, help="log images and tiles every N frames (scalars always)")
    p.add_argument("--raw-images", action="store_true", help="log camera images and tiles uncompressed (default: JPEG "
                   "colour frames, PNG masks and tiles; depth is always lossless uint16) and full-frame depth maps whole")
    p.add_argument("--depth-preview-width", type=int, default=160, metavar="PX",
                   help="full-frame depth maps are logged decimated to at most this width (default 160: they show the "
                   "scene; the hand's depth is in the depth tiles and the point cloud at full detail)")
    p.add_argument("--smooth", type=float, default=None, metavar="SIGMA",
                   help="smooth the reported poses over time: local polynomial fits over a Gaussian window of SIGMA "
                        "multiframes, each pose written --smooth-lag frames late (default: 1.0 for a recorded source, "
                        "0 = off for live cameras; docs/results.md 'Smoothed output'); the recording shows both")
    p.add_argument("--smooth-lag", type=int, default=None, metavar="N",
                   help="how many later multiframes a smoothed pose waits for (default: SmoothingSettings.lag_frames, 3)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    rr.script_add_args(p)
    return p


def fail(msg: str) -> None:
    print(f"error: {msg}", file=sys.stderr)
    raise SystemExit(EXIT_BAD_INPUT)


def open_source(args, model):
    """-> (rig, iterable of Multiframe or SyntheticFrame, n_frames, truth poses or keypoints, init pose, fps, name)."""
    from taichand.camera import CameraRig
    from taichand.io import CaptureSource, Dataset

    if args.realsense is not None or args.realsense_bag is not None:
        from taichand.realsense import RealSenseSource

        if args.realsense_bag is not None and not args.realsense_bag.is_file():
            fail(f"--realsense-bag: file not found: {args.realsense_bag}")
        src = RealSenseSource(serial=args.realsense or None, width=args.rs_size[0], height=args.rs_size[1],
                              playback=args.realsense_bag)
        return src.rig, src, src.num_frames, None, None, src.fps, "realsense"
    if args.live:
        if args.calibration is None:
            fail("--live needs --calibration")
        rig = CameraRig.load(args.calibration)
        src = CaptureSource(rig, args.live, live=True)
        return rig, src, None, None, None, src.fps, "live"
    if len(args.sources) == 1 and Path(args.sources[0]).is_dir():
        ds = Dataset(args.sources[0])
        return ds.rig, ds, len(ds), ds.groundtruth, ds.init_pose, ds.fps, Path(args.sources[0]).name
    if args.sources:
        for s in args.sources:
            if not Path(s).exists():
                fail(f"source not found: {s}")
        if args.calibration is None:
            fail("video files need --calibration")
        rig = CameraRig.load(args.calibration)
        src = CaptureSource(rig, args.sources)
        return rig, src, len(src), None, None, src.fps, Path(args.sources[0]).stem
    from taichand.synth import SyntheticSequence, default_rig

    if not 1 <= args.views <= 8:
        fail(f"--views must be between 1 and 8, got {args.views}")
    if not 0 <= args.noise < 1:
        fail(f"--noise must be in [0, 1), got {args.noise}")
    if not args.depth_noise >= 0:
        fail(f"--depth-noise must be >= 0, got {args.depth_noise}")
    rig = default_rig(args.views, *args.image_size)
    sensor = None
    if args.depth:
        from taichand.synth import DepthSensor

        sensor = DepthSensor(noise_scale=args.depth_noise)
    seq = SyntheticSequence(model, rig, num_frames=360, noise=args.noise, seed=args.seed, depth=sensor)
    return rig, seq, len(seq), {"poses": seq.poses}, seq.poses[0], 30.0, "synthetic"


def depth_views(args, source) -> int:
    """How many of the source's cameras deliver depth (a RealSense and ``--depth`` all of them)."""
    if args.realsense is not None or args.realsense_bag is not None:
        return 1
    if hasattr(source, "depth_cameras"):  # a dataset folder
        return len(source.depth_cameras)
    if getattr(source, "depth", None) is not None:  # the synthetic sequence with --depth
        return len(source.rig) if source.depth_views is None else len(source.depth_views)
    return 0


def read_init(arg, default_init, truth):
    from taichand.io import resolve_init

    try:
        return resolve_init(arg, default_init, truth)
    except ValueError as e:
        fail(str(e))


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "stdout", False):
        # rerun's --stdout streams the recording on file descriptor 1: anything else printed there
        # corrupts it. Python-level prints (ours, the summary, Taichi's import banner and its
        # "Starting on arch" line) go to stderr instead; rerun's sink writes to the descriptor itself.
        with contextlib.redirect_stdout(sys.stderr):
            return _main(args)
    return _main(args)


def _main(args) -> int:
    for name in ("particles", "generations", "tile", "log_every", "depth_preview_width"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            fail(f"--{name.replace('_', '-')} must be >= 1")
    if args.frames is not None and args.frames < 1:
        fail("--frames must be >= 1")
    if args.seed < 0:
        fail(f"--seed must be >= 0, got {args.seed}")
    try:
        return run(args)
    except SystemExit:
        raise
    except (ValueError, FileNotFoundError, IndexError) as e:  # bad input found while reading
        fail(str(e))
    except KeyboardInterrupt:
        print("interrupted: what was processed is saved", file=sys.stderr)
        return 130


def groups_setting(args) -> dict:
    """--calibrate-groups as CalibrationSettings keywords (none: the library's default)."""
    return {} if args.calibrate_groups is None else {"groups": tuple(args.calibrate_groups)}


def calibration_settings(args):
    """--calibrate-*'s CalibrationSettings, or the one-line error naming the bad option."""
    from taichand.calibrate import CalibrationSettings

    try:
        return CalibrationSettings(rounds=args.calibrate_rounds, every=args.calibrate_every, seed=args.seed,
                                   scale_sweep=args.calibrate_scale_sweep,
                                   thumb_seen_share=args.calibrate_thumb_seen, shape_prior=args.calibrate_prior,
                                   **groups_setting(args),
                                   **({} if args.calibrate_thumb_sweep is None else {"thumb_sweep_mm": args.calibrate_thumb_sweep}))
    except ValueError as e:  # e.g. a sweep beyond the search box
        fail(f"--calibrate-thumb-sweep / --calibrate-scale-sweep / --calibrate-groups / --calibrate-thumb-seen / "
             f"--calibrate-prior: {e}")


#: Said for a recorded rig that is not calibrated by default (docs/results.md, "Hand shape",
#: "Calibration by default with depth cameras").
COLOUR_CALIBRATION_HINT = (
    "note: tracking with the average hand; a hand of other proportions tracks better with --calibrate 10 (five "
    "random hands from 8 / 2 colour views: 2.38 / 6.15 mm against 9.93 / 12.72 uncalibrated), which first takes "
    "minutes here (9-10 for four colour views on one CPU thread)")


#: (particles, generations) when --particles / --generations are not given. A recorded source
#: gets BMVC 2011's 64 x 25, the budget of every figure in docs/results.md; live capture 32 x 20, which
#: keeps up better. Measured (docs/results.md, "Search budget"): one Kinect-like depth camera with the
#: arm, four hands, automatic start, 32 x 20 against 64 x 25: 16.11 against 10.10 mm.
RECORDED_BUDGET = (64, 25)
LIVE_BUDGET = (32, 20)


def live_capture(args) -> bool:
    """Whether the source is a live camera (``--live``, ``--realsense``), not a recording."""
    return bool(args.live) or args.realsense is not None


def smoothing_settings(args):
    """The reported poses' smoothing: --smooth / --smooth-lag, else on for a recorded source and
    off for a live camera (it reports each pose lag_frames late)."""
    from taichand.smoothing import SmoothingSettings

    default = SmoothingSettings()
    sigma = args.smooth if args.smooth is not None else (0.0 if live_capture(args) else default.sigma_frames)
    lag = args.smooth_lag if args.smooth_lag is not None else default.lag_frames
    try:
        return SmoothingSettings(sigma_frames=sigma, lag_frames=lag)
    except ValueError as e:
        fail(f"--smooth / --smooth-lag: {e}")


def search_budget(args) -> tuple[int, int]:
    """(particles, generations): those asked for, else the live (live capture, or a recording
    paced by --realtime) or the recorded default."""
    p, g = LIVE_BUDGET if live_capture(args) or args.realtime else RECORDED_BUDGET
    return (p if args.particles is None else args.particles, g if args.generations is None else args.generations)


def auto_calibrate(args, rig, source, n_frames) -> tuple[int, bool]:
    """-> (N multiframes to calibrate on, 0 = none; whether a failed calibration ends the run).

    ``--calibrate N`` is asked for and must work. Without it, a recorded source (a dataset, video
    files, the synthetic sequence) gets :func:`taichand.calibrate.default_calibration_frames`: a
    rig of one or two cameras, all with depth, and no ``--hand`` is calibrated, unless the source
    is too short for N x K multiframes. A live camera (``--live``, ``--realsense``) is not."""
    from taichand.calibrate import AUTO_CALIBRATE_FRAMES, default_calibration_frames

    if args.calibrate is not None:
        return args.calibrate, True
    if live_capture(args):
        return 0, False
    n = default_calibration_frames(len(rig), depth_views(args, source), args.hand is not None)
    if not n:
        # a user's recording (not the synthetic average hand), long enough for a calibration
        if args.hand is None and args.sources and (n_frames or 0) >= AUTO_CALIBRATE_FRAMES * args.calibrate_every:
            print(COLOUR_CALIBRATION_HINT, file=sys.stderr)
        return 0, False
    want = n * args.calibrate_every
    if n_frames is None or n_frames < want:
        why = ("its number of multiframes is not known" if n_frames is None
               else f"the source has {n_frames} multiframe(s), fewer than the {want} it takes")
        print(f"note: with depth cameras the hand's shape is calibrated by default, but {why}; tracking with the "
              f"average hand (--calibrate {n} asks for it anyway)", file=sys.stderr)
        return 0, False
    print(f"depth cameras: first fitting the hand's shape to {n} of the first {want} multiframes (the default "
          "here; --calibrate 0 tracks with the average hand, --hand FILE with a saved one)", file=sys.stderr)
    return n, False


def calibrate_first(n, required, args, cal_settings, frames_in, n_frames, tracker, init_pose, logger, recorder,
                    hand_out):
    """--calibrate N: read the first N x K multiframes, fit the hand's shape to every K-th, save it,
    and switch the tracker, logger and recorder to it. Returns (the frames to track: those read
    then the rest, the calibrated model). Where the fit fails (too few frames tracked) it ends the
    run if ``required``, else it says so and tracking goes on with the starting hand."""
    import itertools

    from tqdm import tqdm

    from taichand.calibrate import calibrate_tracker
    from taichand.synth import SyntheticFrame

    want = n * args.calibrate_every
    if n_frames is not None:
        want = min(want, n_frames)
    clip_items = list(itertools.islice(frames_in, want))
    if len(clip_items) < 2:
        fail(f"--calibrate: the source has only {len(clip_items)} multiframe(s)")
    observations = [item.observations if isinstance(item, SyntheticFrame)
                    else tracker.observe(item.images, item.masks, item.edges, depths=item.depths) for item in clip_items]
    try:
        result = calibrate_tracker(tracker, observations, init_pose, cal_settings, progress=tqdm.write)
    except ValueError as e:
        if required:
            fail(f"--calibrate: {e}")
        print(f"warning: the hand's shape could not be calibrated ({e}); tracking with the starting hand",
              file=sys.stderr)
        return itertools.chain(clip_items, frames_in), tracker.model
    result.shape.save(hand_out)
    model = tracker.model
    recorder.set_model(model)
    logger.log_calibration(result, model, Path(hand_out).read_text())
    print(f"calibrated the hand on {len(result.frames)} multiframes in {result.seconds:.1f} s "
          f"(summed E {result.initial_E:.1f} -> {result.history[-1]['E_after_poses']:.1f}): {hand_out}")
    if len(tracker.rig) == 1:
        tqdm.write(ONE_CAMERA_CALIBRATION_NOTE, file=sys.stderr)
    return itertools.chain(clip_items, frames_in), model


#: Said after --calibrate with one camera (docs/results.md, "Hand shape", "A prior toward the starting hand").
ONE_CAMERA_CALIBRATION_NOTE = (
    "note: calibrated from one camera, which sees little of the thumb and of the hand's far side, so the fit is held "
    "toward the average hand where the frames leave it open (--calibrate-prior): on twelve Kinect-like hands of other "
    "proportions it tracked better than the average hand on eleven and 0.3 mm worse on one, on average-sized hands "
    "about as well (6.50 against 6.53 mm over nine runs); the thumb stays the least sure part; compare with "
    "--calibrate 0, or calibrate from several views")


def run(args) -> int:
    import rerun as rr
    from tqdm import tqdm

    import taichand
    from taichand.hand import HandModel
    from taichand.io import PoseWriter, check_start_in_view
    from taichand.metrics import frame_point_errors, points_label, unseen_fingers_note
    from taichand.smoothing import PoseSmoother
    from taichand.synth import SyntheticFrame
    from taichand.tracker import LOST, Tracker, TrackerSettings
    from taichand.viz import FrameRecorder, RerunLogger, blueprint, prefer_file_batching

    try:
        arch = taichand.init(args.arch)
    except (ValueError, taichand.BackendUnavailable) as e:
        fail(str(e))
    from taichand.shape import HandShape

    try:
        side = "left" if args.left_hand else "right"
        model = HandModel(side=side) if args.hand is None else HandModel(shape=HandShape.load(args.hand), side=side)
    except ValueError as e:
        fail(str(e))
    if args.calibrate is not None and not ((args.calibrate == 0 or args.calibrate >= 2) and args.calibrate_every >= 1
                                           and args.calibrate_rounds >= 1):
        fail("--calibrate needs N >= 2 frames (or 0: off), --calibrate-every >= 1 and --calibrate-rounds >= 1")
    # checked before anything is opened or written
    cal_settings = calibration_settings(args)
    rig, source, n_frames, truth, default_init, src_fps, name = open_source(args, model)
    init_pose = read_init(args.init, default_init, truth)
    check_start_in_view(rig, init_pose, f"the start pose ({'init_pose.json' if args.init is None else '--init ' + args.init})")
    if args.frames is not None:
        n_frames = min(n_frames, args.frames) if n_frames else args.frames
    calibrate_n, calibrate_required = auto_calibrate(args, rig, source, n_frames)

    if not (args.save or args.connect or args.serve or getattr(args, "stdout", False) or args.headless):
        args.save = str(Path("recordings") / f"{name}.rrd")
    if args.save:
        Path(args.save).parent.mkdir(parents=True, exist_ok=True)
    out = args.out or (Path(args.save).with_suffix(".jsonl") if args.save else Path("recordings") / f"{name}.jsonl")

    from dataclasses import replace

    if args.tile is None:
        args.tile = TrackerSettings.tile
    args.particles, args.generations = search_budget(args)
    settings = TrackerSettings(particles=args.particles, generations=args.generations, tile=args.tile, seed=args.seed)
    if args.roi_margin is not None:
        if not (math.isfinite(args.roi_margin) and 0 <= args.roi_margin <= 2):
            fail(f"--roi-margin must be a number in [0, 2], got {args.roi_margin}")
        settings = replace(settings, roi_margin=float(args.roi_margin))
    if args.finger_prior is not None:
        if not (math.isfinite(args.finger_prior) and args.finger_prior >= 0):
            fail(f"--finger-prior must be a finite number >= 0, got {args.finger_prior}")
        settings = replace(settings, finger_prior=float(args.finger_prior))
    if args.thumb_recheck is not None:
        if args.thumb_recheck < 0:
            fail(f"--thumb-recheck must be a whole number >= 0, got {args.thumb_recheck}")
        settings = replace(settings, thumb_recheck=int(args.thumb_recheck))
    if args.depth_view_edges is not None:
        if not args.depth_view_edges >= 0:
            fail(f"--depth-view-edges must be >= 0, got {args.depth_view_edges}")
        settings = replace(settings, objective=replace(settings.objective, depth_view_edges=args.depth_view_edges))
    if args.occlusion_margin is not None:
        if not (math.isfinite(args.occlusion_margin) and args.occlusion_margin >= 0):
            fail(f"--occlusion-margin must be a number >= 0, got {args.occlusion_margin}")
        settings = replace(settings, objective=replace(settings.objective, occlusion_margin_mm=args.occlusion_margin))
    if args.forearm_margin is not None and not (math.isfinite(args.forearm_margin) and args.forearm_margin >= 0):
        fail(f"--forearm-margin must be a number >= 0, got {args.forearm_margin}")
    if args.band_margin is not None and not (math.isfinite(args.band_margin) and args.band_margin >= 0):
        fail(f"--band-margin must be a number >= 0, got {args.band_margin}")
    if args.depth_scale is not None and not (math.isfinite(args.depth_scale) and args.depth_scale > 0):
        fail(f"--depth-scale must be a number > 0, got {args.depth_scale}")
    if args.depth_erode is not None and args.depth_erode < 0:
        fail(f"--depth-erode must be a whole number >= 0, got {args.depth_erode}")
    if args.segment == "depth" and depth_views(args, source) == 0:
        fail("--segment depth needs a camera with depth (a dataset's <camera>/depth/, --depth for the synthetic "
             "sequence, or --realsense); this source has none")
    cut = {k: v for k, v in (("forearm_cut", args.forearm_cut), ("forearm_margin_mm", args.forearm_margin),
                             ("segment", args.segment), ("band_margin_mm", args.band_margin),
                             ("depth_erode_px", args.depth_erode)) if v is not None}
    if cut:
        settings = replace(settings, depth=replace(settings.depth, **cut))
    tracker = Tracker(model, rig, settings, init_pose=init_pose)
    smoothing = smoothing_settings(args)

    if args.save and not (args.connect or args.serve or getattr(args, "stdout", False)):
        prefer_file_batching()
    rec = rr.script_setup(args, "taichand_track", default_blueprint=blueprint(rig))
    logger = RerunLogger(model, rig, rec, raw_images=args.raw_images, depth_clamp_mm=settings.objective.depth_clamp_mm,
                         depth_preview_width=args.depth_preview_width)
    logger.log_rig()
    recorder = FrameRecorder(logger, model, tracker, args.log_every)
    rr.log("world", rr.AnyValues(arch=arch, particles=args.particles, generations=args.generations, tile=args.tile),
           static=True, recording=rec)

    frames_in = iter(source)
    if args.depth_scale is not None:
        frames_in = rescaled(frames_in, args.depth_scale)
    if args.depth_offset is not None:
        frames_in = registered(frames_in, *args.depth_offset)
    hand_out = args.hand_out or Path(out).with_suffix(".hand.json")  # --calibrate's and --refine's hand
    if calibrate_n:
        frames_in, model = calibrate_first(calibrate_n, calibrate_required, args, cal_settings, frames_in, n_frames,
                                           tracker, init_pose, logger, recorder, hand_out)

    refiner = None
    if args.refine:
        from taichand.calibrate import CalibrationSettings, OnlineRefiner, RefineSettings

        try:
            refine = RefineSettings(every=args.refine_every, frames=args.refine_frames, interval=args.refine_interval,
                                    calibration=CalibrationSettings(rounds=1, seed=args.seed, **groups_setting(args)))
        except ValueError as e:
            fail(f"--refine: {e}")
        refiner = OnlineRefiner(tracker, refine)
    fps_src = args.fps or src_fps or 30.0
    dropped, point_errors, point_names, done, first, no_skin = 0, [], None, 0, None, 0
    statuses = Counter()
    unseen, tip_errors = [], []  # per scored multiframe: fingers showing no tile pixel; their tips' errors
    empty_depth = Counter()  # per camera, multiframes whose depth map had no measurement
    by_depth = tracker.by_depth
    offsets_unchecked = args.depth_offset is None  # look once, on the first frame with skin and depth
    scale_unchecked = True  # the same for the depth's unit (after --depth-scale, if given)
    # A recorded source's first multiframe is also tracked with the other hand's model (not live:
    # it costs a frame, or a search from the automatic start)
    side_unchecked = bool(args.sources) and not args.realtime
    t_run = time.perf_counter()
    bar = tqdm(total=n_frames, unit="frame", disable=args.no_progress, dynamic_ncols=True, desc=f"tracking [{arch}]")
    writer = PoseWriter(out)
    smoother = PoseSmoother(model, smoothing)
    source_index, reported_errors = {}, []  # tracker frame -> source frame; errors of the poses written

    def report(estimates) -> None:
        for r in estimates:
            writer.write(r)
            _, err_r, _ = frame_point_errors(smoother.model, r, truth, source_index.pop(r.frame))
            if err_r is not None:
                reported_errors.append(err_r)
            if r.smoothed:
                recorder.log_smoothed(r, None if err_r is None else float(err_r.mean()))
    try:
        for item in frames_in:
            n = item.index
            if n_frames is not None and n >= n_frames:
                break
            if first is None:
                first = n
            if args.realtime:
                due = t_run + (n - first) / fps_src  # from the first tracked frame (calibration read some before)
                now = time.perf_counter()
                if now > due + 1.0 / fps_src:  # this frame's slot has passed while we were busy
                    dropped += 1
                    bar.update(1)
                    continue
                if now < due:
                    time.sleep(due - now)
            t0 = time.perf_counter()
            if isinstance(item, SyntheticFrame):
                est = tracker.step(item.observations)
                images = [o.skin * 255 for o in item.observations]
            else:
                est = tracker.track(item.images, item.masks, item.edges, item.depths)
                images = item.images if item.images is not None else item.masks
                # a depth map the observation dropped had no measurement (cues.observe)
                for c, z, o in zip(rig, item.depths or (), tracker.last_observations):
                    if z is not None and o.depth is None:
                        if not empty_depth[c.name]:
                            tqdm.write(f"note: camera {c.name!r}: frame {n}'s depth map has no measurement (all 0); "
                                       "such frames are tracked as colour views", file=sys.stderr)
                        empty_depth[c.name] += 1
            if refiner is not None and refiner.update(tracker.last_observations, est) is not None:
                model = tracker.model
                smoother.set_model(model)
                recorder.set_model(model)
                model.shape.save(hand_out)  # the latest, should the run fail
            dt = time.perf_counter() - t0
            if tracker.by_depth and not by_depth and tracker.settings.depth.segment == "auto":
                tqdm.write(f"note: frame {n}: the skin map misses the hand that the depth camera sees (a glove, a "
                           "skin tone or lighting the skin model misses): segmenting by depth alone "
                           "(--segment skin keeps skin)", file=sys.stderr)
            by_depth = tracker.by_depth
            if offsets_unchecked and not tracker.by_depth:
                offsets_unchecked = not report_registration(tracker)
            if scale_unchecked and not tracker.by_depth:
                scale_unchecked = not report_depth_scale(tracker, args.depth_scale)
            if side_unchecked and est.score is not None:
                side_unchecked = False
                report_hand_side(tracker, est, init_pose)
            no_skin = no_skin + 1 if skinless(tracker) else 0
            if no_skin == NO_SKIN_HINT_FRAMES:
                if any(o.depth is not None for o in tracker.last_observations):
                    tqdm.write(f"note: {no_skin} multiframes in a row without skin in any view while a depth camera "
                               "sees the scene; for a gloved hand, unusual lighting or a hand that is not "
                               "skin-coloured, try --segment depth (the hand found by depth alone)", file=sys.stderr)
                else:
                    tqdm.write(f"note: {no_skin} multiframes in a row without skin in any view; if the hand is in "
                               "view, its colour lies outside the skin box (a glove, coloured light, skin much "
                               "darker or paler than the box takes in shadow): give its masks in the dataset's "
                               "mask/ folders, or add a depth camera", file=sys.stderr)
            truth_kp, point_err, point_names = frame_point_errors(model, est, truth, n)
            err = None if point_err is None else float(point_err.mean())
            if point_err is not None:
                point_errors.append(point_err)
            source_index[est.frame] = n
            report(smoother.push(est, n))
            statuses[est.status] += 1
            if est.part_pixels is not None:
                unseen.append(est.part_pixels[1:] == 0)
                if point_err is not None:
                    tip_errors.append(point_err[:5])
            depths = [o.depth for o in item.observations] if isinstance(item, SyntheticFrame) else item.depths
            recorder.log_frame(est, images, depths, truth_kp, err, 1.0 / dt if dt > 0 else None)
            done += 1
            post = {"fps": f"{1.0 / dt:.1f}", "status": est.status}
            if err is not None:
                post["err_mm"] = f"{err:.1f}"
            bar.set_postfix(post)
            bar.update(1)
        report(smoother.flush())
    finally:
        for r in smoother.flush():  # a run that failed still writes every pose it tracked
            writer.write(r)
        bar.close()
        writer.close()
        rr.script_teardown(args)
        # Close the sink so the file gets its footer even when the process goes on (or failed).
        rec.flush()
        rec.disconnect()
    wall = time.perf_counter() - t_run
    msg = f"{done} multiframes in {wall:.1f} s ({done / wall:.2f} fps) on {arch}"
    if reported_errors:
        per_point = ", ".join(f"{name} {e:.1f}" for name, e in zip(point_names, np.mean(reported_errors, axis=0)))
        msg += (f"; mean error {np.mean(reported_errors):.2f} mm"
                + (f" smoothed ({np.mean(point_errors):.2f} as tracked)" if smoothing.on else "")
                + f" ({points_label(point_names)}: {per_point})")
    if statuses[LOST]:
        msg += f"; lost on {statuses[LOST]} of {done}" + (" (their error is the last pose's)" if point_errors else "")
    note = unseen_fingers_note(unseen, tip_errors if len(tip_errors) == len(unseen) else None) if unseen else None
    if note:
        msg += f"; {note}"
    if empty_depth:
        msg += "; depth maps without a measurement: " + ", ".join(f"{k} {v}" for k, v in empty_depth.items())
    if args.realtime:
        msg += f"; dropped {dropped} frames"
    if refiner is not None:
        refiner.shape.save(hand_out)
        msg += (f"; shape refined {refiner.changes} of {refiner.steps} times ({refiner.seconds:.1f} s of it): "
                f"{hand_out}")
    print(msg)
    if done and statuses[LOST] == done:
        print("warning: the hand was never found: every multiframe is lost (is the hand in view, do the cameras' "
              "calibration and the images agree, and does the skin / depth segmentation see it?)", file=sys.stderr)
    print(f"poses: {out}" + (f"; recording: {args.save}" if args.save else ""))
    return 0


def with_depths(frames, transform):
    """The source's multiframes with ``transform`` (a multiframe's list of depth maps, None for a
    view without depth -> the same list changed) applied to each one's depth maps."""
    from taichand.synth import SyntheticFrame

    for item in frames:
        if isinstance(item, SyntheticFrame):
            changed = transform([o.depth for o in item.observations])
            item = item._replace(observations=[o._replace(depth=d) for o, d in zip(item.observations, changed)])
        elif item.depths is not None:
            item = item._replace(depths=transform(item.depths))
        yield item


def registered(frames, dx: int, dy: int):
    """The source's multiframes with every depth map moved back by (dx, dy) whole pixels
    (--depth-offset: the depth lies dx right, dy down of its colour image)."""
    from taichand.cues import register_depths

    return with_depths(frames, lambda depths: register_depths(depths, (dx, dy)))


def rescaled(frames, scale: float):
    """The source's multiframes with every depth map times ``scale`` (--depth-scale)."""
    from taichand.cues import scale_depths

    return with_depths(frames, lambda depths: scale_depths(depths, scale))


#: The first frame's skin blob measuring more than this many times the hand's size at its depth
#: (or less than its inverse), apps.track says the depth may be in another unit. A hand with
#: the forearm in view measures 0.9-1.5 on the synthetic Kinect-like camera at 0.4-1.5 m.
DEPTH_SIZE_RATIO = 3.0


def report_depth_scale(tracker, given: float | None = None) -> bool:
    """Looks, on the tracker's last multiframe, whether a depth view's skin blob has a hand's size
    at its measured depth (taichand.cues.depth_size_ratio); when it is DEPTH_SIZE_RATIO or more
    times off, says so with the --depth-scale that would bring it to size (``given``: the
    --depth-scale the maps were already multiplied by). Returns whether a depth view with skin was
    there to look at."""
    from tqdm import tqdm

    from taichand.cues import depth_size_ratio

    looked = False
    area = tracker.model.outline_area_mm2()
    for cam, o in zip(tracker.rig, tracker.last_observations or []):
        if o.depth is None:
            continue
        r = depth_size_ratio(o.skin, o.depth, cam, area)
        if r is None:
            continue
        looked = True
        if not 1.0 / DEPTH_SIZE_RATIO < r < DEPTH_SIZE_RATIO:
            scale = 10.0 ** -round(float(np.log10(r))) * (1.0 if given is None else given)
            read = "read as millimetres" if given is None else f"read as millimetres after --depth-scale {given:g}"
            tqdm.write(f"note: camera {cam.name!r}: the skin blob measures {r:.1f} times a hand's size at the depth "
                       f"its depth map gives ({read}); if that depth is in another unit, --depth-scale "
                       f"{scale:g} converts it", file=sys.stderr)
    return looked


def report_hand_side(tracker, est, init_pose) -> None:
    """Says when the tracker's last multiframe fits the other hand's model better
    (:func:`taichand.tracker.other_side_fits_better`), with the flag that would track that hand."""
    from tqdm import tqdm

    from taichand.tracker import other_side_fits_better

    other, e, better = other_side_fits_better(tracker, est.score, init_pose)
    if better:
        flag = "--left-hand" if other == "left" else "no --left-hand"
        tqdm.write(f"note: the first multiframe fits a {other} hand better than the {tracker.model.side} one it is "
                   f"tracked as (E {e:.2f} against {est.score:.2f}): if this is a {other} hand, run with {flag}",
                   file=sys.stderr)


#: A depth view's skin and depth overlap better by at least this much (intersection over union)
#: moved by a whole-pixel offset: apps.track says the camera may be misregistered.
REGISTRATION_GAIN = 0.01


def report_registration(tracker) -> bool:
    """Looks, on the tracker's last multiframe, whether a depth view's depth lies off its colour
    (taichand.cues.registration_offset) and says so with the --depth-offset that would correct it.
    Returns whether a depth view with skin was there to look at."""
    from tqdm import tqdm

    from taichand.cues import registration_offset

    looked = False
    for cam, o in zip(tracker.rig, tracker.last_observations or []):
        if o.depth is None:
            continue
        r = registration_offset(o.skin, o.depth)
        if r is None:
            continue
        looked = True
        dx, dy, as_is, best = r
        if (dx or dy) and best - as_is >= REGISTRATION_GAIN:
            tqdm.write(f"note: camera {cam.name!r}: its depth looks {dx}, {dy} px off its colour image (skin and depth "
                       f"overlap {as_is:.2f} as they are, {best:.2f} moved back); if its depth is misregistered, "
                       f"--depth-offset {dx} {dy} moves it back", file=sys.stderr)
    return looked


#: After this many multiframes in a row without skin, apps.track says once what could find the
#: hand (--segment depth where a depth camera sees, masks where none does).
NO_SKIN_HINT_FRAMES = 30


def skinless(tracker) -> bool:
    """Whether the tracker's last multiframe had no skin in any view while it segments by skin
    (where --segment depth, or masks, could have found the hand)."""
    obs = tracker.last_observations or []
    return bool(obs) and not tracker.by_depth and not any(o.skin.any() for o in obs)


if __name__ == "__main__":
    sys.exit(main())
