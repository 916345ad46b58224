"""Reproduce the paper's quantitative evaluation (Sec. 3.1, Fig. 3, Table 1) on the synthetic sequence.

Studies (--only picks some; default all):
  targets   the tracker issue's three checks on the whole sequence: 8 views 64x25; 2 views 16x20;
            8 views 64x25 with 10 % skin noise
  budget    error and mean E against particles x generations, 2 and 8 views   (Fig. 3 a-d)
  views     error and mean E against the number of views                      (Fig. 3 e-f)
  noise     error and mean E against segmentation noise, 8 views              (Fig. 3 g-h)
  table1    multiframes per second for every Table 1 cell, beside the paper's
  depth     RGB-D views (docs/design.md, "Depth views"): 1 and 2 views at 64x25, noise-free and
            with the sensor model, the edge term kept or dropped, from the true and from an
            automatic first pose; 1 and 2 colour-only views beside them
  stereo    a short-baseline pair (12 cm apart, 62 cm from the hand, both facing the back of the
            hand) at 64x25, colour only and with the sensor model's depth in both

Every run but the depth study's "auto" ones starts from the true first pose. Writes results.csv, table.md, one PNG per study
(needs matplotlib: pip install 'taichand[plots]') and experiments.rrd (per-frame error and E of
every run) into --out. --quick runs a reduced grid on fewer frames in a few minutes.

Every run of every study but table1 is one cell: one task of taichand.batch's Runner
(docs/batch.md), all studies' cells in one batch; results are added in the grid's order whatever
order they finish in. --workers 1 (default) runs them in this process, without Ray; --workers N
on N local Ray worker processes (pip install 'taichand[ray]'); --address auto|HOST:PORT on a
running Ray cluster (every node needs taichand installed; the results come back to this
process, which writes every file). Each worker renders the synthetic sequence once and keeps it
for all its cells.
Resume: each finished cell is saved as --out/runs/<cell>.json; running the same command again
loads the cells whose file records the same settings instead of running them (--redo: run all;
a file records settings, not the code: after an update that changes a default, use --redo).
A cell that fails is reported with its one-line error at the end (its traceback in
runs/<cell>.error.txt), the others still finish, and the exit status is 1 (0: all ran; 2: bad
options; 130: interrupted, what finished is saved). table1 always runs in this process.

Examples:
  python -m apps.experiments --quick                                    # every study, reduced, in this process
  python -m apps.experiments --only budget views noise --workers 8 --threads-per-worker 2
  python -m apps.experiments --only depth --address auto --arch cuda    # on a Ray cluster, one GPU per worker
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

from apps import file_in_the_way
from apps.synth import RENDERERS

STUDIES = ("targets", "budget", "views", "noise", "table1", "depth", "stereo")
EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 1, 2, 130
#: Cameras of the 8-ring that carry a depth sensor in the depth study (view_subset(1) and (2)).
DEPTH_CAMERAS = (0, 5)

#: The six reference points of the error (HandModel.reference_points): results.csv gives each
#: one's mean error as <name>_mm (empty for runs saved before these columns), so a run shows
#: which finger its error comes from. taichand.metrics.POINT_NAMES' (kept here so --help does not
#: import Taichi; a test checks they agree).
POINT_NAMES = ("thumb", "index", "middle", "ring", "little", "palm")


class PairCache:
    """The short-baseline pair of the stereo study, with the same interface as ObservationCache
    (rendered per frame: two views are cheap)."""

    def __init__(self, model, frames: int, renderer: str = "quadrics"):
        from taichand.camera import Camera, CameraRig
        from taichand.synth import SyntheticSequence

        self.rig8 = CameraRig([Camera.look_at("left", (-60.0, -150.0, 620.0), (0.0, 0.0, 0.0), 320, 240),
                               Camera.look_at("right", (60.0, -150.0, 620.0), (0.0, 0.0, 0.0), 320, 240)])
        self.seq = SyntheticSequence(model, self.rig8, num_frames=frames, renderer=renderer)
        self.frames = frames

    def observations(self, n: int, views, noise: float, seed: int = 0, depth=None):
        obs = self.seq.frame(n).observations
        if depth is not None:
            rng = np.random.default_rng([seed, n, 7])
            obs = [o._replace(depth=depth.measure(self.seq.scene.last_z[v], rng).astype(np.float32))
                   for v, o in enumerate(obs)]
        return [obs[v] for v in views]


class ObservationCache:
    """Clean observations of the synthetic sequence, rendered once and shared by every run
    (``renderer``: SyntheticSequence's, "capsules" for a hand the tracker's model did not draw)."""

    def __init__(self, model, frames: int, renderer: str = "quadrics"):
        from taichand.synth import SyntheticSequence, default_rig

        self.rig8 = default_rig(8)
        self.seq = SyntheticSequence(model, self.rig8, num_frames=frames, renderer=renderer)
        self.frames = frames
        self._maps = None
        self._z = None  # per frame, the hand's z maps of DEPTH_CAMERAS (mm, inf off the hand)

    def maps(self):
        if self._maps is None:
            from tqdm import tqdm

            self._maps, self._z = [], []
            for n in tqdm(range(self.frames), desc="rendering observations", unit="frame", leave=False):
                obs = self.seq.frame(n).observations
                self._maps.append([(o.skin, o.edges) for o in obs])
                self._z.append({v: self.seq.scene.last_z[v] for v in DEPTH_CAMERAS})
        return self._maps

    def observations(self, n: int, views: list[int], noise: float, seed: int = 0, depth=None):
        """The views' observations of frame n; ``depth``: a DepthSensor for the views in
        DEPTH_CAMERAS (seeded per frame and view)."""
        from taichand.cues import Observation, distance_transform, noisy_observation

        out = []
        maps = self.maps()
        for v in views:
            skin, edges = maps[n][v]
            o = Observation(skin, edges, distance_transform(edges))
            if noise > 0:
                o = noisy_observation(o, noise, np.random.default_rng([seed, n, v]))
            if depth is not None and v in DEPTH_CAMERAS:
                z = depth.measure(self._z[n][v], np.random.default_rng([seed, n, v, 7]))
                o = o._replace(depth=z.astype(np.float32))
            out.append(o)
        return out


def smoothed_cell(row) -> str:
    """A row's smoothed error for the tables ('-' for runs saved before it was measured)."""
    return "-" if row.get("smoothed_error_mm") is None else f"{row['smoothed_error_mm']:.2f}"


