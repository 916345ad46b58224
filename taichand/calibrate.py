"""Hand shape from the data: fit a :class:`~taichand.shape.HandShape` to the hand in front of the cameras.

Alternating search over the shape and the poses of N calibration multiframes (docs/design.md,
"Hand shape"):

1. track the clip with the starting shape (the tracker as it is, any poses); with the scale
   sweep on (``scale_sweep`` > 0, off by default), try the hand's global scale on a grid, each
   with every frame's pose re-fitted (:meth:`Calibrator.scale_sweep`); with the thumb
   sweep on (``thumb_sweep_mm`` > 0; by default with two cameras or more), try the thumb's base
   on a grid, each offset with every frame's pose re-fitted from the thumb at rest
   (:meth:`Calibrator.thumb_sweep`), and keep the best;
2. shape step: a PSO over the shape vector (one group of it at a time), minimizing the profile
   objective sum_n min_k E(candidate_nk, shape) against the N frames' observation tiles, the
   candidates being each frame's pose, local perturbations of it and wide draws of the group's
   finger angles (:class:`ShapeSearch`); each frame then takes its best candidate. One particle is one shape,
   rendered through the same batched kernels with per-particle model tables built on the
   device (:func:`taichand.fk.shape_tables_kernel`), so nothing returns to the host between
   generations (the host loops over frames, never over particles or pixels);
3. pose step: each frame's pose re-fitted with the new shape (the tracker's per-frame PSO,
   started from that frame's pose);
4. repeat 2-3 ``rounds`` times.

``search="groups"`` runs the shape step as one small swarm per part (palm, then each finger,
the others fixed); ``"all"`` as one swarm over every free parameter with the same number of
evaluations. Both are alternating searches; a single swarm over shape and all N poses at once
(54 + 27 N dimensions) is not offered: PSO at 64 particles does not converge in hundreds of
dimensions.
"""

import time
from dataclasses import dataclass, replace
from typing import Callable, NamedTuple, Sequence

import numpy as np
import taichi as ti

from .buffers import F32_1D, F32_2D, F32_3D, ObservationBuffers, ViewBuffers
from .camera import CameraRig
from .cues import Observation
from .fk import BatchedKinematics
from .hand import HandModel
from .objective import Objective, evaluation_args, evaluation_kernel
from . import pose as P
from .pose import NUM_PARAMS, PARTS
from .pso import PSOSettings, Swarm
from .render import TileRenderer
from .shape import FINGERS, NUM_SHAPE, SH_BASES, VALID, HandShape, group_indices, search_bounds
from .tracker import LOST, TRACKING, Tracker, TrackerSettings

SEARCHES = ("groups", "all")


