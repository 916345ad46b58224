"""Write the synthetic sequence (paper Sec. 3.1) as a dataset folder the tracker can read.

Per camera: shaded skin-coloured RGB frames over a textured background, and (unless --rgb-only)
the exact skin masks and rendered edge maps; with --depth, 16-bit depth maps (mm of z, 0 = no
measurement) from the sensor model of taichand.synth.DepthSensor (noise growing with z^2, 1 mm
steps, dropouts at depth jumps and at random, a wall behind the hand); plus calibration.json,
groundtruth.json (poses) and init_pose.json (the true first pose). With --hand, the hand has
another shape than the tracker's default (a hand.json, or a random one): groundtruth.json then
also holds the true keypoints and reference points, and hand_true.json the shape.

Examples:
  python -m apps.synth out/synth8 --views 8 --frames 360
  python -m apps.track out/synth8
  python -m apps.synth out/rgbd1 --views 1 --depth          # one RGB-D camera
  python -m apps.synth out/rgbd2 --views 2 --depth --depth-noise 0   # two, noise-free depth
  python -m apps.synth out/hand3 --hand random --seed 3   # a hand of other proportions
  python -m apps.synth out/pair --rig pair --depth        # a short-baseline RGB-D pair
  python -m apps.synth out/kinect --rig kinect --depth --hand random --seed 2
  python -m apps.synth out/ego --rig kinect --camera 650 270 25 --depth --forearm   # from the elbow's side
  python -m apps.synth out/arm --views 4 --forearm --rgb-only   # with an arm, skin detected from RGB
  python -m apps.synth out/dark --rig kinect --depth --rgb-only --skin-tone monk9   # a darker hand
  python -m apps.synth out/other --rig kinect --depth --forearm --renderer capsules   # a hand not made of the
                                                                                      # tracker's quadrics
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from apps import file_in_the_way

#: taichand.synth.RENDERERS (kept here so --help does not import Taichi; a test checks they agree),
#: for every app's --renderer.
RENDERERS = ("quadrics", "capsules")

#: taichand.synth.RIG_PRESETS' names (kept here so --help does not import Taichi; a test checks they agree)
RIG_PRESETS = {"ring": "the paper-like 8-camera ring (default; --views picks complementary ones)",
               "pair": "two cameras 120 mm apart, 600 mm above the back of the hand, parallel axes",
               "kinect": "one 640 x 480 camera with Kinect-like intrinsics (fx = 525 px), 650 mm away"}


def build_parser():
    p = argparse.ArgumentParser(prog="python -m apps.synth", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="dataset folder to write")
    p.add_argument("--rig", default="ring", metavar="ring|pair|kinect|FILE",
                   help="the cameras: " + "; ".join(f"'{k}': {v}" for k, v in RIG_PRESETS.items())
                        + "; or a calibration.json (one image size for all cameras)")
    p.add_argument("--camera", type=float, nargs=3, default=None, metavar=("DIST", "AZ", "EL"),
                   help="with --rig kinect: where the camera sits, looking at the hand: DIST mm from the palm "
                        "centre, AZ degrees about the vertical from the little finger's side (90: the fingertips', "
                        "180: the thumb's, 270: the elbow's) and EL degrees up (90: above the back of the hand); "
                        "default 650 0 25 (the ring's camera 0)")
    p.add_argument("--views", type=int, default=None,
                   help="with --rig ring: cameras of the 8-camera ring, chosen complementary (default 8)")
    p.add_argument("--frames", type=int, default=360, help="number of multiframes (default 360)")
    p.add_argument("--speed", type=int, default=1, metavar="K",
                   help="every K-th pose of the motion: K times faster per frame (a quicker hand or a slower camera; "
                        "default 1)")
    p.add_argument("--sweep", type=float, nargs=2, default=None, metavar=("MM", "PERIOD"),
                   help="the hand also travels a figure of eight: MM along world x and MM/2 in z, once per PERIOD "
                        "frames (peak speed about 2 pi MM / PERIOD mm per frame; default: no sweep)")
    p.add_argument("--noise", type=float, default=0.0, help="fraction of skin-mask pixels flipped (edges: a third)")
    p.add_argument("--image-size", type=int, nargs=2, default=None, metavar=("W", "H"),
                   help="with --rig ring or pair (default 320 240; kinect is 640 480, a file gives its own)")
    p.add_argument("--seed", type=int, default=0, help="motion variation and noise seed (0 = canonical motion)")
    p.add_argument("--rgb-only", action="store_true", help="write RGB only (the tracker then detects skin and edges itself)")
    p.add_argument("--depth", action="store_true", help="also write depth maps (every camera, or those of --depth-views)")
    p.add_argument("--depth-views", type=int, nargs="+", default=None, metavar="V",
                   help="with --depth: only these cameras (0-based indices into the written rig) get depth")
    p.add_argument("--depth-noise", type=float, default=1.0,
                   help="with --depth: scale of the sensor's noise and dropouts (default 1; 0 = exact depth, 1 mm steps)")
    p.add_argument("--wall", type=float, default=250.0, help="with --depth: the background wall's distance behind the hand (mm)")
    p.add_argument("--depth-fattening", type=int, default=0, metavar="PX",
                   help="with --depth: the nearer side of each depth jump grows outwards by PX pixels (stereo "
                        "matching's edge fattening; default 0)")
    p.add_argument("--depth-flying", type=float, default=0.0, metavar="P",
                   help="with --depth: probability that a pixel beside a depth jump measures a depth between its two "
                        "sides (flying pixels; default 0)")
    p.add_argument("--depth-shift", type=int, nargs=2, default=(0, 0), metavar=("DX", "DY"),
                   help="with --depth: the depth map lies DX, DY whole pixels off the colour image it is registered "
                        "to (misregistration; default 0 0)")
    p.add_argument("--hand", default=None, metavar="FILE|random",
                   help="the hand's shape: a hand.json, or 'random' (drawn with --seed within the ranges of "
                        "taichand.shape.HandShape.random); written to hand_true.json (default: the average hand)")
    p.add_argument("--skin-tone", default="default", metavar="NAME|R,G,B",
                   help="the hand's colour in the RGB frames: default, monk1 (lightest) .. monk10 (darkest) of the "
                        "Monk Skin Tone Scale, grey (an untextured or gloved hand), or R,G,B; with --rgb-only the "
                        "tracker must find it by colour (taichand.synth.SKIN_TONES)")
    p.add_argument("--rgb-noise", type=float, default=0.0, metavar="SIGMA",
                   help="Gaussian noise on the RGB frames, grey levels per pixel and channel (default 0)")
    p.add_argument("--rgb-jpeg", type=int, default=None, metavar="Q",
                   help="JPEG-compress the RGB frames at quality Q (1-100), as a webcam stream would be (default: none)")
    p.add_argument("--lens-distortion", type=float, nargs="+", default=None, metavar="K",
                   help="K1 K2 [P1 P2 [K3]]: every camera's lens distortion (OpenCV's model), written to "
                        "calibration.json and applied to every frame, as a real camera records them (default: none; "
                        "a --rig file's own coefficients are applied likewise)")
    p.add_argument("--renderer", choices=RENDERERS, default=RENDERERS[0],
                   help="what draws the hand: 'quadrics', the tracker's own model (default), or 'capsules', another "
                        "geometry on the same skeleton (taichand.capsules: capsule phalanges, a flatter palm with a "
                        "thenar bulge), so the tracker's model never matches it exactly")
    p.add_argument("--left-hand", action="store_true",
                   help="render a left hand (the model mirrored; track it with apps.track --left-hand)")
    p.add_argument("--forearm", action="store_true",
                   help="add a skin-coloured forearm from the wrist (taichand.synth.Forearm; the tracker's model has none)")
    p.add_argument("--forearm-length", type=float, default=None, metavar="MM",
                   help="with --forearm: the arm's length from the wrist (default 250 mm, which ends inside a "
                        "Kinect-like frame; 600 runs out of it, as an arm joined to a body does)")
    p.add_argument("--forearm-bend", type=float, nargs=2, default=None, metavar=("FLEX", "DEV"),
                   help="with --forearm: the wrist bent FLEX degrees towards the palm and DEV degrees towards the "
                        "little finger (negative: the other way; default 0 0, the arm in line with the palm)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty folder")
    p.add_argument("--arch", default=None, help="Taichi backend (default: $TAICHAND_ARCH or auto)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    preset = args.rig in RIG_PRESETS
    if args.views is not None and args.rig != "ring":
        print(f"error: --views chooses cameras of the ring; --rig {args.rig} has its own", file=sys.stderr)
        return 2
    if args.image_size is not None and args.rig not in ("ring", "pair"):
        print(f"error: --image-size applies to --rig ring or pair; --rig {args.rig} has its own", file=sys.stderr)
        return 2
    if args.camera is not None and args.rig != "kinect":
        print(f"error: --camera places the --rig kinect camera; --rig {args.rig} has its own", file=sys.stderr)
        return 2
    if args.camera is not None and not (all(math.isfinite(x) for x in args.camera) and args.camera[0] >= 100
                                        and abs(args.camera[2]) < 90):
        print("error: --camera needs DIST >= 100 mm and -90 < EL < 90 degrees", file=sys.stderr)
        return 2
    views = 8 if args.views is None else args.views
    size = (320, 240) if args.image_size is None else tuple(args.image_size)
    if args.frames < 1 or not 1 <= views <= 8 or not 0 <= args.noise < 1 or min(size) < 16:
        print("error: need --frames >= 1, 1 <= --views <= 8, 0 <= --noise < 1 and an image at least 16 x 16", file=sys.stderr)
        return 2
    if not preset and not Path(args.rig).is_file():
        print(f"error: --rig: not one of {', '.join(RIG_PRESETS)} and no such file: {args.rig}", file=sys.stderr)
        return 2
    if not (args.depth_noise >= 0 and args.wall >= 0):
        print("error: --depth-noise and --wall must be >= 0", file=sys.stderr)
        return 2
    if args.seed < 0:
        print(f"error: --seed must be >= 0, got {args.seed}", file=sys.stderr)
        return 2
    if problem := file_in_the_way(args.out, option="", wanted="a dataset folder"):
        print(f"error: {problem}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    import taichand
    from taichand.hand import HandModel
    from taichand.io import DatasetError, DatasetWriter
    from taichand.shape import HandShape
    from taichand.camera import CameraRig
    from taichand.synth import (DepthSensor, Forearm, LensDistortion, SyntheticSequence, backgrounds, default_rig,
                                degrade_rgb, kinect_rig, skin_colour, stereo_pair_rig)

    try:
        if args.rig == "ring":
            rig = default_rig(views, *size)
        elif args.rig == "pair":
            rig = stereo_pair_rig(width=size[0], height=size[1])
        elif args.rig == "kinect":
            rig = kinect_rig() if args.camera is None else kinect_rig(*args.camera)
        else:
            rig = CameraRig.load(args.rig)
            if len({c.size for c in rig}) != 1:
                raise ValueError(f"{args.rig}: the synthetic renderer needs cameras of one image size")
        if args.depth_views is not None and (not args.depth or any(not 0 <= v < len(rig) for v in args.depth_views)):
            raise ValueError(f"--depth-views needs --depth and indices in 0..{len(rig) - 1}")
        if not args.depth and (args.depth_fattening or args.depth_flying or any(args.depth_shift)):
            raise ValueError("--depth-fattening, --depth-flying and --depth-shift need --depth")
        if args.sweep is not None and not (args.sweep[0] >= 0 and args.sweep[1] >= 2):
            raise ValueError(f"--sweep needs MM >= 0 and PERIOD >= 2 frames, got {args.sweep[0]:g} {args.sweep[1]:g}")
        if args.speed < 1:
            raise ValueError(f"--speed must be a whole number >= 1, got {args.speed}")
        if args.forearm_bend is not None and not args.forearm:
            raise ValueError("--forearm-bend needs --forearm")
        if args.forearm_length is not None and not args.forearm:
            raise ValueError("--forearm-length needs --forearm")
        if args.lens_distortion is not None:
            if not 2 <= len(args.lens_distortion) <= 5 or not all(math.isfinite(k) for k in args.lens_distortion):
                raise ValueError(f"--lens-distortion takes 2 to 5 finite numbers (k1 k2 [p1 p2 [k3]]), got "
                                 f"{len(args.lens_distortion)}")
            dist = np.pad(np.asarray(args.lens_distortion, np.float64), (0, 5 - len(args.lens_distortion)))
            rig = CameraRig([dataclasses.replace(c, dist=dist) for c in rig])
        # The renderer draws through ideal pinholes; a camera with distortion gets its frames
        # distorted afterwards (a bad set of coefficients stops here, before anything is written).
        lenses = [LensDistortion(c) if c.has_distortion else None for c in rig]
        if any(lenses):  # render a frame wide enough for what a barrel lens sees beyond the pinhole's
            pad = np.max([lens.padding() for lens in lenses if lens is not None], axis=0)
            ideal_rig, lenses = widened_rig(rig, pad)
        else:
            ideal_rig = rig
        # Everything the arguments name is read before the writer makes the output folder, so
        # a bad --hand leaves no half-made dataset behind.
        if args.hand is None:
            shape = None
        elif args.hand == "random":
            shape = HandShape.random(np.random.default_rng([args.seed, 15]))
        else:
            shape = HandShape.load(args.hand)
        colour = skin_colour(args.skin_tone)
        degrade_rgb(np.zeros((1, 1, 3), np.uint8), np.random.default_rng(0), args.rgb_noise, args.rgb_jpeg)  # checks both
        forearm = None
        if args.forearm:
            flex, dev = args.forearm_bend or (0.0, 0.0)
            length = {} if args.forearm_length is None else {"length_mm": args.forearm_length}
            forearm = Forearm(flexion_deg=flex, deviation_deg=dev, **length)
        taichand.init(args.arch)
        depth_views = tuple(range(len(rig)) if args.depth_views is None else args.depth_views) if args.depth else ()
        sensor = DepthSensor(noise_scale=args.depth_noise, wall_mm=args.wall, fattening_px=args.depth_fattening,
                             flying=args.depth_flying, shift_px=tuple(args.depth_shift)) if args.depth else None
        writer = DatasetWriter(args.out, rig, overwrite=args.overwrite, depth_cameras=[rig[v].name for v in depth_views])
    except (ValueError, DatasetError, taichand.BackendUnavailable) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    side = "left" if args.left_hand else "right"
    model = HandModel(side=side) if shape is None else HandModel(shape=shape, side=side)
    seq = SyntheticSequence(model, ideal_rig, num_frames=args.frames, noise=args.noise, seed=args.seed, depth=sensor,
                            depth_views=depth_views or None, forearm=forearm, speed=args.speed,
                            sweep=None if args.sweep is None else tuple(args.sweep), renderer=args.renderer)
    bgs = backgrounds(ideal_rig, seed=args.seed)
    seen = np.zeros(len(rig), int)  # per camera, frames whose hand mask is not empty
    for n in tqdm(range(args.frames), unit="frame", disable=args.no_progress, desc="synthesizing"):
        f = seq.frame(n)
        rgb = seq.scene.rgb(seq.poses[n], bgs, colour)
        depths = [None if o.depth is None else o.depth.astype(np.uint16) for o in f.observations] if sensor else None
        masks, edges = [o.skin for o in f.observations], [o.edges for o in f.observations]
        seen += [bool(m.any()) for m in masks]
        if any(lenses):
            rgb = distorted(lenses, rgb)
            masks, edges = distorted(lenses, masks, nearest=True), distorted(lenses, edges, nearest=True)
            depths = None if depths is None else distorted(lenses, depths, nearest=True)
        if args.rgb_noise > 0 or args.rgb_jpeg is not None:  # the sensor and the codec see what the lens made
            rng = np.random.default_rng([args.seed, n, 11])
            rgb = [degrade_rgb(img, rng, args.rgb_noise, args.rgb_jpeg) for img in rgb]
        if args.rgb_only:
            writer.write(n, images=rgb, depths=depths)
        else:
            writer.write(n, images=rgb, masks=masks, edges=edges, depths=depths)
    if shape is None and side == "right" and args.renderer == "quadrics":
        writer.finish(poses=seq.poses, init_pose=seq.poses[0])
    else:  # the truth in points too: the poses alone mean other points on another model (side, geometry)
        kp = model.keypoints(seq.poses)
        writer.finish(poses=seq.poses, init_pose=seq.poses[0], keypoints=kp,
                      reference_points=model.reference_points(seq.poses, kp), hand_shape=shape)
    print(f"wrote {args.frames} multiframes x {len(rig)} views to {args.out}")
    for c, k in zip(rig, seen):
        if k == 0:
            print(f"warning: camera {c.name!r} never shows the hand (its hand mask is empty on every frame): "
                  "check --camera / --rig / --sweep", file=sys.stderr)
    return 0


def widened_rig(rig, pad):
    """The rig to render through, every camera grown by ``pad`` = (px, py) pixels on each side
    (one image size for all, as the renderer needs; principal points moved with it, no
    distortion), and each camera's lens reading from its grown camera."""
    from taichand.camera import Camera, CameraRig
    from taichand.synth import LensDistortion

    px, py = (int(p) for p in pad)
    wide = []
    for c in rig:
        K = c.K.copy()
        K[0, 2] += px
        K[1, 2] += py
        wide.append(Camera(c.name, c.width + 2 * px, c.height + 2 * py, K, c.R, c.t, np.zeros(5)))
    # Every camera reads its grown frame through a lens, an undistorted one's being a crop.
    return CameraRig(wide), [LensDistortion(c, source=w) for c, w in zip(rig, wide)]


def distorted(lenses, frames, nearest: bool = False):
    """Each camera's frame through its LensDistortion (:func:`widened_rig`'s, one per camera);
    None (a view without depth) stays None."""
    return [None if f is None else lens(f, nearest) for lens, f in zip(lenses, frames)]


if __name__ == "__main__":
    sys.exit(main())
