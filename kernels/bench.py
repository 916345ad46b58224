"""Kernel and tracker benchmarks per backend.

  python -m kernels.bench render --arch cpu             # tile renders per second
  python -m kernels.bench objective --arch cpu          # render + score, plus the numpy baseline
  python -m kernels.bench pso --arch cpu                # swarm update only
  python -m kernels.bench tiles --arch cpu              # observation tiles: device sampler vs OpenCV host path
  python -m kernels.bench track --arch cpu              # the paper's Table 1 grid, frames per second
  python -m kernels.bench memory --frames 10000         # resident set over a long run
  python -m kernels.bench startup --arch cpu            # fresh processes, empty / warm kernel cache
  python -m kernels.bench profile --arch cpu            # per-task kernel profile of one evaluation (P 128, V 4, S 64),
                                                        # then of the one-RGB-D-view tracker (kernels against host per frame)
  python -m kernels.bench all --arch all --quick

Each timed region runs after a warm-up that excludes compilation and is bracketed by ti.sync();
it is repeated (--repeats) and reported as median with min / max. Results go to JSON under
kernels/results/ (or --json PATH) with machine, backend, Taichi version and commit.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: The paper's Table 1: multiframes per second on an Nvidia GTX 295, (particles, generations, views).
PAPER_TABLE1 = {
    (16, 10, 2): 7.69, (128, 10, 2): 2.48,
    (16, 15, 2): 7.09, (128, 15, 2): 1.91, (16, 15, 4): 3.65, (128, 15, 4): 0.97, (16, 15, 8): 1.85, (128, 15, 8): 0.49,
    (16, 20, 2): 6.23, (128, 20, 2): 1.55, (16, 20, 4): 3.19, (128, 20, 4): 0.79, (16, 20, 8): 1.62, (128, 20, 8): 0.39,
    (16, 25, 2): 5.53, (128, 25, 2): 1.31, (16, 25, 4): 2.85, (128, 25, 4): 0.67, (16, 25, 8): 1.44, (128, 25, 8): 0.33,
    (16, 30, 2): 5.00, (128, 30, 2): 1.13,
    (16, 35, 2): 4.55, (128, 35, 2): 1.00, (16, 35, 4): 2.34, (128, 35, 4): 0.50, (16, 35, 8): 1.18, (128, 35, 8): 0.25,
    (16, 40, 2): 4.18, (128, 40, 2): 0.89, (16, 40, 4): 2.15, (128, 40, 4): 0.45, (16, 40, 8): 1.09, (128, 40, 8): 0.23,
}
TABLE1_GENERATIONS = (15, 20, 25, 35, 40)
ARCHS = ("cpu", "vulkan", "cuda")


# ----------------------------------------------------------------------------- helpers
def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent, timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        commit = "unknown"
    import taichi as ti

    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "taichi": ".".join(map(str, ti.__version__)), "commit": commit,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def timed(fn, repeats: int, min_time: float = 0.2) -> dict:
    """Median / min / max seconds per call of ``fn`` (device-synced), after a warm-up."""
    import taichi as ti

    fn()
    ti.sync()
    t0 = time.perf_counter()
    fn()
    ti.sync()
    once = max(time.perf_counter() - t0, 1e-6)
    inner = max(1, int(min_time / once))
    samples = []
    for _ in range(repeats):
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        ti.sync()
        samples.append((time.perf_counter() - t0) / inner)
    return {"median_s": statistics.median(samples), "min_s": min(samples), "max_s": max(samples), "calls": inner * repeats}


class Scene:
    """A synthetic multiframe (frame 100 of the motion), its tiles, and perturbed particle poses."""

    def __init__(self, views: int, seed: int = 0):
        from taichand.hand import HandModel
        from taichand.synth import SyntheticSequence, default_rig

        self.model = HandModel()
        self.rig = default_rig(views)
        self.seq = SyntheticSequence(self.model, self.rig, num_frames=360)
        self.frame = self.seq.frame(100)
        self.rng = np.random.default_rng(seed)

    def tiles(self, tile: int):
        from taichand.cues import make_tiles, roi_box

        pts = self.model.surface_points(self.frame.pose)
        boxes = [roi_box(c, pts, 0.15) for c in self.rig]
        return make_tiles(list(self.rig), self.frame.observations, boxes, tile, 5.0)

    def poses(self, n: int) -> np.ndarray:
        from taichand import pose as P

        x = self.frame.pose + self.rng.normal(0, 1, (n, 27)) * P.DEFAULT_SIGMA
        x[0] = self.frame.pose
        return P.clip_to_bounds(x)


def record(kernel, arch, particles, views, tile, t, per_call_tiles, **extra) -> dict:
    tps = per_call_tiles / t["median_s"] if per_call_tiles else None
    return {"kernel": kernel, "arch": arch, "particles": particles, "views": views, "tile": tile,
            "tiles_per_second": tps, **{k: v for k, v in t.items()}, **extra}


# ----------------------------------------------------------------------------- benchmarks
def bench_render(arch, grid, repeats, scenes, objective=False):
    from taichand.objective import Objective
    from taichand.render import TileRenderer

    out = []
    for V in grid["views"]:
        sc = scenes(V)
        for S in grid["tiles"]:
            tiles = sc.tiles(S)
            for Pn in grid["particles"]:
                r = TileRenderer(sc.model, Pn, V, S)
                r.set_views(tiles.cameras)
                r.set_poses(sc.poses(Pn))
                if objective:
                    obj = Objective(r)
                    obj.set_observation(tiles.skin, tiles.dist)
                    t = timed(obj.evaluate, repeats)
                else:
                    t = timed(r.render, repeats)
                rec = record("objective" if objective else "render", arch, Pn, V, S, t, Pn * V)
                out.append(rec)
                print(f"  {rec['kernel']:9s} {arch:6s} P={Pn:3d} V={V} S={S:3d}: {rec['tiles_per_second']:10.0f} tiles/s "
                      f"({1e3 * t['median_s']:.2f} ms, {1e3 * t['min_s']:.2f}-{1e3 * t['max_s']:.2f})", flush=True)
    return out


def bench_numpy_baseline(arch, scenes, taichi_records, particles=4, views=2, tile=64):
    """The numpy reference objective (tests/reference) on the same work, and the ratio."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from taichand.objective import ObjectiveSettings
    from tests.reference.objective_ref import objective as objective_ref
    from tests.reference.render_ref import render_batch

    sc = scenes(views)
    tiles = sc.tiles(tile)
    x = sc.poses(particles)
    t0 = time.perf_counter()
    depth, normal, prim = render_batch(sc.model, x, tiles.cameras)
    objective_ref(prim, normal, depth, tiles.skin, tiles.dist, x, ObjectiveSettings())
    dt = time.perf_counter() - t0
    tps = particles * views / dt
    ours = [r for r in taichi_records if r["kernel"] == "objective" and r["views"] == views and r["tile"] == tile]
    best = max(ours, key=lambda r: r["tiles_per_second"]) if ours else None
    ratio = best["tiles_per_second"] / tps if best else None
    print(f"  numpy reference objective P={particles} V={views} S={tile}: {tps:.1f} tiles/s"
          + (f"; Taichi ({arch}, P={best['particles']}) / numpy = {ratio:.0f}x" if ratio else ""), flush=True)
    return [{"kernel": "objective_numpy_reference", "arch": "numpy", "particles": particles, "views": views, "tile": tile,
             "tiles_per_second": tps, "median_s": dt, "taichi_over_numpy": ratio, "taichi_arch": arch}]


