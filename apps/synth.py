"""Write the synthetic sequence (paper Sec. 3.1) as a dataset folder the tracker can read.

Per camera: shaded skin-coloured RGB frames over a textured background, and (unless --rgb-only)
the exact skin masks and rendered edge maps; plus calibration.json, groundtruth.json (poses) and
init_pose.json (the true first pose).

Example:
  python -m apps.synth out/synth8 --views 8 --frames 360
  python -m apps.track out/synth8
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path



def build_parser():
    p = argparse.ArgumentParser(prog="python -m apps.synth", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help="dataset folder to write")
    p.add_argument("--views", type=int, default=8, help="cameras of the 8-camera ring, chosen complementary (default 8)")
    p.add_argument("--frames", type=int, default=360, help="number of multiframes (default 360)")
    p.add_argument("--noise", type=float, default=0.0, help="fraction of skin-mask pixels flipped (edges: a third)")
    p.add_argument("--image-size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    p.add_argument("--seed", type=int, default=0, help="motion variation and noise seed (0 = canonical motion)")
    p.add_argument("--rgb-only", action="store_true", help="write RGB only (the tracker then detects skin and edges itself)")
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty folder")
    p.add_argument("--arch", default=None, help="Taichi backend (default: $TAICHAND_ARCH or auto)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.frames < 1 or not 1 <= args.views <= 8 or not 0 <= args.noise < 1 or min(args.image_size) < 16:
        print("error: need --frames >= 1, 1 <= --views <= 8, 0 <= --noise < 1 and an image at least 16 x 16", file=sys.stderr)
        return 2
    from tqdm import tqdm

    import taichand
    from taichand.hand import HandModel
    from taichand.io import DatasetError, DatasetWriter
    from taichand.synth import SyntheticSequence, backgrounds, default_rig

    try:
        taichand.init(args.arch)
        rig = default_rig(args.views, *args.image_size)
        writer = DatasetWriter(args.out, rig, overwrite=args.overwrite)
    except (ValueError, DatasetError, taichand.BackendUnavailable) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    seq = SyntheticSequence(HandModel(), rig, num_frames=args.frames, noise=args.noise, seed=args.seed)
    bgs = backgrounds(rig, seed=args.seed)
    for n in tqdm(range(args.frames), unit="frame", disable=args.no_progress, desc="synthesizing"):
        rgb = seq.scene.rgb(seq.poses[n], bgs)
        if args.rgb_only:
            writer.write(n, images=rgb)
        else:
            f = seq.frame(n)
            writer.write(n, images=rgb, masks=[o.skin for o in f.observations], edges=[o.edges for o in f.observations])
    writer.finish(poses=seq.poses, init_pose=seq.poses[0])
    print(f"wrote {args.frames} multiframes x {len(rig)} views to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