@dataclass(frozen=True)
class CalibrationSettings:
    """rounds: shape step + pose step repetitions. particles x generations: each shape swarm's
    budget (per group with search="groups"; "all" gets generations x 6). candidates: poses per
    frame and shape in the profile objective (:class:`ShapeSearch`; 1 = poses held fixed),
    perturbed by candidate_sigma x the paper's sampling sigma, the last wide_candidates of them
    drawing a finger group's angles anywhere in their bounds. every: use every k-th
    tracked multiframe of the clip (consecutive frames see nearly the same pose). sigma_fraction:
    the initial spread, as a fraction of each parameter's search range. lengths ... radius: the
    search box around the starting shape (:func:`taichand.shape.search_bounds`). tile: the tile
    edge of calibration's own tracking and shape search (None: the tracker settings' tile);
    measured at 128 against 64 on five random hands with two views: 3-4 times slower, tracking
    with the result 7.25 against 7.66 mm and the bone lengths no closer (docs/design.md, "Hand
    shape"), so the default stays None. thumb_sweep_mm: before the rounds, the thumb's base
    position is tried on a grid of thumb_sweep_steps^3 offsets within +-thumb_sweep_mm of the
    start, every frame's pose re-fitted for each from the pose with the thumb's angles at rest
    (:meth:`Calibrator.thumb_sweep`); 0 = off; None (the default): :func:`default_thumb_sweep`
    for the rig (10 mm with two cameras or more, off with one; the measurements are there).
    scale_sweep: before the thumb sweep and the rounds, the hand's global scale is tried at
    scale_steps factors within 1 +- scale_sweep, every frame's pose re-fitted twice for each
    (:meth:`Calibrator.scale_sweep`); 0 (the default) = off. Measured on one Kinect-like RGB-D
    camera with the arm in view (docs/results.md, "Hand shape"): a hand at 0.85 of the default's size
    calibrated to 0.85, where the group steps alone made it worse; off by default until it has
    been measured on more hands and rigs. groups: the parts whose dimensions are fitted, out of
    "palm" and the five fingers (the others keep the starting shape's); None (the default):
    :func:`default_groups`: every part, except that with one camera and thumb_seen_share > 0
    the thumb is fitted only where the first pass saw it, its median share of the estimate's
    rendered pixels over the kept frames at least thumb_seen_share. 0 (the default) = off: over
    26 paired one-camera runs it measured no better than fitting every part beyond one seed's
    spread (the measurements are at :func:`default_groups`). shape_prior: a Gaussian prior
    toward the starting shape in the shape steps: every shape's summed E gains shape_prior x
    (frames) x (views) x sum_d ((x_d - start_d) / half-width of the search box in d)^2, so moving
    one dimension across half its box costs shape_prior per frame and view (E per view is about
    1-4); None (the default): :func:`default_shape_prior` (0.05 with one camera, 0 with more)."""

    rounds: int = 3
    particles: int = 24
    generations: int = 15
    candidates: int = 8
    candidate_sigma: float = 0.5
    wide_candidates: int = 3
    search: str = "groups"
    every: int = 3
    sigma_fraction: float = 0.1
    seed: int = 0
    lengths: float = 0.25
    finger_base_mm: float = 12.0
    thumb_base_mm: float = 15.0
    thumb_rotation: float = 0.35
    palm: float = 0.15
    radius: float = 0.25
    tile: int | None = None
    thumb_sweep_mm: float | None = None
    thumb_sweep_steps: int = 3
    scale_sweep: float = 0.0
    scale_steps: int = 9
    groups: tuple | None = None
    thumb_seen_share: float = 0.0
    shape_prior: float | None = None
    pso: PSOSettings = PSOSettings()

    def __post_init__(self):
        if not isinstance(self.wide_candidates, (int, np.integer)) or self.wide_candidates < 0:
            raise ValueError(f"CalibrationSettings.wide_candidates must be an integer >= 0, got {self.wide_candidates!r}")
        for name in ("rounds", "particles", "generations", "every", "candidates"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"CalibrationSettings.{name} must be a positive integer, got {v!r}")
        if self.tile is not None and (not isinstance(self.tile, (int, np.integer)) or self.tile < 1):
            raise ValueError(f"CalibrationSettings.tile must be None or a positive integer, got {self.tile!r}")
        if self.search not in SEARCHES:
            raise ValueError(f"CalibrationSettings.search must be one of {SEARCHES}, got {self.search!r}")
        if not (np.isfinite(self.candidate_sigma) and self.candidate_sigma >= 0):
            raise ValueError(f"CalibrationSettings.candidate_sigma must be >= 0, got {self.candidate_sigma!r}")
        if self.thumb_sweep_mm is not None and not (isinstance(self.thumb_sweep_mm, (int, float, np.number))
                                                    and np.isfinite(self.thumb_sweep_mm)
                                                    and 0 <= self.thumb_sweep_mm <= self.thumb_base_mm):
            raise ValueError(f"CalibrationSettings.thumb_sweep_mm must be in [0, thumb_base_mm = {self.thumb_base_mm:g}], "
                             f"got {self.thumb_sweep_mm!r}")
        if not isinstance(self.thumb_sweep_steps, (int, np.integer)) or self.thumb_sweep_steps < 2:
            raise ValueError(f"CalibrationSettings.thumb_sweep_steps must be an integer >= 2, got {self.thumb_sweep_steps!r}")
        if not (isinstance(self.scale_sweep, (int, float, np.number)) and 0 <= self.scale_sweep <= 0.4):
            raise ValueError(f"CalibrationSettings.scale_sweep must be in [0, 0.4], got {self.scale_sweep!r}")
        if not isinstance(self.scale_steps, (int, np.integer)) or self.scale_steps < 2:
            raise ValueError(f"CalibrationSettings.scale_steps must be an integer >= 2, got {self.scale_steps!r}")
        if self.groups is not None and (not isinstance(self.groups, tuple) or not self.groups
                                        or any(g not in PARTS for g in self.groups)
                                        or len(set(self.groups)) != len(self.groups)):
            raise ValueError(f"CalibrationSettings.groups must be None or a non-empty tuple of distinct parts out of "
                             f"{PARTS}, got {self.groups!r}")
        if self.groups is not None and "thumb" not in self.groups and (self.thumb_sweep_mm or 0) > 0:
            raise ValueError(f"CalibrationSettings.thumb_sweep_mm = {self.thumb_sweep_mm:g} moves the thumb's base, but "
                             f"the thumb is not in groups {self.groups}")
        if not (isinstance(self.thumb_seen_share, (int, float, np.number)) and 0 <= self.thumb_seen_share <= 1):
            raise ValueError(f"CalibrationSettings.thumb_seen_share must be in [0, 1], got {self.thumb_seen_share!r}")
        if self.shape_prior is not None and not (isinstance(self.shape_prior, (int, float, np.number))
                                                 and np.isfinite(self.shape_prior) and self.shape_prior >= 0):
            raise ValueError(f"CalibrationSettings.shape_prior must be None or a finite number >= 0, "
                             f"got {self.shape_prior!r}")
        if not 0 < self.sigma_fraction <= 1:
            raise ValueError(f"CalibrationSettings.sigma_fraction must be in (0, 1], got {self.sigma_fraction!r}")

    def bounds(self, shape: HandShape) -> tuple[np.ndarray, np.ndarray]:
        return search_bounds(shape, self.lengths, self.finger_base_mm, self.thumb_base_mm, self.thumb_rotation,
                             self.palm, self.radius)


#: The thumb sweep's half-width (mm) by rig size: the CalibrationSettings.thumb_sweep_mm=None default.
THUMB_SWEEP_MM = 10.0


def default_thumb_sweep(num_views: int) -> float:
    """The thumb sweep's half-width (mm) for a rig of ``num_views`` cameras when
    CalibrationSettings.thumb_sweep_mm is None: ``THUMB_SWEEP_MM`` from two cameras up, 0 (off)
    with one. One Kinect-like RGB-D camera with the forearm in view, six random hands, 360 frames
    tracked with the result (docs/results.md, "Hand shape"): 13.03 mm with the sweep, 11.29 without, worse
    on 5 of the 6; with two and eight colour views it was better on average (6.15 / 2.38 mm
    against 7.66 / 4.84)."""
    return THUMB_SWEEP_MM if int(num_views) >= 2 else 0.0


#: The shape prior's weight with one camera: the CalibrationSettings.shape_prior=None default.
SHAPE_PRIOR_ONE_CAMERA = 0.05


#: Multiframes a recorded source of one or two depth cameras is calibrated on when nobody said
#: otherwise (apps.track and apps.batch without --calibrate; :func:`default_calibration_frames`).
AUTO_CALIBRATE_FRAMES = 10
#: The most cameras a rig calibrated by default has (every one with depth): as many as measured.
AUTO_CALIBRATE_MAX_CAMERAS = 2


