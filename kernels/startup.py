"""One fresh process of the start-up benchmark (``python -m kernels.bench startup`` runs it).

Times, in this process: importing taichand, initializing the backend, making the synthetic
observations, building a tracker and tracking its first multiframe; then, in the same process, a
tracker with each size changed (particles, generations, tile, views, hand dimensions) and its
first multiframe. For each step it counts the kernels Taichi instantiated (``Kernel.materialize``
of a new signature: a compile, or a load from the offline cache; none means nothing was even
looked up). How many of a process's kernels were compiled rather than loaded shows in the offline
cache, which Taichi writes when the process ends: the parent counts its entries around each run.

  python -m kernels.startup --arch cpu --out startup.json   # TI_OFFLINE_CACHE_FILE_PATH picks the cache
"""
from __future__ import annotations

import time

T_START = time.perf_counter()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
from pathlib import Path  # noqa: E402

#: The first tracker (the issue's 2-frame command's sizes) and the changes tried after it.
BASE = dict(particles=32, generations=10, tile=32, views=4)
CHANGES = (
    ("particles 32 -> 128", dict(particles=128)),
    ("particles 128 -> 16", dict(particles=16)),
    ("generations 10 -> 14", dict(generations=14)),
    ("tile 32 -> 96", dict(tile=96)),
    ("views 4 -> 2", dict(views=2)),
    ("views 4 -> 8", dict(views=8)),
    ("hand dimensions (scale 1.15, finger lengths)", dict(hand=dict(scale=1.15, finger_lengths=(1.1, 0.9, 1.0, 1.05, 0.95)))),
    ("a left hand", dict(hand=dict(side="left"))),
)


def cache_entries(cache_dir: Path) -> int:
    """Compiled kernels in a Taichi offline cache directory (one .tic file each)."""
    return len(list(Path(cache_dir).glob("**/*.tic"))) if Path(cache_dir).exists() else 0


class KernelCounter:
    """Counts kernel instantiations (Kernel.materialize of a new key)."""

    def __init__(self):
        from taichi.lang import kernel_impl

        self.instantiated = 0
        original = kernel_impl.Kernel.materialize
        counter = self

        def materialize(kernel, key=None, args=None, arg_features=None):
            k = key if key is not None else (kernel.func, 0, kernel.autodiff_mode)
            if k not in kernel.compiled_kernels:
                counter.instantiated += 1
            return original(kernel, key, args, arg_features)

        kernel_impl.Kernel.materialize = materialize


def track_first_frame(settings: dict, model_kwargs: dict | None = None) -> dict:
    from taichand.hand import HandModel
    from taichand.synth import SyntheticSequence, default_rig
    from taichand.tracker import Tracker, TrackerSettings

    model = HandModel(**(model_kwargs or {}))
    t0 = time.perf_counter()
    seq = SyntheticSequence(model, default_rig(settings["views"], 320, 240), num_frames=360)
    obs = [seq.frame(n).observations for n in range(2)]
    t1 = time.perf_counter()
    tr = Tracker(model, seq.rig, TrackerSettings(particles=settings["particles"], generations=settings["generations"],
                                                 tile=settings["tile"]), init_pose=seq.poses[0])
    t2 = time.perf_counter()
    tr.step(obs[0])
    t3 = time.perf_counter()
    tr.step(obs[1])
    t4 = time.perf_counter()
    return {"synth_s": t1 - t0, "build_s": t2 - t1, "first_frame_s": t3 - t2, "second_frame_s": t4 - t3,
            "tracker_and_first_frame_s": t3 - t1}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m kernels.startup", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arch", default="cpu")
    p.add_argument("--out", type=Path, required=True, help="JSON file to write")
    p.add_argument("--no-changes", action="store_true", help="only the first tracker")
    args = p.parse_args(argv)

    t_import0 = time.perf_counter()
    import taichand

    t_import = time.perf_counter() - t_import0
    t0 = time.perf_counter()
    taichand.init(args.arch)
    t_init = time.perf_counter() - t0
    import taichi as ti

    cache_dir = Path(ti.lang.impl.current_cfg().offline_cache_file_path)
    counter = KernelCounter()
    result = {"arch": args.arch, "cache_dir": str(cache_dir), "import_s": t_import, "init_s": t_init, "steps": []}

    def step(name, settings, hand=None):
        n0 = counter.instantiated
        rec = {"name": name, **{k: v for k, v in settings.items()}, "hand": hand}
        rec.update(track_first_frame(settings, hand))
        rec["kernels_instantiated"] = counter.instantiated - n0
        result["steps"].append(rec)
        print(f"  {name:48s} tracker + first frame {rec['tracker_and_first_frame_s']:6.2f} s "
              f"(synthetic frames {rec['synth_s']:.2f} s): {rec['kernels_instantiated']} kernels instantiated",
              flush=True)

    step("first tracker " + ", ".join(f"{k} {v}" for k, v in BASE.items()), BASE)
    result["process_to_first_frame_s"] = time.perf_counter() - T_START
    if not args.no_changes:
        for name, change in CHANGES:
            settings = {**BASE, **{k: v for k, v in change.items() if k != "hand"}}
            step(name, settings, change.get("hand"))
    args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