def bench_tiles(arch, grid, repeats, scenes):
    """Observation tiles of one multiframe (distance transform around each box, skin and distance
    tiles, tile cameras): TileSampler's one launch against the host path it replaces
    (cues.make_tiles with OpenCV, then set_views and set_observation), in the same run."""
    from taichand.cues import Observation, make_tiles, roi_box
    from taichand.objective import Objective
    from taichand.render import TileRenderer
    from taichand.tiles import TileSampler, stack_maps

    out = []
    for V in grid["views"]:
        sc = scenes(V)
        cams = list(sc.rig)
        obs = [Observation(o.skin, o.edges, None) for o in sc.frame.observations]
        boxes = [roi_box(c, sc.model.surface_points(sc.frame.pose), 0.15) for c in cams]
        shape = (max(c.height for c in cams), max(c.width for c in cams))
        weights = np.ones(V, np.float32)
        for S in grid["tiles"]:
            obj = Objective(TileRenderer(sc.model, 1, V, S))
            sampler = TileSampler(obj, cams)

            def device():
                sampler.sample(stack_maps([o.skin for o in obs], shape), stack_maps([o.edges for o in obs], shape),
                               boxes, weights)

            def host():
                tiles = make_tiles(cams, obs, boxes, S, obj.settings.dist_clamp)
                obj.renderer.set_views(tiles.cameras)
                obj.set_observation(tiles.skin, tiles.dist, weights)

            t, th = timed(device, repeats), timed(host, repeats)
            rec = record("tiles", arch, None, V, S, t, V, host_path_median_s=th["median_s"],
                         host_path_over_device=th["median_s"] / t["median_s"])
            out.append(rec)
            print(f"  tiles     {arch:6s} V={V} S={S:3d}: {1e3 * t['median_s']:.3f} ms "
                  f"({1e3 * t['min_s']:.3f}-{1e3 * t['max_s']:.3f}); OpenCV host path {1e3 * th['median_s']:.3f} ms "
                  f"(x{rec['host_path_over_device']:.2f})", flush=True)
    return out