def default_calibration_frames(num_cameras: int, num_depth_cameras: int, hand_given: bool) -> int:
    """How many multiframes a recorded source is calibrated on when the caller did not say:
    ``AUTO_CALIBRATE_FRAMES`` for a rig of one or two cameras that all have depth and no hand
    shape given, 0 (track with the starting hand) otherwise. The caller still needs
    ``AUTO_CALIBRATE_FRAMES x every`` multiframes of source, and a live camera is not calibrated
    unasked (its first frames are a user getting ready).

    Why there: depth makes the fit trustworthy enough to be a default. On one Kinect-like camera
    calibration (with the one-camera shape prior) gained 4 mm on hands of other proportions and
    about nothing on average-sized ones; on a short-baseline RGB-D pair it was better on the
    average hand itself (docs/results.md, "Hand shape", "Calibration by default with depth cameras").
    Colour rigs and larger depth rigs stay asked for: not measured as a default, and there a
    calibration takes minutes on a CPU."""
    n, d = int(num_cameras), int(num_depth_cameras)
    return AUTO_CALIBRATE_FRAMES if (1 <= n <= AUTO_CALIBRATE_MAX_CAMERAS and d == n and not hand_given) else 0


def default_shape_prior(num_views: int) -> float:
    """The shape prior's weight when CalibrationSettings.shape_prior is None:
    ``SHAPE_PRIOR_ONE_CAMERA`` with one camera, 0 (none) with more.

    Why: from one camera the shape is under-determined (a finger base that moves forward and a
    phalanx that shortens draw the same tip; the thumb hides behind the palm), and a search
    that lowers the summed E finds wrong shapes; the prior keeps what the frames do not decide
    at the starting hand's. Measured on one Kinect-like RGB-D camera, 38 paired runs (docs/results.md,
    "Hand shape", "A prior toward the starting hand"): better on 22, 0.82 mm better on average,
    the worst run 15.40 against 23.32 mm, the bones closer to the true ones in every set; no
    better from the automatic start. With two colour views it cost (6.24 against 5.57 mm over
    three hands), hence none there."""
    return SHAPE_PRIOR_ONE_CAMERA if int(num_views) == 1 else 0.0


def default_groups(num_views: int, thumb_share: float | None = None, seen_share: float = 0.0) -> tuple:
    """The parts fitted when CalibrationSettings.groups is None: all of :data:`PARTS`, except
    that with one camera and ``seen_share`` > 0 the thumb is left out unless ``thumb_share``
    (the median over the calibration frames of its share of the estimate's rendered pixels, from
    the first pass) reaches ``seen_share``; a left-out thumb keeps the starting hand's shape.

    Why it exists, and why it is off by default: from one camera on the little finger's side the
    thumb hides behind the palm, and a thumb fitted to frames that barely show it can come out
    wrong. Measured on one Kinect-like RGB-D camera with the forearm in view, 360 frames tracked
    with the result (docs/results.md, "Hand shape", "Calibrating only what the camera sees"), with
    ``seen_share`` 0.07 against 0: six random hands from the little finger's side (thumb share
    0.000-0.055), tracker seed 0, 8.78 against 11.62 mm; the same with seed 1, 10.16 against
    8.86; from the automatic start 9.25 against 8.54; three from the fingertips' side (share
    0.09-0.11: fitted either way) 6.08; three capsule hands 14.04 against 18.16; the ring's
    camera 0 without an arm over 360 frames 8.28 against 8.05. Over those 26 paired runs: better
    on 14, worse on 12, 0.6 mm better on average, and each side has a run where the hand went
    18-23 mm off: no difference beyond one seed's spread, so the default stays every part."""
    if int(num_views) >= 2 or seen_share <= 0 or (thumb_share is not None and thumb_share >= seen_share):
        return PARTS
    return tuple(g for g in PARTS if g != "thumb")


class CalibrationResult(NamedTuple):
    """shape: the fitted hand. poses: (N, 27) the calibration frames' poses with it. frames: (N,)
    their indices in the clip. history: per round, the summed E of the N frames after the shape
    step (on the previous poses' tiles) and after the pose step. initial_E: the sum with the
    starting shape. seconds: wall time. groups: the parts fitted (:attr:`Calibrator.groups`).
    thumb_share: the thumb's median share of the first pass's rendered hand where it decided
    whether the thumb is fitted (one camera, groups None), else None."""

    shape: HandShape
    poses: np.ndarray
    frames: np.ndarray
    history: list
    initial_E: float
    seconds: float
    groups: tuple = PARTS
    thumb_share: float | None = None