def run_sequence(cache, model, views: int, particles: int, generations: int, noise: float = 0.0, tile: int = 64,
                 seed: int = 0, label: str = "", depth=None, objective=None, init: str = "true",
                 tracker: dict | None = None, segment: str = "auto") -> dict:
    from tqdm import tqdm

    from taichand.batch import report_progress
    from taichand.cues import DepthSettings
    from taichand.metrics import summarize
    from taichand.smoothing import PoseSmoother
    from taichand.synth import view_subset
    from taichand.tracker import Tracker, TrackerSettings

    idx = view_subset(views) if isinstance(views, int) else list(views)
    rig = cache.rig8.subset(idx)
    extra = {} if objective is None else {"objective": objective}
    extra["depth"] = DepthSettings(segment=segment)
    settings = apply_overrides(TrackerSettings(particles=particles, generations=generations, tile=tile, seed=seed, **extra),
                               tracker or {})
    tr = Tracker(model, rig, settings, init_pose=cache.seq.poses[0] if init == "true" else None)
    smoother = PoseSmoother(model)  # what apps.track writes for a recorded source
    est, smoothed, scores, statuses = [], [], [], []
    t0 = time.perf_counter()
    for n in tqdm(range(cache.frames), desc=label, unit="frame", leave=False):
        e = tr.step(cache.observations(n, idx, noise, seed, depth))
        est.append(e.reference_points)
        smoothed += [r.reference_points for r in smoother.push(e)]
        scores.append(e.score if e.score is not None else np.nan)
        statuses.append(e.status)
        report_progress(1)  # the Runner's bar counts frames (a no-op outside a task)
    wall = time.perf_counter() - t0
    smoothed += [r.reference_points for r in smoother.flush()]
    truth = model.reference_points(cache.seq.poses[:cache.frames])
    s = summarize(np.array(est), truth)
    return {"seed": seed, "views": len(idx), "particles": particles, "generations": generations, "noise": noise, "tile": tile,
            "frames": cache.frames, "mean_error_mm": s.mean_mm, "smoothed_error_mm": summarize(np.array(smoothed), truth).mean_mm,
            "mean_E": float(np.nanmean(scores)),
            "share_under_10mm": s.share_under_10mm, "share_under_20mm": s.share_under_20mm,
            "fps": cache.frames / wall, "per_frame_error_mm": s.per_frame_mm.tolist(), "per_frame_E": scores,
            **{f"{name}_mm": float(e) for name, e in zip(POINT_NAMES, s.per_point_mm.mean(axis=0))},
            "depth": "none" if depth is None else ("noise-free" if depth.noise_scale == 0 else "sensor"),
            "depth_view_edges": float(tr.settings.objective.depth_view_edges), "init": init,
            "hold_tolerance": float(tr.settings.hold_tolerance),
            "overrides": ";".join([f"{k}={v:g}" for k, v in sorted((tracker or {}).items())]
                                  + ([f"segment={segment}"] if segment != "auto" else [])),
            "lost_frames": int(sum(st in ("lost",) for st in statuses))}