def bench_pso(arch, grid, repeats):
    import taichi as ti

    from taichand import pose as P
    from taichand.pso import Swarm

    out = []
    for Pn in grid["particles"]:
        sw = Swarm(Pn, 27, P.LOWER, P.UPPER, max_generations=2)
        scores = ti.ndarray(ti.f32, (Pn,))
        scores.from_numpy(np.random.default_rng(0).uniform(0, 1, Pn).astype(np.float32))
        sw.reset_around(P.rest_pose(), P.DEFAULT_SIGMA, 0)

        def gen():
            sw.generation = 0
            sw.tell(scores)
            sw.step()

        t = timed(gen, repeats)
        rec = record("pso", arch, Pn, None, None, t, None, generations_per_second=1.0 / t["median_s"])
        out.append(rec)
        print(f"  pso       {arch:6s} P={Pn:3d}: {rec['generations_per_second']:10.0f} generations/s ({1e6 * t['median_s']:.1f} us)",
              flush=True)
    return out


#: Tracker stages (``Estimate.timings``) spent on the host.
HOST_STAGES = ("observe", "roi", "finish")


def bench_track(arch, cells, frames, tile, rounds: int = 1):
    """Whole tracker per multiframe on RGB input (skin detection, Canny, distance transform, ROI,
    PSO): the paper's Table 1 configurations. With ``rounds`` > 1 the whole grid is timed that
    many times, one cell after another in each round, so a slow stretch of a shared machine
    falls on one round of a cell rather than on all its frames; a cell's figure is then the
    median of its rounds' medians (the best round is recorded beside it)."""
    from taichand.hand import HandModel
    from taichand.metrics import summarize
    from taichand.synth import SyntheticSequence, default_rig
    from taichand.tracker import Tracker, TrackerSettings

    model = HandModel()
    by_views = {}
    timed = {cell: [] for cell in cells}  # cell -> per round (per-frame seconds, estimates, stages, wall)
    for r in range(rounds):
        if rounds > 1:
            print(f"  track round {r + 1}/{rounds}", flush=True)
        for (Pn, G, V) in cells:
            if V not in by_views:
                rig = default_rig(V)
                seq = SyntheticSequence(model, rig, num_frames=360)
                by_views[V] = (rig, seq, [seq.scene.rgb(seq.poses[n]) for n in range(frames + 1)])
            rig, seq, rgb = by_views[V]
            tr = Tracker(model, rig, TrackerSettings(particles=Pn, generations=G, tile=tile), init_pose=seq.poses[0])
            tr.track(images=rgb[0])  # warm-up: compiles every kernel
            ests, stages, per_frame = [], {}, []
            t0 = time.perf_counter()
            for n in range(1, frames + 1):
                t1 = time.perf_counter()
                e = tr.track(images=rgb[n])
                per_frame.append(time.perf_counter() - t1)
                ests.append(e.reference_points)
                for k, v in e.timings.items():
                    stages[k] = stages.get(k, 0.0) + v
            wall = time.perf_counter() - t0
            timed[(Pn, G, V)].append((per_frame, ests, stages, wall))
            # The median frame, so one frame slowed by another process on a shared machine does
            # not set the figure; the mean and the spread are recorded beside it.
            fps = 1.0 / statistics.median(per_frame)
            paper = PAPER_TABLE1.get((Pn, G, V))
            err = summarize(np.array(ests), model.reference_points(seq.poses[1:frames + 1])).mean_mm
            host = sum(v for k, v in stages.items() if k in HOST_STAGES) / wall
            print(f"  track     {arch:6s} P={Pn:3d} G={G:2d} V={V}: {fps:7.2f} fps median "
                  f"({1.0 / max(per_frame):.2f}-{1.0 / min(per_frame):.2f})"
                  + (f" (paper {paper:.2f}, x{fps / paper:.1f})" if paper else "")
                  + f", {fps * Pn * G * V:.0f} tiles/s, host {100 * host:.1f} %, err {err:.1f} mm "
                  f"(over {frames} frames)", flush=True)
    out = []
    for (Pn, G, V), runs in timed.items():
        rig, seq, rgb = by_views[V]
        medians = [1.0 / statistics.median(pf) for pf, _, _, _ in runs]
        fps = statistics.median(medians)
        per_frame = [t for pf, _, _, _ in runs for t in pf]
        wall = sum(w for _, _, _, w in runs)
        stages = {}
        for _, _, st, _ in runs:
            for k, v in st.items():
                stages[k] = stages.get(k, 0.0) + v
        truth = model.reference_points(seq.poses[1:frames + 1])
        err = float(np.mean([summarize(np.array(ests), truth).mean_mm for _, ests, _, _ in runs]))
        paper = PAPER_TABLE1.get((Pn, G, V))
        host = sum(v for k, v in stages.items() if k in HOST_STAGES)
        n = frames * len(runs)
        out.append({"kernel": "track", "arch": arch, "particles": Pn, "views": V, "tile": tile, "generations": G,
                    "frames_per_second": fps, "frames_per_second_mean": n / wall,
                    "frames_per_second_min": 1.0 / max(per_frame), "frames_per_second_max": 1.0 / min(per_frame),
                    "frames_per_second_rounds": medians, "frames_per_second_best_round": max(medians),
                    "tiles_per_second": fps * Pn * G * V, "frames": frames, "rounds": len(runs), "mean_error_mm": err,
                    "paper_fps": paper, "ratio_to_paper": fps / paper if paper else None,
                    "stage_ms": {k: 1e3 * v / n for k, v in stages.items()}, "host_share": host / wall})
        if rounds > 1:
            print(f"  track     {arch:6s} P={Pn:3d} G={G:2d} V={V}: {fps:7.2f} fps, median of {len(runs)} rounds "
                  f"({', '.join(f'{m:.2f}' for m in medians)})" + (f" (paper {paper:.2f}, x{fps / paper:.2f})" if paper else "")
                  + f", err {err:.1f} mm", flush=True)
    return out