@ti.kernel
def _candidate_poses(candidates: F32_3D, n: ti.i32, out: F32_2D):
    """Pose k S + s = frame n's candidate k (the batch is K candidates x S shapes)."""
    S = out.shape[0] // candidates.shape[1]
    for p, d in ti.ndrange(out.shape[0], NUM_PARAMS):
        out[p, d] = candidates[n, p // S, d]


@ti.kernel
def _add_shape_prior(total: F32_1D, shapes: F32_2D, centre: F32_1D, inv_scale: F32_1D, weight: ti.f32):
    """total[s] += weight x sum_d ((shapes[s, d] - centre[d]) x inv_scale[d])^2."""
    for s in range(total.shape[0]):
        acc = 0.0
        for d in range(centre.shape[0]):
            z = (shapes[s, d] - centre[d]) * inv_scale[d]
            acc += z * z
        total[s] += weight * acc


@ti.kernel
def _accumulate_min(total: F32_1D, E: F32_1D):
    """total[s] += min over the K candidates of E[k S + s]."""
    S = total.shape[0]
    for s in range(S):
        m = E[s]
        for k in range(1, E.shape[0] // S):
            m = ti.min(m, E[k * S + s])
        total[s] += m


class _FrameTiles(NamedTuple):
    views: ViewBuffers
    obs: ObservationBuffers


class ShapeSearch:
    """The shape step: a swarm whose particles are hand shapes, each scored by its profile
    objective over the calibration frames, sum_n min_k E(candidate_nk, shape), against fixed
    observation tiles (one set per frame, on the device).

    The K candidate poses of frame n are its pose (k = 0) and K - 1 fixed perturbations of the
    parameters the searched group moves with (a finger's four angles; the global pose for the
    palm). With the poses held exactly (K = 1) a shape change that the pose would absorb scores
    worse than no change, and the alternation stalls (measured: the thumb's base never moved);
    the minimum over candidates lets each frame's pose follow the shape, frame by frame, in the
    same batch. The candidates are fixed during a swarm run, so scores compare across generations.

    Args:
        model: the starting model (its tables' structure; the shapes come from the swarm).
        num_views, tile: the rig's views and the tracker's tile size (the tiles are its).
        particles: S shapes per generation. candidates: K poses per frame and shape.
        settings: the tracker's (E's settings). max_generations, pso: the swarm's (one swarm,
        allocated once, serves every run).
    """

    def __init__(self, model: HandModel, num_views: int, tile: int, particles: int, settings: TrackerSettings,
                 max_generations: int, candidates: int = 1, pso: PSOSettings = PSOSettings()):
        self.P, self.K = int(particles), int(candidates)
        kin = BatchedKinematics(model, self.P * self.K, num_shapes=self.P)
        self.renderer = TileRenderer(model, self.P * self.K, num_views, tile, kinematics=kin)
        # The tracker's E, its forearm cut included: the frames' tiles are the tracker's, whose
        # depth views keep the arm for each hypothesis to cut.
        self.objective = Objective(self.renderer, settings.objective_settings(part_sums=False))
        self.total = ti.ndarray(ti.f32, (self.P,))
        self.swarm = Swarm(self.P, NUM_SHAPE, np.zeros(NUM_SHAPE), np.zeros(NUM_SHAPE), pso,
                           max_generations=max(int(max_generations), 1))
        self.frames: list[_FrameTiles] = []
        self._poses = None
        self._prior = None  # (centre, inv_scale) device arrays and the weight per frame

    def set_prior(self, centre, half_range, weight: float) -> None:
        """A Gaussian prior on the shape: every shape's summed E gains ``weight`` x (frames) x
        sum_d ((x_d - centre_d) / half_range_d)^2 over the dimensions with half_range_d > 0
        (``weight`` <= 0: none)."""
        if weight <= 0:
            self._prior = None
            return
        h = np.asarray(half_range, np.float64)
        inv = np.where(h > 0, 1.0 / np.where(h > 0, h, 1.0), 0.0).astype(np.float32)
        c, i = ti.ndarray(ti.f32, (NUM_SHAPE,)), ti.ndarray(ti.f32, (NUM_SHAPE,))
        c.from_numpy(np.asarray(centre, np.float32))
        i.from_numpy(inv)
        self._prior = (c, i, float(weight))

    def set_frame(self, i: int, tiles: tuple[ViewBuffers, ObservationBuffers]) -> None:
        """Copy frame i's tile cameras and observation tiles (device to device; i = the number of
        frames so far appends one)."""
        if i == len(self.frames):
            V, S = self.renderer.V, self.renderer.H
            self.frames.append(_FrameTiles(ViewBuffers.allocate(V), ObservationBuffers.allocate(V, S, S)))
        views, obs = tiles
        for a, b in zip(tuple(self.frames[i].views) + tuple(self.frames[i].obs), tuple(views) + tuple(obs)):
            a.copy_from(b)

    def set_poses(self, poses, candidates=None) -> None:
        """The frames' poses (N, 27) and optionally their candidates (N, K, 27) (default: the
        pose itself K times), uploaded."""
        poses = np.asarray(poses, np.float32)
        if poses.shape != (len(self.frames), NUM_PARAMS):
            raise ValueError(f"poses must be ({len(self.frames)}, {NUM_PARAMS}), got {poses.shape}")
        cand = np.repeat(poses[:, None], self.K, axis=1) if candidates is None else np.asarray(candidates, np.float32)
        if cand.shape != (len(self.frames), self.K, NUM_PARAMS):
            raise ValueError(f"candidates must be ({len(self.frames)}, {self.K}, {NUM_PARAMS}), got {cand.shape}")
        if self._poses is None or tuple(self._poses.shape) != cand.shape:
            self._poses = ti.ndarray(ti.f32, cand.shape)
        self._poses.from_numpy(np.ascontiguousarray(cand))

    def candidates(self, poses, group: str, sigma_scale: float, seed: int, wide: int = 0) -> np.ndarray:
        """(N, K, 27) candidates of :meth:`set_poses` for a group: k = 0 the pose, the others
        the pose plus N(0, (sigma_scale x the paper's sigma)^2) on the group's pose parameters
        (a finger's four angles; position and orientation for the palm), clipped to the bounds;
        for a finger the last ``wide`` of them draw its four angles uniformly within their bounds
        instead (a finger fitted in the wrong configuration, a flipped thumb say, then has a
        candidate to move to)."""
        poses = np.asarray(poses, np.float64)
        if group == "all":
            idx = np.arange(NUM_PARAMS)
        elif group == "palm":
            idx = np.arange(7)
        else:
            idx = np.arange(P.finger_slice(group).start, P.finger_slice(group).stop)
        rng = np.random.default_rng(seed)
        out = np.repeat(poses[:, None], self.K, axis=1)
        noise = rng.normal(size=(len(poses), self.K - 1, len(idx))) * (sigma_scale * P.DEFAULT_SIGMA[idx])
        out[:, 1:, idx] += noise
        w = min(int(wide), self.K - 1) if group in FINGERS else 0
        if w > 0:
            out[:, self.K - w:, idx] = rng.uniform(P.LOWER[idx], P.UPPER[idx], (len(poses), w, len(idx)))
        out = P.clip_to_bounds(out)
        q = out[..., 3:7]
        out[..., 3:7] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        return out

    def _evaluate_frame(self, n: int) -> None:
        """E of every (candidate, shape) pair of frame n, in ``objective.result.E`` (pose k S + s)."""
        r, obj, f = self.renderer, self.objective, self.frames[n]
        _candidate_poses(self._poses, n, r.kin.poses)
        evaluation_kernel(*r.resolve(None, None), False)(
            *evaluation_args(r.kin.tables, r.kin.batch, f.views, r.raster, f.obs, obj.result, obj.params))

    def evaluate(self, shapes) -> None:
        """Summed E over the frames of every particle's shape (``shapes``: a (P, NUM_SHAPE)
        device array); the sums in ``self.total``."""
        shapes = self.renderer.kin.set_shapes(shapes)  # on the device from here (host rows uploaded once)
        self.total.fill(0.0)
        for n in range(len(self.frames)):
            self._evaluate_frame(n)
            _accumulate_min(self.total, self.objective.result.E)
        if self._prior is not None:
            c, inv, w = self._prior
            _add_shape_prior(self.total, shapes, c, inv, w * len(self.frames))

    def _rows(self, shape: HandShape) -> np.ndarray:
        """(P, NUM_SHAPE) every particle set to ``shape``."""
        return np.repeat(shape.to_vector()[None].astype(np.float32), self.P, axis=0)

    def score(self, shape: HandShape) -> float:
        """Summed profile E of one shape (every particle set to it)."""
        self.evaluate(self._rows(shape))
        return float(self.total.to_numpy()[0])

    def best_candidates(self, shape: HandShape) -> np.ndarray:
        """(N,) per frame the candidate that fits ``shape`` best (one read-back per frame, after a run)."""
        self.renderer.kin.set_shapes(self._rows(shape))
        out = []
        for n in range(len(self.frames)):
            self._evaluate_frame(n)
            out.append(int(np.argmin(self.objective.result.E.to_numpy()[::self.P])))  # pose k S + 0: shape 0's candidates
        return np.array(out)

    def run(self, start: HandShape, lower, upper, generations: int, seed: int,
            sigma_fraction: float) -> tuple[HandShape, float]:
        """One swarm in the box [lower, upper] (fixed where lower == upper) started around
        ``start`` (particle 0 = ``start``, so the result never scores worse). Returns the best
        shape and its summed E."""
        lo, hi = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
        c = np.clip(start.to_vector(), lo, hi)
        sw = self.swarm
        sw.set_bounds(lo, hi)
        sw.reset_around(c, sigma_fraction * (hi - lo), seed)
        for g in range(generations):
            self.evaluate(sw.x)
            sw.tell(self.total)
            if g < generations - 1:
                sw.step()
        res = sw.result()
        return HandShape.from_vector(res.x), res.score


def _tile_buffers(tracker: Tracker):
    t = tracker.tile_buffers()
    if t is None:
        raise RuntimeError("the tracker scored nothing on a calibration frame")
    return t


class Calibrator:
    """Fits a hand shape from a clip of multiframes of one rig.

    Args:
        rig: the cameras.
        tracker_settings: the per-frame tracking budget used for the pose steps (and afterwards).
            Its ``hold_tolerance`` is not used here: calibration's own tracker never holds fingers
            at their previous angles, since in a pose step those are a fit to the previous shape
            (measured on tests/test_calibrate.py's clip, seeds 0 / 1: mean bone error 2.10 / 2.73 mm
            without holding, 2.84 / 3.49 with it).
        settings: :class:`CalibrationSettings`.
        shape: the starting shape (default: the average hand).
        side: the hand's side, "right" or "left" (:class:`taichand.hand.HandModel`; the shape's
            numbers are the same for either).
    Needs Taichi initialized (:func:`taichand.init`).
    """

    def __init__(self, rig: CameraRig, tracker_settings: TrackerSettings = TrackerSettings(),
                 settings: CalibrationSettings = CalibrationSettings(), shape: HandShape = HandShape(),
                 side: str = "right"):
        self.rig, self.settings, self.start, self.side = rig, settings, shape, side
        tracker_settings = replace(tracker_settings, hold_tolerance=-1.0,
                                   tile=tracker_settings.tile if settings.tile is None else int(settings.tile))
        self.tracker = Tracker(self._model(shape), rig, tracker_settings)
        gens = settings.generations * (1 if settings.search == "groups" else 1 + len(FINGERS))
        self.search = ShapeSearch(self.tracker.model, len(rig), tracker_settings.tile, settings.particles,
                                  tracker_settings, gens, settings.candidates, settings.pso)
        self._bounds = settings.bounds(shape)
        #: The shape prior's weight in use (settings.shape_prior, or the rig's default), per frame
        #: and view like E per view.
        self.shape_prior = default_shape_prior(len(rig)) if settings.shape_prior is None else float(settings.shape_prior)
        self.search.set_prior(shape.to_vector(), 0.5 * (self._bounds[1] - self._bounds[0]), self.shape_prior * len(rig))
        #: The parts fitted (settings.groups, or the rig's default), in :data:`PARTS`' order; with
        #: one camera and groups None, decided after the first pass by what it saw of the thumb
        #: (a thumb sweep asked for fits the thumb anyway).
        asked_sweep = settings.thumb_sweep_mm is not None and settings.thumb_sweep_mm > 0
        self._decide_thumb = (settings.groups is None and len(rig) == 1 and not asked_sweep
                              and settings.thumb_seen_share > 0)
        self.groups = PARTS if settings.groups is None else tuple(g for g in PARTS if g in settings.groups)
        #: The thumb's median share of the estimate's rendered pixels over the first pass's kept
        #: frames (measured only where it decides the groups).
        self.thumb_share = None
        #: The thumb sweep's half-width in use (mm; settings.thumb_sweep_mm, or the rig's default;
        #: 0 when the thumb is not fitted).
        self.thumb_sweep_mm = (0.0 if "thumb" not in self.groups else default_thumb_sweep(len(rig))
                               if settings.thumb_sweep_mm is None else float(settings.thumb_sweep_mm))

    def _model(self, shape: HandShape) -> HandModel:
        """The hand model of ``shape`` on this calibration's side."""
        return HandModel(shape=shape, side=self.side)

    def group_step(self, shape: HandShape, poses: np.ndarray, group: str, seed: int):
        """The shape step for one group ("palm", a finger, or "all": every free parameter with
        6 x the generations) on the frames set in ``self.search``, their poses ``poses`` (N, 27).
        Returns (shape, poses: each frame's candidate that fits the new shape best, summed E)."""
        s = self.settings
        lo_all, hi_all = self._bounds
        idx = (np.concatenate([group_indices(g) for g in self.groups]) if group == "all"
               else group_indices(group))
        lo, hi = shape.to_vector(), shape.to_vector()
        lo[idx], hi[idx] = lo_all[idx], hi_all[idx]
        cand = self.search.candidates(poses, group, s.candidate_sigma, seed, s.wide_candidates)
        self.search.set_poses(poses, cand)
        gens = s.generations * (1 + len(FINGERS)) if group == "all" else s.generations
        shape, e = self.search.run(shape, lo, hi, gens, seed, s.sigma_fraction)
        # Each frame moves to the candidate that fits the new shape best (the pose step refines from there).
        return shape, cand[np.arange(len(poses)), self.search.best_candidates(shape)], e

    def pose_step(self, shape: HandShape, poses: np.ndarray, observations) -> tuple[np.ndarray, float]:
        """Every frame's pose re-fitted with ``shape`` by the tracker's per-frame PSO from its
        pose in ``poses``, and its tiles copied to ``self.search`` (frame i = ``observations[i]``).
        Returns (the poses, their summed E)."""
        tr = self.tracker
        tr.set_model(self._model(shape))
        poses, e = np.array(poses, np.float64), 0.0
        for i, obs in enumerate(observations):
            tr.reset(poses[i])
            est = tr.step(obs)
            poses[i] = est.pose
            e += float(est.score)
            self.search.set_frame(i, _tile_buffers(tr))
        self.search.set_poses(poses)
        return poses, e

    def scale_sweep(self, shape: HandShape, poses: np.ndarray, observations,
                    say: Callable[[str], None] = lambda msg: None) -> tuple[HandShape, np.ndarray, float]:
        """The hand's global scale on a grid of ``settings.scale_steps`` factors within 1 +-
        ``settings.scale_sweep`` of ``shape``'s, each scored by two pose steps from ``poses``;
        returns the lowest summed E's (shape, poses, E), its tiles in ``self.search``.

        Why: the group steps move one part at a time within their boxes, which leaves a hand
        that is smaller or larger all over almost where it started (or worse: they lengthen
        one finger to make up for another); the scale moves every part at once."""
        s = self.settings
        lo, hi = VALID["scale"]
        best = None
        factors = np.linspace(1 - s.scale_sweep, 1 + s.scale_sweep, s.scale_steps)
        for f in factors:
            cand = replace(shape, scale=float(np.clip(shape.scale * f, lo, hi)))
            p, e = self.pose_step(cand, poses, observations)
            p, e = self.pose_step(cand, p, observations)  # the second from the first's fit: less noise
            if best is None or e < best[2]:
                best = (cand, p, e, f)
        say(f"calibration: scale sweep chose {best[0].scale:.3f} (x{best[3]:.3f}), summed E {best[2]:.2f}")
        return self._with_its_tiles(*best[:3], observations, last=best[3] == factors[-1])

    def _with_its_tiles(self, shape, poses, e, observations, last: bool):
        """A sweep's winner (shape, poses, E), its frames' tiles in ``self.search``: they are the
        last pose step's, so unless the winner's was the ``last``, its pose step runs again."""
        if last:
            return shape, poses, e
        poses, e = self.pose_step(shape, poses, observations)
        return shape, poses, e

    def thumb_sweep(self, shape: HandShape, poses: np.ndarray, observations,
                    say: Callable[[str], None] = lambda msg: None) -> tuple[HandShape, np.ndarray, float]:
        """The thumb's base position on a grid (``settings.thumb_sweep_steps`` per axis within
        +-``thumb_sweep_mm``), each offset scored by a pose step from the poses with the thumb's
        four angles at rest (0, the open hand), against the pose step from the poses as they are
        with ``shape``; returns the lowest summed E's (shape, poses, E), its tiles in
        ``self.search``.

        Why: the thumb's CMC and metacarpal carry no primitive, so its base shows only through
        the bones after it; with a base 10-15 mm off, the first pass hides the thumb in the palm
        (its abduction at the bound) and no shape step moves it back, since each scores a shape
        with poses that keep the thumb hidden. Measured on random hand 0 with 8 views
        (docs/design.md section 10): with the true thumb, re-fitting from the rest thumb gave a
        summed E of 300 over 10 frames (thumb tip 0.9 mm) against 416 from the hidden poses
        (60 mm) and 321 for the default hand as tracked."""
        s = self.settings
        lo_all, hi_all = self._bounds
        i0 = SH_BASES  # the thumb's base position: the first of the five (x, y, z)
        ts = P.finger_slice("thumb")
        rest = np.array(poses, np.float64)
        rest[:, ts] = P.clip_to_bounds(np.zeros(NUM_PARAMS))[ts]
        best_p, best_e = self.pose_step(shape, poses, observations)
        best = (shape, best_p, best_e, None)
        steps = np.linspace(-self.thumb_sweep_mm, self.thumb_sweep_mm, s.thumb_sweep_steps)
        for o in np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3):
            x = shape.to_vector()
            x[i0:i0 + 3] = np.clip(x[i0:i0 + 3] + o, lo_all[i0:i0 + 3], hi_all[i0:i0 + 3])
            cand = HandShape.from_vector(x)
            p, e = self.pose_step(cand, rest, observations)
            if e < best[2]:
                best = (cand, p, e, o)
        last = best[3] is not None and np.array_equal(o, best[3])
        if best[3] is None:
            what = "kept the thumb base and the tracked poses"
        elif not np.any(best[3]):
            what = "kept the thumb base, the thumb re-fitted from rest"
        else:
            what = f"moved the thumb base by {np.round(best[3], 1).tolist()} mm"
        say(f"calibration: thumb sweep {what}, summed E {best[2]:.2f}")
        return self._with_its_tiles(*best[:3], observations, last=last)

    def first_pass(self, clip: Sequence[Sequence[Observation]], init_pose=None) -> tuple[np.ndarray, np.ndarray]:
        """Track ``clip`` with the starting shape from ``init_pose`` (None: find the hand) and keep
        every ``settings.every``-th frame the tracker did not lose, its tiles copied to
        ``self.search``. Returns (frames (N,) their indices in the clip, poses (N, 27))."""
        tr = self.tracker
        tr.set_model(self._model(self.start))
        tr.reset(init_pose)
        self.search.frames.clear()
        frames, poses, shares = [], [], []
        for n, obs in enumerate(clip):
            est = tr.step(obs)
            if n % self.settings.every == 0 and est.status != LOST and est.score is not None:
                # The tracker reuses its buffers next frame: copy them now.
                self.search.set_frame(len(frames), _tile_buffers(tr))
                frames.append(n)
                poses.append(est.pose)
                if self._decide_thumb:
                    px = tr.part_pixels(est.pose).sum(axis=0)
                    shares.append(float(px[1] / max(px.sum(), 1.0)))
        if self._decide_thumb and shares:
            self.thumb_share = float(np.median(shares))
            self.groups = default_groups(1, self.thumb_share, self.settings.thumb_seen_share)
        poses = np.array(poses).reshape(-1, NUM_PARAMS)
        if len(frames):
            self.search.set_poses(poses)
        return np.array(frames, dtype=int), poses

    def fit(self, clip: Sequence[Sequence[Observation]], init_pose=None,
            progress: Callable[[str], None] | None = None) -> CalibrationResult:
        """Track ``clip`` (multiframes of observations, :meth:`Tracker.observe`) with the starting
        shape from ``init_pose`` (None: find the hand), keep every ``settings.every``-th frame the
        tracker did not lose, and alternate shape and pose steps over them."""
        t0 = time.perf_counter()
        s = self.settings
        say = progress or (lambda msg: None)
        frames, poses = self.first_pass(clip, init_pose)
        if len(frames) < 2:
            raise ValueError(f"calibration needs at least 2 tracked frames, got {len(frames)} of {len(clip)} "
                             f"(one frame in {s.every} of the clip is used)")
        obs_of = [clip[n] for n in frames]
        shape = self.start
        initial = self.search.score(shape)
        say(f"calibration: {len(frames)} frames, summed E {initial:.2f} with the starting shape")
        history = []
        if self.thumb_share is not None:
            verdict = "fitted" if "thumb" in self.groups else "too little seen to fit: kept as the starting hand's"
            say(f"calibration: the thumb is {100 * self.thumb_share:.1f} % of the hand the camera shows (median over the "
                f"frames): {verdict}")
        if s.scale_sweep > 0:
            shape, poses, e = self.scale_sweep(shape, poses, obs_of, say)
            history.append({"round": -2, "scale_sweep": True, "E_after_poses": e, "scale": shape.scale})
        if self.thumb_sweep_mm > 0:
            shape, poses, e = self.thumb_sweep(shape, poses, obs_of, say)
            history.append({"round": -1, "thumb_sweep": True, "E_after_poses": e,
                            "thumb_base_offset_mm": (np.array(shape.bases[0]) - np.array(self.start.bases[0])).tolist()})
        for r in range(s.rounds):
            seed = int(np.random.SeedSequence([s.seed, r]).generate_state(1)[0])
            if s.search == "all":
                shape, poses, e_shape = self.group_step(shape, poses, "all", seed)
            else:
                for k, group in enumerate(PARTS):
                    if group not in self.groups:
                        continue  # the seeds of the others stay those of a round over every part
                    shape, poses, e_shape = self.group_step(shape, poses, group, seed + k)
                    say(f"calibration round {r + 1}/{s.rounds}: {group} fitted, summed E {e_shape:.2f}")
            poses, e_pose = self.pose_step(shape, poses, obs_of)
            history.append({"round": r, "E_after_shape": float(e_shape), "E_after_poses": e_pose})
            say(f"calibration round {r + 1}/{s.rounds}: summed E {e_shape:.2f} after the shape step, "
                f"{e_pose:.2f} after the pose step")
        return CalibrationResult(shape, poses, np.array(frames), history, initial, time.perf_counter() - t0,
                                 self.groups, self.thumb_share)


def calibrate(rig: CameraRig, clip: Sequence[Sequence[Observation]], init_pose=None,
              tracker_settings: TrackerSettings = TrackerSettings(), settings: CalibrationSettings = CalibrationSettings(),
              shape: HandShape = HandShape(), progress=None, side: str = "right") -> CalibrationResult:
    """One-call form of :class:`Calibrator` (see there)."""
    return Calibrator(rig, tracker_settings, settings, shape, side).fit(clip, init_pose, progress)


def calibrate_tracker(tracker: Tracker, clip: Sequence[Sequence[Observation]], init_pose=None,
                      settings: CalibrationSettings = CalibrationSettings(), progress=None) -> CalibrationResult:
    """Fit ``tracker``'s hand to ``clip`` (from its own shape, side, rig and settings), then switch
    the tracker to the fitted hand and reset it to ``init_pose``, so that it tracks the clip's
    frames from the start. Without ``init_pose`` it starts from the calibration's own pose of the
    clip's first frame (fitted with the shape), not from a new search: measured, a search with
    the fitted hand on a Kinect-like camera 1 m away chose the hand's mirror image (palm and back
    swapped, E 9.99 against 10.95 per view) where the calibration's pose was right, and tracked it
    so for 360 frames, 71.88 mm (docs/results.md, "Orientation from the blob's end"). Raises ValueError,
    leaving the tracker as it was, where too few of the clip's frames were tracked
    (:meth:`Calibrator.fit`)."""
    model = tracker.model
    result = Calibrator(tracker.rig, tracker.settings, settings, model.shape, model.side).fit(clip, init_pose, progress)
    tracker.set_model(HandModel(shape=result.shape, side=model.side))
    if init_pose is None and len(result.frames) and int(result.frames[0]) == 0:
        tracker.reset(result.poses[0], found=True)  # its mirror is looked at again, as after a search
    else:
        tracker.reset(init_pose)
    return result


@dataclass(frozen=True)
class RefineSettings:
    """Online refinement of the shape during tracking (:class:`OnlineRefiner`).

    every: keep every k-th frame the tracker reports as tracking (consecutive frames see nearly
    the same pose). frames: the ring of kept frames the shape is fitted on (the newest replace
    the oldest). interval: every that many tracked frames, once the ring is full, one
    refinement runs. groups: shape steps per refinement, over the calibrator's parts in turn
    (``Calibrator.groups``: palm, thumb, ..., little, or calibration.groups where given; no
    first pass decides the thumb here)
    (6 = a whole calibration round; measured on tests/test_calibrate.py's clip, index to little
    12 % longer, ring of 4: one group per refinement left the bone error at 3.61 mm after 7
    refinements (default hand 3.38), a whole round per refinement 2.77 after 4).
    calibration: the shape swarms' budget, candidates and search box (around the shape
    tracking started with, so refinement cannot wander off); its shape_prior None means no
    prior here (the one-camera default was measured for a calibration, not for refinement)."""

    every: int = 3
    frames: int = 10
    interval: int = 30
    groups: int = 1 + len(FINGERS)
    calibration: CalibrationSettings = CalibrationSettings()

    def __post_init__(self):
        for name in ("every", "frames", "interval", "groups"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"RefineSettings.{name} must be a positive integer, got {v!r}")
        if self.frames < 2:
            raise ValueError(f"RefineSettings.frames must be >= 2, got {self.frames!r}")
        if self.calibration.search != "groups":
            raise ValueError("RefineSettings.calibration.search must be 'groups' (refinement steps over groups)")


class OnlineRefiner:
    """Refines a tracker's hand shape slowly while it tracks (issue 15's "keeps refining").

    Call :meth:`update` after every :meth:`Tracker.step` with that step's observations and
    estimate. Every ``every``-th frame the tracker reports as tracking joins a ring of the last
    ``frames`` (observations on the host, its pose); every ``interval`` tracked frames, once the
    ring is full, one refinement runs: the :class:`Calibrator`'s pose step (the ring's poses
    re-fitted with the current shape, by the calibrator's own tracker, so the live tracker's
    state is untouched) and then its shape steps for ``groups`` groups (palm, thumb, ...,
    little in turn). A shape that scores lower on the ring (each swarm starts from the shape so
    far, so it never scores higher) goes to the live tracker with
    :meth:`Tracker.set_model` (an upload, no compile). Lost and re-initialized frames never
    join the ring. One refinement costs ``frames`` tracking steps plus ``groups`` swarms: with
    the defaults about one calibration round every 30 frames, which slows tracking several
    times over (off by default; docs/results.md "Hand shape" has the measurement).

    Args:
        tracker: the tracker to refine (its rig, budget and objective settings are used).
        settings: :class:`RefineSettings`.
    """

    def __init__(self, tracker: Tracker, settings: RefineSettings = RefineSettings()):
        self.tracker, self.settings = tracker, settings
        self.start = self.shape = tracker.model.shape
        cal = settings.calibration
        if cal.shape_prior is None:  # the one-camera default was measured for --calibrate, not while tracking
            cal = replace(cal, shape_prior=0.0)
        self.calibrator = Calibrator(tracker.rig, tracker.settings, cal, shape=self.start, side=tracker.model.side)
        self.ring: list = []  # observations of the kept frames, oldest first
        self.poses: list = []
        self.tracked = 0  # frames seen with status "tracking"
        self.steps = 0  # refinements run
        self.changes = 0  # of them, how many changed the shape
        self.seconds = 0.0

    def update(self, observations, estimate) -> HandShape | None:
        """Account for the tracker's last step; returns the new shape when a refinement changed it."""
        s = self.settings
        if estimate.status != TRACKING or estimate.score is None:
            return None
        if self.tracked % s.every == 0:
            self.ring.append(list(observations))
            self.poses.append(np.asarray(estimate.pose, np.float64))
            del self.ring[:-s.frames], self.poses[:-s.frames]
        self.tracked += 1
        if len(self.ring) < s.frames or self.tracked % s.interval != 0:
            return None
        return self._refine()

    def _refine(self) -> HandShape | None:
        t0 = time.perf_counter()
        c, cal = self.settings.calibration, self.calibrator
        groups = cal.groups
        seed = int(np.random.SeedSequence([c.seed, self.steps]).generate_state(1)[0])
        poses, _ = cal.pose_step(self.shape, np.array(self.poses), self.ring)
        shape = self.shape
        for k in range(self.settings.groups):
            group = groups[(self.steps * self.settings.groups + k) % len(groups)]
            # Each swarm's particle 0 is the shape so far: the summed E never rises.
            shape, poses, _ = cal.group_step(shape, poses, group, seed + k)
        self.steps += 1
        self.poses = list(poses)
        changed = shape != self.shape
        if changed:
            self.shape = shape
            self.tracker.set_model(self.calibrator._model(shape))
            self.changes += 1
        self.seconds += time.perf_counter() - t0
        return shape if changed else None