#: Per process (each Ray worker, or this process with --workers 1): (HandModel, cache) by what
#: defines the cache, ("ring" | "pair", frames, renderer). The ring's clean observations are
#: rendered once per process and shared by all its cells.
_CACHES: dict = {}


def cell_cache(kind: str, frames: int, renderer: str = "quadrics"):
    """This process's (model, cache) for ``kind`` "ring" (ObservationCache, the 8-view ring) or
    "pair" (PairCache, the stereo study's pair), drawn by ``renderer``, made on first use."""
    key = (kind, int(frames), str(renderer))
    if key not in _CACHES:
        from taichand.hand import HandModel

        model = HandModel()
        if kind == "ring":
            _CACHES[key] = (model, ObservationCache(model, int(frames), renderer))
        elif kind == "pair":
            _CACHES[key] = (model, PairCache(model, int(frames), renderer))
        else:
            raise ValueError(f"unknown cache kind {kind!r} (ring or pair)")
    return _CACHES[key]


def cell_spec(frames: int, views, particles: int, generations: int, noise: float = 0.0, tile: int = 64, seed: int = 0,
              depth=None, depth_view_edges: float | None = None, init: str = "true", cache: str = "ring",
              label: str = "", tracker: dict | None = None, segment: str = "auto", renderer: str = "quadrics") -> dict:
    """One cell's task spec: plain data only (it travels to a Ray worker and into runs/*.json).
    depth: None or a DepthSensor (stored as its fields); depth_view_edges: None = the default
    objective, else ObjectiveSettings(depth_view_edges=...); tracker: TrackerSettings fields to
    override (plain numbers; stored only when given, so older runs/*.json still match); segment:
    DepthSettings.segment (stored only when not "auto", the default, likewise: runs saved when
    "skin" was the default match it, as on this synthetic skin-coloured hand "auto" segments by
    skin in every run, tests/test_depth.py); renderer: what draws the hand (stored only when not
    "quadrics", likewise)."""
    import dataclasses

    return {"cache": cache, "frames": int(frames), "views": list(views) if not isinstance(views, int) else int(views),
            "particles": int(particles), "generations": int(generations), "noise": float(noise), "tile": int(tile),
            "seed": int(seed), "depth": None if depth is None else dataclasses.asdict(depth),
            "depth_view_edges": None if depth_view_edges is None else float(depth_view_edges), "init": str(init),
            "label": str(label), **({"tracker": dict(tracker)} if tracker else {}),
            **({"segment": str(segment)} if segment != "auto" else {}),
            **({"renderer": str(renderer)} if renderer != "quadrics" else {})}


def run_cell(spec: dict) -> dict:
    """The Runner's task (``"apps.experiments:run_cell"``): one run of run_sequence from a
    :func:`cell_spec`, on this process's cached observations."""
    model, cache = cell_cache(spec.get("cache", "ring"), spec["frames"], spec.get("renderer", "quadrics"))
    depth = objective = None
    if spec.get("depth") is not None:
        from taichand.synth import DepthSensor

        depth = DepthSensor(**spec["depth"])
    if spec.get("depth_view_edges") is not None:
        from taichand.objective import ObjectiveSettings

        objective = ObjectiveSettings(depth_view_edges=spec["depth_view_edges"])
    views = spec["views"] if isinstance(spec["views"], int) else list(spec["views"])
    return run_sequence(cache, model, views, spec["particles"], spec["generations"], spec.get("noise", 0.0),
                        tile=spec.get("tile", 64), seed=spec.get("seed", 0), label=spec.get("label", ""), depth=depth,
                        objective=objective, init=spec.get("init", "true"), tracker=spec.get("tracker"),
                        segment=spec.get("segment", "auto"))