def rgbd_frames(model, width: int, height: int, frames: int, sequence_frames: int | None = None, forearm=None):
    """(rig, sequence, frames): one synthetic RGB-D camera (the sensor model) of ``width`` x
    ``height``, its sequence of ``sequence_frames`` (default ``frames``; the motion spans the
    sequence) and the first ``frames`` multiframes as the tracker takes them from a dataset or
    a RealSense, (colour image list, [16-bit depth]). ``forearm``: a ``synth.Forearm`` in view."""
    from taichand.synth import DepthSensor, SyntheticSequence, default_rig

    rig = default_rig(1, width, height)
    seq = SyntheticSequence(model, rig, num_frames=sequence_frames or frames, depth=DepthSensor(), forearm=forearm)
    data = [(seq.scene.rgb(seq.poses[n]), [seq.frame(n).observations[0].depth.astype(np.uint16)]) for n in range(frames)]
    return rig, seq, data


def bench_depth(arch, grid, repeats, frames, image_sizes=((320, 240), (640, 480)), track_tiles=(64,)):
    """Depth views (docs/design.md, "Depth views"). The objective on the same atlas and tiles
    scored as colour views (Eq. 4), as depth views (BMVC 2011's D) and as depth views that cut
    the forearm per hypothesis (ObjectiveSettings.forearm_cut, the tracker's default), tiles/s
    each; and the whole tracker on one RGB-D camera at 64 x 25 (colour + 16-bit depth in, as from
    a dataset or a RealSense), per image size, with that cut and without it, one after the other."""
    from taichand.cues import DepthSettings
    from taichand.hand import HandModel
    from taichand.metrics import summarize
    from taichand.objective import Objective, ObjectiveSettings
    from taichand.render import TileRenderer
    from taichand.synth import DepthSensor, SyntheticSequence, default_rig
    from taichand.tiles import TileSampler, stack_maps
    from taichand.tracker import Tracker, TrackerSettings
    from taichand.cues import roi_box

    model = HandModel()
    out = []
    rng = np.random.default_rng(0)
    for V in grid["views"]:
        rig = default_rig(V)
        seq = SyntheticSequence(model, rig, num_frames=360, depth=DepthSensor())
        f = seq.frame(100)
        shape = (rig[0].height, rig[0].width)
        maps = (stack_maps([o.skin for o in f.observations], shape), stack_maps([o.edges for o in f.observations], shape))
        depth = np.stack([o.depth for o in f.observations])
        pts = model.surface_points(f.pose)
        boxes = [roi_box(c, pts, 0.15) for c in rig]
        for S in grid["tiles"]:
            for Pn in grid["particles"]:
                r = TileRenderer(model, Pn, V, S)
                obj, obj_cut = Objective(r), Objective(r, ObjectiveSettings(forearm_cut=True))
                sampler, sampler_cut = TileSampler(obj, list(rig)), TileSampler(obj_cut, list(rig))
                from taichand import pose as P

                x = P.clip_to_bounds(f.pose + rng.normal(0, 1, (Pn, 27)) * P.DEFAULT_SIGMA)
                r.set_poses(x)
                # The kinds alternate over three rounds, the median round each, so a
                # neighbour's load on a shared machine hits all alike.
                samples = {"rgb": [], "depth": [], "depth-cut": []}
                kinds = (("rgb", obj, sampler, np.zeros(V, bool)), ("depth", obj, sampler, np.ones(V, bool)),
                         ("depth-cut", obj_cut, sampler_cut, np.ones(V, bool)))
                for _ in range(3):
                    for kind, o, smp, flags in kinds:
                        smp.sample(*maps, boxes, np.ones(V), depth, flags)
                        samples[kind].append(timed(o.evaluate, repeats))
                rates = {}
                for kind, ts in samples.items():
                    t = sorted(ts, key=lambda x: x["median_s"])[1]
                    rec = record(f"objective-{kind}", arch, Pn, V, S, t, Pn * V)
                    rates[kind] = rec["tiles_per_second"]
                    out.append(rec)
                out[-2]["depth_to_rgb"] = rates["depth"] / rates["rgb"]
                out[-1]["depth_to_rgb"] = rates["depth-cut"] / rates["rgb"]
                print(f"  objective {arch:6s} P={Pn:3d} V={V} S={S:3d}: colour {rates['rgb']:9.0f} tiles/s, depth "
                      f"{rates['depth']:9.0f} tiles/s ({100 * rates['depth'] / rates['rgb']:.0f} %), with the forearm "
                      f"cut {rates['depth-cut']:9.0f} ({100 * rates['depth-cut'] / rates['rgb']:.0f} %)", flush=True)
    sequences = {size: rgbd_frames(model, *size, frames + 1, 360) for size in image_sizes}  # rendered once per size
    for S, (W, H), cut in ((S, size, cut) for S in track_tiles for size in image_sizes for cut in ("hypothesis", "off")):
        rig, seq, data = sequences[(W, H)]
        settings = TrackerSettings(particles=64, generations=25, tile=S, depth=DepthSettings(forearm_cut=cut))
        tr = Tracker(model, rig, settings, init_pose=seq.poses[0])
        tr.track(images=data[0][0], depths=data[0][1])  # warm-up
        per_frame, ests = [], []
        for n in range(1, frames + 1):
            t1 = time.perf_counter()
            e = tr.track(images=data[n][0], depths=data[n][1])
            per_frame.append(time.perf_counter() - t1)
            ests.append(e.reference_points)
        fps = 1.0 / statistics.median(per_frame)
        err = summarize(np.array(ests), model.reference_points(seq.poses[1:frames + 1])).mean_mm
        out.append({"kernel": "track-rgbd", "arch": arch, "particles": 64, "generations": 25, "views": 1, "tile": S,
                    "image": [W, H], "forearm_cut": cut, "frames_per_second": fps, "frames_per_second_min": 1.0 / max(per_frame),
                    "frames_per_second_max": 1.0 / min(per_frame), "frames": frames, "mean_error_mm": err,
                    "bmvc2011_fps": 15.0})
        print(f"  track     {arch:6s} 1 RGB-D view {W}x{H}, 64 x 25, tile {S}, forearm cut {cut}: {fps:.2f} fps median "
              f"({1.0 / max(per_frame):.2f}-{1.0 / min(per_frame):.2f}; BMVC 2011: 15 on a GPU), err {err:.1f} mm "
              f"(over {frames} frames)", flush=True)
    return out


def bench_graph(arch, grid, repeats, generations=25):
    """A run's generations three ways, alternating on the same swarm and tiles so all see the same
    machine: as one ti.graph (HandSearch.run_generations with TAICHAND_GRAPHS=1, set here for the
    benchmark's process), as prepared launches (taichand.launch.PreparedKernel, the default) and
    as launches through Taichi's own per-call path (TAICHAND_FAST_LAUNCH=0): ms per run of
    ``generations``, per P x V x S of the grid."""
    os.environ["TAICHAND_GRAPHS"] = "1"  # otherwise the graph column would time the launches
    from taichand import pose as P
    from taichand.hand import HandModel
    from taichand.launch import fast_launch
    from taichand.synth import SyntheticSequence, default_rig
    from taichand.tracker import Tracker, TrackerSettings

    model = HandModel()
    out = []
    for V in grid["views"]:
        rig = default_rig(V)
        seq = SyntheticSequence(model, rig, num_frames=360)
        rgb = seq.scene.rgb(seq.poses[5])
        for S in grid["tiles"]:
            for Pn in grid["particles"]:
                tr = Tracker(model, rig, TrackerSettings(particles=Pn, generations=generations, tile=S),
                             init_pose=seq.poses[0])
                tr.track(images=rgb)  # tiles of frame 5 on the device, kernels and graph built
                eng, sw = tr.engine, tr.engine.swarm
                times = {"graph": [], "prepared": [], "taichi": []}
                for _ in range(repeats):
                    for mode in times:
                        sw.reset_around(seq.poses[5], np.asarray(P.DEFAULT_SIGMA), 3)
                        with fast_launch(mode != "taichi"):
                            ti_sync()
                            t = time.perf_counter()
                            if mode == "graph":
                                eng.search.run_generations(generations)
                            else:
                                for g in range(generations):
                                    eng.search.run_generation(step=g < generations - 1)
                            ti_sync()
                            times[mode].append(time.perf_counter() - t)
                med = {m: statistics.median(t) for m, t in times.items()}
                out.append({"kernel": "graph", "arch": arch, "particles": Pn, "views": V, "tile": S,
                            "generations": generations, "tiles_per_second": Pn * V * generations / med["graph"],
                            "graph_ms": 1e3 * med["graph"], "prepared_ms": 1e3 * med["prepared"],
                            "launches_ms": 1e3 * med["taichi"]})
                print(f"  graph     {arch:6s} P={Pn:3d} V={V} S={S:3d}: {generations} generations "
                      f"{1e3 * med['graph']:7.1f} ms as a graph, {1e3 * med['prepared']:7.1f} ms as prepared launches, "
                      f"{1e3 * med['taichi']:7.1f} ms through Taichi's path ({med['taichi'] / med['prepared']:.2f}x "
                      f"prepared, {med['taichi'] / med['graph']:.2f}x graph)", flush=True)
    return out