def plot(rows, study, x, series, path):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print(f"  (matplotlib not installed: no {path.name}; pip install 'taichand[plots]')")
        return
    if not any(r["study"] == study for r in rows):
        return
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for key, label in series:
        sub = sorted([r for r in rows if r["study"] == study and key(r)], key=lambda r: r[x])
        if not sub:
            continue
        xs = [r[x] for r in sub]
        axes[0].plot(xs, [r["mean_E"] for r in sub], "o-", label=label)
        axes[1].plot(xs, [r["mean_error_mm"] for r in sub], "o-", label=label)
    axes[0].set_ylabel("mean score E")
    axes[1].set_ylabel("mean error (mm)")
    for ax in axes:
        ax.set_xlabel(x)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    frames = next((r["frames"] for r in rows if r["study"] == study), "?")
    fig.suptitle(f"taichand: {study} (synthetic sequence, {frames} frames)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def cell_name(study: str, spec: dict, depth_name: str | None = None) -> str:
    """A cell's task name (also its runs/<name>.json): the study and what sets the cell apart."""
    v = spec["views"] if isinstance(spec["views"], int) else len(spec["views"])
    parts = [study, f"V{v}", f"{spec['particles']}x{spec['generations']}"]
    if spec["noise"]:
        parts.append(f"N{100 * spec['noise']:g}")
    if spec["tile"] != 64:
        parts.append(f"T{spec['tile']}")
    if study in ("depth", "stereo"):
        parts.append(depth_name or ("rgb" if spec["depth"] is None else "rgbd"))
    if spec["depth_view_edges"] is not None:
        parts.append(f"edges{spec['depth_view_edges']:g}")
    if spec["init"] != "true":
        parts.append(spec["init"])
    for k, v in sorted(spec.get("tracker", {}).items()):
        parts.append(f"{k}{v:g}")
    if spec.get("segment", "auto") != "auto":
        parts.append(f"seg{spec['segment']}")
    if spec.get("renderer", "quadrics") != "quadrics":
        parts.append(spec["renderer"])
    return "-".join(parts + [f"s{spec['seed']}"])


def parse_overrides(items) -> dict:
    """``["NAME=VALUE", ...]`` -> {NAME: number} for numeric TrackerSettings fields, and
    ``objective.NAME`` / ``depth.NAME`` for numeric fields of its ObjectiveSettings /
    DepthSettings (``--set objective.occlusion_margin_mm=0``); ValueError naming the item
    otherwise. :func:`apply_overrides` puts them into a TrackerSettings."""
    import dataclasses

    from taichand.cues import DepthSettings
    from taichand.objective import ObjectiveSettings
    from taichand.tracker import TrackerSettings

    cell_fields = {"particles", "generations", "tile", "seed"}  # each study's cells set these
    # Field annotations are strings (postponed evaluation); "int | None" fields take whole numbers.
    kinds = {"int": int, "int | None": int, "float": float, "float | None": float}
    numeric = {}
    for prefix, cls in (("", TrackerSettings), ("objective.", ObjectiveSettings), ("depth.", DepthSettings)):
        for f in dataclasses.fields(cls):  # annotations are strings or types, by module
            kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
            if f.name not in cell_fields and kind in kinds:
                numeric[prefix + f.name] = kinds[kind]
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in numeric:
            raise ValueError(f"{item!r}: expected NAME=VALUE with NAME one of {', '.join(sorted(numeric))}")
        try:
            number = float(value)
        except ValueError:
            raise ValueError(f"{item!r}: {value!r} is not a number") from None
        if numeric[name] is int and number != int(number):
            raise ValueError(f"{item!r}: {name} takes a whole number")
        out[name] = numeric[name](number)
    return out


def apply_overrides(settings, overrides: dict):
    """``settings`` (a TrackerSettings) with :func:`parse_overrides`' result applied: NAME to its
    own fields, GROUP.NAME to those of its ``objective`` / ``depth`` settings."""
    from dataclasses import replace

    nested = {}
    for key, value in overrides.items():
        group, _, name = key.rpartition(".")
        nested.setdefault(group, {})[name] = value
    out = replace(settings, **nested.pop("", {}))
    for group, fields in nested.items():
        out = replace(out, **{group: replace(getattr(out, group), **fields)})
    return out


def grid_cells(args, frames: int) -> list[tuple[str, str, dict]]:
    """Every cell of the grid studies in args.only, in the order their rows are added:
    (study, task name, cell_spec)."""
    from taichand.objective import ObjectiveSettings
    from taichand.synth import DepthSensor

    q = args.quick
    seeds = list(dict.fromkeys(args.seeds or [args.seed]))  # a seed given twice is one cell
    cells = []

    tracker = dict(args.tracker_overrides)
    if args.hold_tolerance is not None:
        tracker["hold_tolerance"] = float(args.hold_tolerance)

    def cell(study, depth_name=None, **kw):
        if args.tile is not None:
            kw["tile"] = args.tile
        spec = cell_spec(frames, tracker=tracker, segment=args.segment, renderer=args.renderer, **kw)
        cells.append((study, cell_name(study, spec, depth_name), spec))

    if "targets" in args.only:
        settings = {"8": (8, 64, 25, 0.0), "2": (2, 16, 20, 0.0), "8noise": (8, 64, 25, 0.10)}
        for V, Pn, G, noise in (settings[t] for t in dict.fromkeys(args.targets)):
            for sd in seeds:
                cell("targets", views=V, particles=Pn, generations=G, noise=noise, seed=sd,
                     label=f"targets V{V} {Pn}x{G} seed {sd}")
    if "budget" in args.only:
        for V in args.budget_views:
            for Pn in ((16, 64) if q else (16, 32, 64, 128)):
                for G in ((10, 25) if q else (10, 20, 30, 40)):
                    cell("budget", views=V, particles=Pn, generations=G, seed=args.seed, label=f"budget V{V} {Pn}x{G}")
    if "views" in args.only:
        Pn, G = (32, 15) if q else (128, 35)
        for V in (args.view_counts or ((1, 2, 4, 8) if q else range(1, 9))):
            cell("views", views=V, particles=Pn, generations=G, seed=args.seed, label=f"views V{V}")
    if "noise" in args.only:
        Pn, G = (32, 15) if q else (128, 35)
        levels = [p / 100 for p in args.noise_levels] if args.noise_levels else None
        for noise in (levels or ((0.0, 0.1, 0.3) if q else (0.0, 0.05, 0.1, 0.2, 0.3, 0.4))):
            cell("noise", views=8, particles=Pn, generations=G, noise=noise, seed=args.seed, label=f"noise {noise:.2f}")
    if "depth" in args.only:
        sensors = {"noise-free": DepthSensor(noise_scale=0.0), "sensor": DepthSensor()}
        if args.depth_set == "all":  # the edge term kept (1) or dropped (0), colour-only beside
            runs = [(V, None, 1.0, "true") for V in (1, 2)]
            runs += [(V, d, e, "true") for V in (1, 2) for d in ("noise-free", "sensor") for e in (0.0, 1.0)]
            runs += [(1, "sensor", e, "auto") for e in (0.0, 1.0)]
        else:  # the targets at the default edge weight
            e = ObjectiveSettings().depth_view_edges
            runs = [(1, "sensor", e, "true"), (1, "sensor", e, "auto"), (2, "noise-free", e, "true"), (2, "sensor", e, "true")]
        if q:
            runs = [r for r in runs if r[0] == 1]
        for V, d, e, init in runs:
            for sd in seeds:
                cell("depth", depth_name=d or "rgb", views=V, particles=64, generations=25, seed=sd,
                     depth=None if d is None else sensors[d], depth_view_edges=e, init=init,
                     label=f"depth V{V} {d} edges {e:g} {init} seed {sd}")
    if "stereo" in args.only:
        for d in (None, DepthSensor()):
            for sd in seeds:
                cell("stereo", views=[0, 1], particles=64, generations=25, seed=sd, depth=d, cache="pair",
                     label=f"stereo {'rgb-d' if d else 'rgb'} seed {sd}")
    return cells


def cell_cost(spec: dict) -> float:
    """A cell's expected tracking time, up to a constant: frames x particles x generations x
    views, x (1 + noise) (noisy maps measured up to twice as slow at 30 %)."""
    v = spec["views"] if isinstance(spec["views"], int) else len(spec["views"])
    return spec["frames"] * spec["particles"] * spec["generations"] * v * (1 + 3 * spec.get("noise", 0.0))


def _run_key(spec: dict, arch: str) -> dict:
    """What a saved cell must record for a rerun to load it (the label only names a bar)."""
    return json.loads(json.dumps({"arch": arch, **{k: v for k, v in spec.items() if k != "label"}}))


def load_run(path: Path, spec: dict, arch: str) -> dict | None:
    """The result saved in ``path`` if it was run with these settings (else None: run it)."""
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(saved, dict) or saved.get("key") != _run_key(spec, arch) or not isinstance(saved.get("result"), dict):
        return None
    return saved["result"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m apps.experiments", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("recordings/experiments"), help="output folder")
    p.add_argument("--only", nargs="+", choices=STUDIES, default=list(STUDIES))
    p.add_argument("--frames", type=int, default=None, help="frames of the sequence per run (default 360; --quick 40)")
    p.add_argument("--quick", action="store_true", help="reduced grids on 40 frames")
    p.add_argument("--arch", default=None, help="Taichi backend (default: $TAICHAND_ARCH or auto)")
    p.add_argument("--seed", type=int, default=0, help="tracker seed of every run")
    p.add_argument("--targets", nargs="+", choices=("8", "2", "8noise"), default=["8", "2", "8noise"],
                   help="targets study: which of its settings (8 views 64x25, 2 views 16x20, 8 views with noise)")
    p.add_argument("--seeds", type=int, nargs="+", default=None,
                   help="targets, depth and stereo studies: run each setting once per seed (default: --seed); "
                        "table.md gives the mean")
    p.add_argument("--hold-tolerance", type=float, default=None, metavar="T",
                   help="every run: TrackerSettings.hold_tolerance (default: the tracker's; -1 = fingers never held)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                   help="every run: a numeric TrackerSettings field, or objective.NAME / depth.NAME of its "
                        "ObjectiveSettings / DepthSettings (repeatable), e.g. --set jump_particles=6; "
                        "stored in each cell's spec, name and results.csv")
    p.add_argument("--segment", choices=("auto", "skin", "depth"), default="auto",
                   help="every run: what depth views find the hand in (DepthSettings.segment): skin colour within "
                        "the depth band, the depth alone, or 'auto' (default: skin unless the skin map misses the "
                        "hand); stored in each cell's spec and name when not auto")
    p.add_argument("--renderer", choices=RENDERERS, default=RENDERERS[0],
                   help="what draws the synthetic hand: the tracker's own quadrics (default) or taichand.capsules' "
                        "other geometry on the same skeleton (a hand the model cannot match exactly)")
    p.add_argument("--budget-views", type=int, nargs="+", default=[2, 8], choices=range(1, 9), metavar="V",
                   help="budget study: the view counts of its particles x generations grids (default 2 8, the paper's)")
    p.add_argument("--view-counts", type=int, nargs="+", default=None, choices=range(1, 9), metavar="V",
                   help="views study: the view counts to run (default 1-8; --quick 1 2 4 8)")
    p.add_argument("--noise-levels", type=float, nargs="+", default=None, metavar="PCT",
                   help="noise study: skin-noise levels in percent of the map's pixels (default 0 5 10 20 30 40; "
                        "--quick 0 10 30); the edge maps get a third of it, as in the paper")
    p.add_argument("--tile", type=int, default=None, metavar="S",
                   help="every run: the tile edge in pixels (default 64, the tracker's; cell names gain T<S>)")
    p.add_argument("--depth-set", choices=("all", "targets"), default="all",
                   help="depth study: every variant (edge term on / off, colour-only beside), or only the targets' "
                        "settings at the default edge weight")
    r = p.add_argument_group("running (the grid studies' cells; table1 always runs in this process)")
    r.add_argument("--workers", type=int, default=None,
                   help="worker processes: 1 = in this process (default; also without Ray); N > 1 = a local Ray "
                        "instance; with --address, default: as many as the cluster's CPUs (GPUs for cuda) allow")
    r.add_argument("--address", default=None, metavar="auto|HOST:PORT", help="run the cells on this Ray cluster")
    r.add_argument("--threads-per-worker", type=int, default=None,
                   help="Taichi CPU threads per Ray worker (TI_CPU_MAX_NUM_THREADS; default Taichi's: all cores)")
    r.add_argument("--redo", action="store_true", help="run every cell, also those saved in --out/runs by an earlier run")
    args = p.parse_args(argv)
    frames = args.frames if args.frames is not None else (40 if args.quick else 360)
    if frames < 2:
        print("error: --frames must be >= 2", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.workers is not None and args.workers < 1:
        print("error: --workers must be >= 1", file=sys.stderr)
        return EXIT_BAD_INPUT
    if any(s < 0 for s in (args.seeds or [args.seed])):
        print("error: --seed / --seeds must be >= 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    if problem := file_in_the_way(args.out):
        print(f"error: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.noise_levels and not all(0 <= n < 100 for n in args.noise_levels):
        print("error: --noise-levels must lie in [0, 100) percent", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        args.tracker_overrides = parse_overrides(args.overrides)
    except ValueError as e:
        print(f"error: --set: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    from taichand.tracker import TrackerSettings

    try:  # every cell's tracker takes these: refused here, before any folder or run exists
        apply_overrides(TrackerSettings(**{k: v for k, v in (("tile", args.tile), ("hold_tolerance", args.hold_tolerance))
                                           if v is not None}), args.tracker_overrides)
    except ValueError as e:
        print(f"error: --tile / --hold-tolerance / --set: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT

    import rerun as rr
    from tqdm import tqdm

    import taichand
    from taichand.batch import Runner, Task, atomic_write_text, json_default

    arch = taichand.init(args.arch)
    args.out.mkdir(parents=True, exist_ok=True)
    rec = rr.RecordingStream("taichand_experiments")
    rec.save(str(args.out / "experiments.rrd"))
    rows = []

    def add(study, r):
        r = {"study": study, "arch": arch, **r}
        rows.append(r)
        name = f"{study}/V{r['views']}_P{r['particles']}_G{r['generations']}_N{int(100 * r['noise'])}_S{r['seed']}"
        if study in ("depth", "stereo"):
            name += f"_{r['depth']}_edges{r['depth_view_edges']:g}_{r['init']}"
        for n, (e, s) in enumerate(zip(r["per_frame_error_mm"], r["per_frame_E"])):
            rec.set_time("frame", sequence=n)
            rec.log(f"experiments/{name}/error_mm", rr.Scalars(e))
            rec.log(f"experiments/{name}/E", rr.Scalars(float(s)))
        tqdm.write(f"  {study:8s} seed={r['seed']} V={r['views']} P={r['particles']:3d} G={r['generations']:2d} "
                   f"noise={100 * r['noise']:4.1f}% depth={r['depth']} edges={r['depth_view_edges']:g} init={r['init']}: "
                   f"error {r['mean_error_mm']:6.2f} mm, E {r['mean_E']:7.2f}, {r['fps']:.2f} fps"
                   + ("" if "thumb_mm" not in r else
                      " (" + ", ".join(f"{name} {r[name + '_mm']:.1f}" for name in POINT_NAMES) + " mm)"))
        sys.stdout.flush()
        write()

    def write():
        keys = ["study", "arch", "seed", "views", "particles", "generations", "noise", "tile", "frames", "depth",
                "depth_view_edges", "init", "hold_tolerance", "overrides", "mean_error_mm", "smoothed_error_mm", "mean_E",
                "share_under_10mm",
                "share_under_20mm", "lost_frames", "fps", *(f"{name}_mm" for name in POINT_NAMES)]
        with open(args.out / "results.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)

    # The grid studies: one task per cell, all on one Runner; rows are added in the grid's order.
    q = args.quick
    cells = grid_cells(args, frames)
    runs = args.out / "runs"
    if cells:
        runs.mkdir(exist_ok=True)
    finished: dict[str, dict | None] = {}  # task name -> result (None: failed)
    # Cells of two studies with the same settings (the noise study's 0 % and the views study's 8
    # views, both at 128 x 35) run once; the later one takes the first one's result.
    same_as: dict[str, str] = {}
    first_by_key: dict[str, str] = {}
    for study, name, spec in cells:
        key = json.dumps(_run_key(spec, arch), sort_keys=True)
        if first_by_key.setdefault(key, name) != name:
            same_as[name] = first_by_key[key]
    for study, name, spec in cells:
        prev = None if args.redo else load_run(runs / f"{same_as.get(name, name)}.json", spec, arch)
        if prev is not None:
            finished[name] = prev
    loaded = len(finished)
    if loaded:
        print(f"{loaded} of {len(cells)} cells loaded from {runs} (finished by an earlier run; --redo runs them again)")
    by_name = {name: (study, spec) for study, name, spec in cells}
    failed: list[tuple[str, str]] = []
    emitted = 0

    def emit(upto_gaps: bool = False):
        nonlocal emitted
        while emitted < len(cells):
            study, name, _ = cells[emitted]
            if name not in finished and same_as.get(name) in finished:
                finished[name] = finished[same_as[name]]
            if name not in finished and not upto_gaps:
                return
            emitted += 1
            if finished.get(name) is not None:
                add(study, finished[name])

    todo = [Task(name, "apps.experiments:run_cell", spec, arch=arch) for _, name, spec in cells
            if name not in finished and name not in same_as]
    # Longest first, so that the last cell to start is a short one (shorter runs with several
    # workers); the rows are still added in the grid's order.
    todo.sort(key=lambda t: -cell_cost(t.spec))
    workers = args.workers if args.workers is not None else (None if args.address else 1)
    interrupted = False
    emit()
    if todo:
        try:
            runner = Runner(workers=workers, address=args.address, threads_per_worker=args.threads_per_worker,
                            desc="experiments")
        except (RuntimeError, ValueError) as e:  # Ray missing for --address
            print(f"error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
        try:
            with runner:
                for res in runner.run(todo, skipped=loaded):
                    err_file = runs / f"{res.name}.error.txt"
                    if res.ok:
                        study, spec = by_name[res.name]
                        atomic_write_text(runs / f"{res.name}.json", json.dumps(
                            {"name": res.name, "study": study, "key": _run_key(spec, arch), "result": res.value,
                             "worker": res.worker, "timings": res.timings}, default=json_default) + "\n")
                        err_file.unlink(missing_ok=True)
                        finished[res.name] = res.value
                    else:
                        failed.append((res.name, res.error))
                        atomic_write_text(err_file, (res.traceback or res.error or "") + "\n")
                        finished[res.name] = None
                    emit()
        except KeyboardInterrupt:
            interrupted = True
        except (RuntimeError, ConnectionError) as e:  # no Ray cluster there, too few GPUs
            print(f"error: {e}", file=sys.stderr)
            return EXIT_BAD_INPUT
    emit(upto_gaps=True)  # after an interrupt: whatever finished
    _CACHES.clear()  # this process's observations (with --workers 1) are not needed any more

    table = []
    if "table1" in args.only and not interrupted:
        from kernels.bench import bench_track, table1

        bench_cells = [(Pn, G, V) for Pn in (16, 128) for G in ((15, 40) if q else (15, 20, 25, 35, 40)) for V in (2, 4, 8)]
        table = bench_track(arch, bench_cells, 3 if q else 8, 64)
        (args.out / "table1.json").write_text(json.dumps(table, indent=1))

    plot(rows, "budget", "generations", [(lambda r, V=V, Pn=Pn: r["views"] == V and r["particles"] == Pn, f"{V} views, {Pn} particles")
                                         for V in (2, 8) for Pn in (16, 32, 64, 128)], args.out / "budget.png")
    plot(rows, "views", "views", [(lambda r: True, "views")], args.out / "views.png")
    plot(rows, "noise", "noise", [(lambda r: True, "8 views")], args.out / "noise.png")

    md = [f"# taichand experiments ({arch}, {frames} frames of the synthetic sequence)\n",
          "| study | seed | views | particles | generations | noise | depth | depth-view edges | init | mean error (mm) "
          "| smoothed (mm) | mean E | lost frames | fps |",
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    md += [f"| {r['study']} | {r['seed']} | {r['views']} | {r['particles']} | {r['generations']} | {100 * r['noise']:.0f} % | "
           f"{r['depth']} | {r['depth_view_edges'] if r['depth'] != 'none' else '-'} | {r['init']} | "
           f"{r['mean_error_mm']:.2f} | {smoothed_cell(r)} | {r['mean_E']:.2f} | {r['lost_frames']} | {r['fps']:.2f} |"
           for r in rows]
    groups = {}
    for r in rows:
        key = (r["study"], r["views"], r["particles"], r["generations"], r["noise"])
        if r["study"] in ("depth", "stereo"):
            key += (r["depth"], r["depth_view_edges"], r["init"])
        groups.setdefault(key, []).append(r)
    multi = {k: v for k, v in groups.items() if len(v) > 1}
    if multi:
        md += ["\nOver seeds:\n", "| study | views | particles | generations | noise | seeds | mean error (mm) | min | max "
               "| smoothed (mm) |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for k, v in multi.items():
            e = [r["mean_error_mm"] for r in v]
            sm = [r.get("smoothed_error_mm") for r in v]
            md.append(f"| {k[0]}{' (' + ', '.join(str(x) for x in k[5:]) + ')' if len(k) > 5 else ''} | {k[1]} | {k[2]} | "
                      f"{k[3]} | {100 * k[4]:.0f} % | {len(v)} | {np.mean(e):.2f} | {min(e):.2f} | {max(e):.2f} | "
                      f"{f'{np.mean(sm):.2f}' if None not in sm else '-'} |")
    if table:
        md.append(table1(table))
    if failed:
        md += ["\n## Failed cells\n"] + [f"- **{name}**: {err}" for name, err in failed]
    (args.out / "table.md").write_text("\n".join(md) + "\n")
    rec.flush()
    rec.disconnect()
    print(f"results: {args.out}/results.csv, table.md, *.png, experiments.rrd")
    if interrupted:
        print(f"interrupted: the finished cells are saved in {runs}; run the same command again to do the rest",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    if failed:
        print(f"{len(failed)} of {len(cells)} cells failed (tracebacks in {runs}/<cell>.error.txt):", file=sys.stderr)
        for name, err in failed:
            print(f"  {name}: {err}", file=sys.stderr)
        return EXIT_FAILED
    return 0


if __name__ == "__main__":
    sys.exit(main())