def ti_sync():
    import taichi as ti

    ti.sync()


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_memory(arch, frames):
    from tqdm import tqdm

    from taichand.hand import HandModel
    from taichand.synth import SyntheticSequence, default_rig
    from taichand.tracker import Tracker, TrackerSettings

    model = HandModel()
    rig = default_rig(2)
    seq = SyntheticSequence(model, rig, num_frames=frames)
    tr = Tracker(model, rig, TrackerSettings(particles=16, generations=15), init_pose=seq.poses[0])
    marks = {}
    for n in tqdm(range(frames), unit="frame", desc="memory run", mininterval=5):
        tr.step(seq.frame(n).observations)
        if n + 1 in (100, 1000, frames) or (n + 1) % 2000 == 0:
            marks[n + 1] = rss_mb()
    print("  RSS (MiB) at frame " + ", ".join(f"{k}: {v:.1f}" for k, v in sorted(marks.items())), flush=True)
    return [{"kernel": "memory", "arch": arch, "particles": 16, "views": 2, "tile": 64, "tiles_per_second": None,
             "generations": 15, "frames": frames, "rss_mib_at_frame": marks, "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}]


def bench_profile(arch, scenes, particles, views, tile, repeats=30):
    """Taichi's kernel profiler over ``repeats`` evaluations (Objective.evaluate, one launch):
    the time of each offloaded task (set-up, bin lists, cast, reduction, ...). Needs
    ``taichand.init(arch, kernel_profiler=True)``, which main() does for this benchmark."""
    import taichi as ti

    from taichand.objective import Objective
    from taichand.render import TileRenderer

    sc = scenes(views)
    tiles = sc.tiles(tile)
    r = TileRenderer(sc.model, particles, views, tile)
    r.set_views(tiles.cameras)
    r.set_poses(sc.poses(particles))
    obj = Objective(r)
    obj.set_observation(tiles.skin, tiles.dist)
    for _ in range(3):
        obj.evaluate()
    ti.sync()
    ti.profiler.clear_kernel_profiler_info()
    for _ in range(repeats):
        obj.evaluate()
    ti.sync()
    print(f"  profile   {arch:6s} P={particles} V={views} S={tile}, {repeats} evaluations:")
    ti.profiler.print_kernel_profiler_info()
    return [{"kernel": "profile", "arch": arch, "particles": particles, "views": views, "tile": tile,
             "tiles_per_second": None, "repeats": repeats}]


def bench_profile_track(arch, frames, tile, size=(640, 480)):
    """The one-RGB-D-view tracker at 64 x 25 (the BMVC 2011 rate's setting) under the kernel
    profiler: per multiframe the wall time, the kernels' time (every offloaded task summed) and
    what is left, the host's share (observation maps, ROI, tile cut, launches); the per-task
    table is printed. Frames 2 .. frames + 1 of the synthetic sequence, after two warm-up frames."""
    import taichi as ti

    from taichand.hand import HandModel
    from taichand.tracker import Tracker, TrackerSettings

    model = HandModel()
    rig, seq, data = rgbd_frames(model, *size, frames + 2)
    tr = Tracker(model, rig, TrackerSettings(particles=64, generations=25, tile=tile), init_pose=seq.poses[0])
    for n in range(2):
        tr.track(images=data[n][0], depths=data[n][1])
    ti.sync()
    ti.profiler.clear_kernel_profiler_info()
    wall = []
    for n in range(2, frames + 2):
        t0 = time.perf_counter()
        tr.track(images=data[n][0], depths=data[n][1])
        wall.append(time.perf_counter() - t0)
    kernels_ms = ti.profiler.get_kernel_profiler_total_time() * 1e3 / frames
    frame_ms = 1e3 * sum(wall) / frames
    print(f"  profile   {arch:6s} 1 RGB-D view {size[0]}x{size[1]}, 64 x 25, tile {tile}, {frames} multiframes: "
          f"{frame_ms:.1f} ms per multiframe, kernels {kernels_ms:.1f} ms, host {frame_ms - kernels_ms:.1f} ms")
    ti.profiler.print_kernel_profiler_info("count")
    return [{"kernel": "profile-track-rgbd", "arch": arch, "particles": 64, "generations": 25, "views": 1, "tile": tile,
             "image": list(size), "frames": frames, "frame_ms": frame_ms, "kernels_ms": kernels_ms,
             "host_ms": frame_ms - kernels_ms, "tiles_per_second": None}]


def bench_startup(arch):
    """Start-up in fresh processes: an empty offline cache, then the same cache warm. Each child
    (kernels/startup.py) builds a tracker and tracks its first multiframe, then trackers of other
    sizes in the same process; then the 2-frame ``apps.track`` command, cold and warm."""
    import tempfile

    from kernels.startup import cache_entries

    out = []
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory(prefix="taichand-startup-") as tmp:
        env = {**os.environ, "TI_OFFLINE_CACHE_FILE_PATH": str(Path(tmp) / "cache"), "PYTHONUNBUFFERED": "1"}
        for cache in ("empty", "warm"):
            res = Path(tmp) / f"{cache}.json"
            before = cache_entries(Path(tmp) / "cache")
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "kernels.startup", "--arch", arch, "--out", str(res)], cwd=root,
                           env=env, check=True)
            rec = json.loads(res.read_text())
            rec["kernels_compiled"] = cache_entries(Path(tmp) / "cache") - before
            out.append({"kernel": "startup", "arch": arch, "cache": cache, "process_s": time.perf_counter() - t0,
                        "tiles_per_second": None, **rec})
            print(f"  startup   {arch:6s} {cache} cache: process start to first frame {rec['process_to_first_frame_s']:.1f} s "
                  f"(import {rec['import_s']:.2f} s, init {rec['init_s']:.2f} s); the process compiled "
                  f"{rec['kernels_compiled']} kernels", flush=True)
        cmd = [sys.executable, "-m", "apps.track", "--arch", arch, "--frames", "2", "--particles", "32", "--generations",
               "10", "--views", "4", "--save", str(Path(tmp) / "run.rrd"), "--out", str(Path(tmp) / "poses.jsonl")]
        env["TI_OFFLINE_CACHE_FILE_PATH"] = str(Path(tmp) / "cache-command")
        for cache in ("empty", "warm"):
            t0 = time.perf_counter()
            subprocess.run(cmd, cwd=root, env=env, check=True, stdout=subprocess.DEVNULL)
            dt = time.perf_counter() - t0
            out.append({"kernel": "startup_command", "arch": arch, "cache": cache, "command": " ".join(cmd[1:]),
                        "wall_s": dt, "tiles_per_second": None})
            print(f"  startup   {arch:6s} {cache} cache: python -m apps.track --frames 2 --particles 32 --generations 10 "
                  f"--views 4: {dt:.1f} s", flush=True)
    return out


# ----------------------------------------------------------------------------- report
def table1(records) -> str:
    tr = [r for r in records if r["kernel"] == "track"]
    if not tr:
        return ""
    lines = []
    for arch in sorted({r["arch"] for r in tr}):
        lines.append(f"\nTable 1 on {arch} (multiframes per second, ours / paper, ratio; error over the benchmark frames):")
        views = sorted({r["views"] for r in tr if r["arch"] == arch})
        lines.append("| particles | generations | " + " | ".join(f"{v} views" for v in views) + " |")
        lines.append("| --- | --- | " + " | ".join("---" for _ in views) + " |")
        for Pn in sorted({r["particles"] for r in tr if r["arch"] == arch}):
            for G in sorted({r["generations"] for r in tr if r["arch"] == arch and r["particles"] == Pn}):
                cells = []
                for V in views:
                    m = [r for r in tr if (r["arch"], r["particles"], r["generations"], r["views"]) == (arch, Pn, G, V)]
                    if not m:
                        cells.append("")
                        continue
                    r = m[0]
                    cell = f"{r['frames_per_second']:.2f}"
                    if r["paper_fps"]:
                        cell += f" / {r['paper_fps']:.2f} (x{r['ratio_to_paper']:.1f})"
                    cells.append(cell + f", {r['mean_error_mm']:.1f} mm")
                lines.append(f"| {Pn} | {G} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m kernels.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", nargs="?", default="all", choices=["render", "objective", "pso", "tiles", "track", "depth", "graph", "memory", "startup", "profile", "all"])
    p.add_argument("--arch", default="cpu", help="cpu, vulkan, cuda or all (missing backends are reported as skipped)")
    p.add_argument("--particles", type=int, nargs="+", default=[16, 64, 128])
    p.add_argument("--views", type=int, nargs="+", default=[2, 4, 8])
    p.add_argument("--tiles", type=int, nargs="+", default=[32, 64, 128])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--track-frames", type=int, default=8, help="timed multiframes per Table 1 cell (after one warm-up)")
    p.add_argument("--track-rounds", type=int, default=1,
                   help="time the Table 1 grid this many times, cell after cell in each round; a cell's figure is "
                        "the median of its rounds (spreads a shared machine's slow stretches; default 1)")
    p.add_argument("--track-particles", type=int, nargs="+", default=[16, 128])
    p.add_argument("--track-generations", type=int, nargs="+", default=list(TABLE1_GENERATIONS))
    p.add_argument("--track-tiles", type=int, nargs="+", default=[64],
                   help="tile edge(s) of the whole-tracker benchmarks (Table 1 and the RGB-D tracker)")
    p.add_argument("--frames", type=int, default=10000, help="memory run length")
    p.add_argument("--quick", action="store_true", help="a reduced grid (P 16 64, V 2 8, S 64; Table 1 at 15 and 40 generations)")
    p.add_argument("--json", type=Path, default=None, help="output file (default kernels/results/<what>-<arch>.json; docs/results.md cites these)")
    args = p.parse_args(argv)
    if args.quick:
        args.particles, args.views, args.tiles = [16, 64], [2, 8], [64]
        args.track_generations, args.track_frames = [15, 40], 4
    if args.track_rounds < 1 or args.track_frames < 1:
        p.error("--track-rounds and --track-frames must be >= 1")
    for name in ("particles", "views", "tiles", "track_particles", "track_generations", "track_tiles"):
        if any(v < 1 for v in getattr(args, name)):
            p.error(f"--{name.replace('_', '-')} must all be >= 1, got {getattr(args, name)}")
    if args.repeats < 1 or args.frames < 1:
        p.error("--repeats and --frames must be >= 1")
    archs = ARCHS if args.arch == "all" else (args.arch,)
    for a in archs:
        if a not in ARCHS:
            p.error(f"unknown arch {a!r}; valid: {', '.join(ARCHS)}, all")

    import taichand

    grid = {"particles": args.particles, "views": args.views, "tiles": args.tiles}
    what = ["render", "objective", "pso", "tiles", "track", "depth"] if args.what == "all" else [args.what]
    records, skipped, meta = [], [], None
    for arch in archs:
        try:
            taichand.init(arch, **({"kernel_profiler": True} if args.what == "profile" else {}))
        except taichand.BackendUnavailable as e:
            print(f"[{arch}] skipped: {e}")
            skipped.append({"arch": arch, "reason": str(e)})
            continue
        meta = meta or machine()
        print(f"[{arch}] {meta['cpu']} ({meta['cores']} cores), Taichi {meta['taichi']}, commit {meta['commit']}")
        cache = {}

        def scenes(V):
            if V not in cache:
                cache[V] = Scene(V)
            return cache[V]

        if "render" in what:
            records += bench_render(arch, grid, args.repeats, scenes)
        if "objective" in what:
            obj = bench_render(arch, grid, args.repeats, scenes, objective=True)
            records += obj + bench_numpy_baseline(arch, scenes, obj)
        if "pso" in what:
            records += bench_pso(arch, grid, args.repeats)
        if "tiles" in what:
            records += bench_tiles(arch, grid, args.repeats, scenes)
        if "track" in what:
            cells = [(Pn, G, V) for Pn in args.track_particles for G in args.track_generations for V in args.views]
            for S in args.track_tiles:
                records += bench_track(arch, cells, args.track_frames, S, args.track_rounds)
        if "depth" in what:
            records += bench_depth(arch, grid, args.repeats, args.track_frames, track_tiles=args.track_tiles)
        if "graph" in what:
            records += bench_graph(arch, grid, args.repeats)
        if "memory" in what:
            records += bench_memory(arch, args.frames)
        if "startup" in what:
            records += bench_startup(arch)
        if "profile" in what:
            records += bench_profile(arch, scenes, args.particles[-1], args.views[len(args.views) // 2], args.tiles[len(args.tiles) // 2])
            records += bench_profile_track(arch, args.track_frames, args.track_tiles[-1])
    print(table1(records))
    out = args.json or Path(__file__).parent / "results" / f"{args.what}-{args.arch}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": meta or machine(), "skipped": skipped, "records": records}, indent=1))
    print(f"results: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
