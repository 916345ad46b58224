"""The per-multiframe loop (paper Sec. 2.4 "tracking"): ROI, observation tiles, PSO, result.

Temporal continuity: the swarm of multiframe t+1 is the solution of t plus perturbations
(docs/design.md, "Sampling"). Initialization, when no pose is given: skin-blob centroids are
triangulated across views for the position, then a wide PSO search over orientation and finger
configuration with a larger budget. Loss: when E per seeing view stays above a threshold for a few
frames, or the hand leaves every view, the estimate says so and the tracker re-initializes.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Sequence

import numpy as np

from . import backend
from . import pose as P
from .camera import Camera, CameraRig
from .buffers import S_OBS, S_RS, S_XOR, V_SKIN
from .cues import (DepthSettings, EdgeSettings, Observation, SkinSettings, Tiles, Undistorter, area_at_depth_mm2,
                   box_from_mask, depth_of_blob,
                   crop_rect, hand_mask, largest_blob, measured_pixels, nearest_blob, observe, roi_boxes,
                   skin_misses_hand, tile_boxes)
from .hand import HandModel
from .objective import Objective, ObjectiveSettings
from .pso import PSOSettings, Swarm
from .generation import HandSearch
from .render import TileRenderer
from .tiles import TileSampler, stack_maps

TRACKING, INITIALIZED, REINITIALIZED, LOST = "tracking", "initialized", "reinitialized", "lost"


#: The tile edge (pixels), every rig (``TrackerSettings.tile``). One depth camera was tracked at
#: 32 by default until 2026-12-20: as accurate as 64 on the tracker's own quadric hand at about
#: 1.5x the speed, but on hands another renderer drew (``taichand.capsules``) 64 measured better
#: at every camera placement tried, by about a third on the Kinect-like camera with an arm
#: (docs/results.md, "Tile size for one depth camera", which also has where 32 did better).
TILE = 64


#: The other hand's model fits a first multiframe with under this share of the tracked model's
#: E: the data may show the other hand (:func:`other_side_fits_better`). Measured (one frame, 64 x
#: 25): a left hand tracked as a right one, the right model / the left model's E per view, 13.74 /
#: 2.58 on one Kinect-like RGB-D camera from the start pose (11.28 / 3.57 from the automatic
#: start) and 4.27 / 2.96 on two colour views; on right hands the left model scored 1.5-4.2 times
#: worse.
HAND_SIDE_RATIO = 0.75

#: The largest tile edge (pixels) a tracker takes: 128 was measured for calibration (slower, no
#: better); beyond 256 the per-particle buffers only cost memory.
MAX_TILE = 256


def default_jumps(particles: int) -> int:
    """Curl jumps per frame (``TrackerSettings.jump_particles = None``): 10 for a swarm of 64
    particles or more, else 2.

    Measured at 64 x 25 on the 360-frame sequence (docs/results.md, "Curl jumps"): ten jumps against two,
    one RGB-D view 5.76 against 6.82 mm from the true first pose and 6.77 against 7.48 from the
    automatic start (6 seeds each, tile 32), two RGB-D views and eight colour views better too.
    Small swarms lose by it: the 24-particle excerpt of tests/test_depth.py went from 1.50 to
    5.65 mm with 4 jumps, and two colour views at 16 x 20 were worse with 4 than with 2."""
    return 10 if int(particles) >= 64 else 2


@dataclass(frozen=True)
class TrackerSettings:
    """The per-frame budget (``particles`` x ``generations``) is the knob that matters.

    tile: tile edge in pixels. roi_margin: ROI padding, as a fraction of the box.
    sigma: per-parameter perturbation std (27,), the paper's sampling (docs/design.md).

    Three additions to the paper's per-frame search, all inside the same budget (measured on the
    synthetic sequence, docs/results.md "Accuracy"):
    predict: the swarm spreads around x_t + predict (x_t - x_(t-1)) (constant velocity; 0 = the
    paper's x_t); particle 0 stays the previous solution x_t, particle 1 is the prediction.
    refine_share: the fraction of the swarm (the last particles) drawn with smaller steps,
    refine_global_scale x sigma for the global pose and refine_finger_scale x sigma for the
    fingers: a local search beside the paper's wide one (0 = the paper's sampling only).
    recombine: each generation, one particle is replaced by the pose made of the best-fitting
    finger of any particle (:mod:`taichand.recombine`).
    jump_particles: that many particles of the wide half redraw one finger's curl (a different
    finger each, cycling over frames): its three flexions set to c times their upper bounds, c
    uniform in [0, 1], the rest of the pose at the centre. A finger lost far from its true
    angles (hidden behind the others, say) then has candidates to come back from, which
    recombination can take; one number per finger covers the curl range in a few frames.
    None (the default): :func:`default_jumps` of the swarm size, 10 from 64 particles up, else 2.
    hold_tolerance: after each tracking run, fingers go back to their previous angles when that
    scores no worse than the swarm's best plus hold_tolerance x its E (0, the default: ties and
    improvements only; -1: never). A finger that no view sees leaves E unchanged wherever it is,
    so the swarm lets it drift with whatever particle improved the rest (measured: a thumb
    hidden from the one depth camera wandered 50-90 mm in 20 frames, then took 5-10 frames to be
    found again); held, it waits where it was last seen (docs/design.md, section 4).
    finger_prior: W >= 0; the main search's E gains W x (seeing depth views) x the squared
    distance of the 20 finger angles from the previous estimate's (rad^2), so of poses the data
    score alike the one that moved a hidden finger least wins; not while a (re)initializing
    frame's candidates are judged. Colour views do not count: there a finger in front of the
    palm moves only edges, and the prior held it wrong (two colour views 6.69 -> 8.67 mm). 0
    (the default, the paper's E): 0.1 measured better on the ring protocol's one RGB-D camera
    (6.59 -> 5.40 mm from the true first pose, 5.91 -> 5.72 from automatic starts) and from
    automatic starts on a Kinect-like camera with an arm (12.84 -> 11.49), worse from its true
    first pose and on short clips at 24 x 12 (docs/results.md, "A prior for what the camera cannot see").
    lost_score: E per seeing view above which a frame counts as bad; lost_ratio: a frame is bad
    too when its E per seeing view exceeds lost_ratio x the median of the last lost_window good
    frames' (once lost_min_history of them exist; 0 disables): a fixed threshold alone misses a
    fit that degrades from a low score, and what E a good fit reaches depends on the rig, the
    views' kinds and the data. lost_min_hand: a frame is bad too when the tiles of the views that
    see the estimate hold less observed hand (skin, or a depth view's hand mask) than this share
    of one tile, summed, or when no view sees it, while some view observes skin: the estimate
    has left the hand, whatever its E (measured: a pose put 2 m to the side scored E 20 per view,
    below lost_score, one behind the camera E 0 with no view seeing it, and both reported
    tracking on every frame). lost_min_overlap: a frame is bad too when less than this share of
    the estimate's rendered hand pixels, summed over the views that see it, lies on observed
    hand, while those views' tiles hold some (lost_min_hand): the model is drawn beside the hand
    it should explain (measured: a hand re-entering a Kinect-like camera's view was re-found from
    a blob at the image border, drawn half off the image over pixels without skin or depth, E 20
    per view, and reported tracking for 16 frames 200-275 mm off; tracked frames put 0.92-0.98 of
    their pixels on the hand, the capsule hand with its forearm included). A (re)initialization
    whose result no view sees, or that fails this test, is reported lost and searches again on
    the next frame. lost_frames: that many bad frames in a row = lost. lost_search_ratio,
    lost_searches: the good frames' history outlives a re-initialization, and a search's result,
    with the frames tracked from it until one is good, is bad above lost_search_ratio x that
    history's median (a fit the search just found has earned less trust than one tracked for a
    while); lost_frames such frames in a row search again, and the search's candidates include
    the pose it replaces, so a better fit wins. Only after lost_searches bad searches in a row
    is the history dropped and the last result taken as the new normal (0: every search drops
    it, the rule before). Why: on a Kinect-like camera, hands that came back into view were
    re-found 47-268 mm off at E 12.7-16.3 per view, against 4-6 for the good frames before the
    loss (and 3.4-4.9 for the truth tracked once the hand was back in view), and the search's
    result became the history's new normal, reported tracking (docs/results.md, "A hand that leaves the
    view and comes back"). init_*: the
    wide search (with one depth view its restarts start at the skin blob's centre and at its two
    ends: an arm in the blob drags the centre away from the hand); the frame that (re)initializes
    is then tracked from every restart's result and, with init_flip, from each one turned 180
    degrees about the palm's long axis (palm and back of the hand swapped, the thumb on the
    other side: the mirror image a flat hand's silhouette barely tells apart), and the lowest E
    per seeing view wins (docs/design.md section 4); with init_keep, a re-initialization also
    tracks the frame from the pose before the loss (one more candidate; a wrong start on the
    forearm otherwise won). init_retry_ratio, init_retry_mm: when the two best of those candidates
    put the palm centre more than init_retry_mm apart and the second's E is within
    init_retry_ratio of the best's, the wide search runs once more with other seeds and its
    results are judged with the rest (0: never; measured: a start on the forearm, the model's hand
    pointing at the elbow, won by 2 % over a hand 21 mm off, docs/design.md section 4).
    init_end_quat_sigma: with one depth view, each end of the blob also gets a restart turned to
    lie along the blob there (:func:`end_orientation`: the palm's long axis along the blob's
    local principal axis, pointing at the end), its quaternion components drawn with this sigma
    instead of 1.0; 0 = those two restarts do not run (measured: a random capsule hand on a
    Kinect-like camera with the arm, started on the forearm at 179 mm off without them, 319 mm
    over 360 frames uncalibrated, 29.46 with the default calibration, 13.67 with them; docs/results.md,
    "Orientation from the blob's end").
    init_min_hand: a depth view's blob starts the search only when it covers this share of the
    model's outline (:meth:`HandModel.outline_area_mm2`) at its median depth; a sliver of a hand
    entering the view waits for more of it (measured: started from 90-650 pixels at the border,
    0.01-0.07 of the outline, the search put the hand 200-700 mm off; a whole hand seen edge-on
    from the ring's camera 0 covers 0.33-0.89), or when its blob touches the image's border,
    init_edge_hand of it (part of a hand coming into view: started from 0.2-0.3, the search put
    it 70-300 mm off; with the forearm in view a hand's blob covers 0.76 or more).
    flip_recheck: with init_flip, the multiframes after a search found the hand (the first frame
    or a re-initialization) on which the estimate is judged against its mirror image again
    (:meth:`Tracker._track_or_mirror`: the mirror tracked on the frame beside the frame's usual
    run): a hand found curled or edge-on, where palm and back look alike, is looked at again as
    it turns or opens (measured: a hand re-found as a fist turned over stayed turned over, 90-106
    mm off, at E 13-21 per view for the remaining 55 frames; docs/results.md, "A hand that leaves the view
    and comes back"). () = never. flip_margin: the mirror image wins a recheck only with an E per
    seeing view under this share of the estimate's (a hand half in view, where both fit as
    badly, was turned over by a recheck without it).
    thumb_recheck: on each tracked multiframe a depth view sees, that many estimates with the
    thumb redrawn at random (at most the swarm's size; 0 = off) are scored on the frame's tiles,
    and the best, tracked on the frame, replaces the estimate when it scored under thumb_margin
    of its E (:meth:`Tracker._thumb_recheck`). Why: from one depth camera the thumb, once lost
    behind the palm, stayed lost after it came back into view (one-off diagnosis of a 360-frame
    run: on 116 of the 181 frames with its tip over 20 mm off, the true pose scored lower than
    the estimate, so the search, not the objective, failed there; docs/results.md, "A second look at the
    thumb"). Colour-only frames are left out: on two colour views it never won in six runs, and
    cost a sixth of their frame rate.
    init_judge_passes: each of those candidates is tracked on the frame that many times, each
    pass from the one before's result, and judged by the last pass's E: each pass scores
    against tiles cut around its own start, so a first pass's E flatters a start whose tiles
    miss part of the hand (measured: a start 74 mm off won at E 8.8 per view, 16.1 when tracked
    again; docs/results.md, "The judge's second pass"). depth: how depth views cut the hand mask.
    """

    particles: int = 64
    generations: int = 25
    tile: int = TILE
    roi_margin: float = 0.15
    sigma: tuple = tuple(P.DEFAULT_SIGMA)
    seed: int = 0
    objective: ObjectiveSettings = field(default_factory=ObjectiveSettings)
    pso: PSOSettings = field(default_factory=PSOSettings)
    lost_score: float = 25.0
    lost_ratio: float = 3.0
    lost_window: int = 30
    lost_min_history: int = 10
    lost_frames: int = 3
    lost_search_ratio: float = 2.0
    lost_searches: int = 5
    lost_min_hand: float = 0.01
    lost_min_overlap: float = 0.25
    init_particles: int = 128
    init_generations: int = 40
    init_restarts: int = 3
    init_position_sigma_mm: float = 40.0
    init_end_quat_sigma: float = 0.3
    init_flip: bool = True
    flip_recheck: tuple = (5, 15, 30, 60)
    flip_margin: float = 0.7
    init_keep: bool = True
    init_retry_ratio: float = 1.1
    init_retry_mm: float = 50.0
    init_judge_passes: int = 2
    min_blob_pixels: int = 30
    init_min_hand: float = 0.15
    init_edge_hand: float = 0.6
    predict: float = 1.0
    refine_share: float = 0.5
    refine_global_scale: float = 0.25
    refine_finger_scale: float = 0.5
    recombine: bool = True
    jump_particles: int | None = None
    hold_tolerance: float = 0.0
    finger_prior: float = 0.0
    thumb_recheck: int = 64
    thumb_margin: float = 0.8
    depth: DepthSettings = field(default_factory=DepthSettings)

    def objective_settings(self, part_sums: bool) -> ObjectiveSettings:
        """The objective's settings as every engine of this tracker scores with them (and
        calibration from its tiles): ``objective`` with ``part_sums`` and the depth views'
        forearm cut per hypothesis when ``depth`` asks for it."""
        return replace(self.objective, part_sums=part_sums, forearm_cut=self.depth.forearm_cut == "hypothesis",
                       forearm_margin_mm=self.depth.margin_mm)

    def __post_init__(self):
        for name in ("particles", "generations", "tile", "init_particles", "init_generations", "init_restarts", "lost_frames",
                     "init_judge_passes",
                     "lost_window", "lost_min_history"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"TrackerSettings.{name} must be a positive integer, got {v!r}")
        if self.jump_particles is not None and (not isinstance(self.jump_particles, (int, np.integer))
                                                or self.jump_particles < 0):
            raise ValueError(f"TrackerSettings.jump_particles must be an integer >= 0 or None (by swarm size), "
                             f"got {self.jump_particles!r}")
        if not isinstance(self.thumb_recheck, (int, np.integer)) or isinstance(self.thumb_recheck, bool) \
                or self.thumb_recheck < 0:
            raise ValueError(f"TrackerSettings.thumb_recheck must be a whole number >= 0 (candidates per multiframe, "
                             f"0 = off), got {self.thumb_recheck!r}")
        if not (np.isfinite(self.lost_search_ratio) and self.lost_search_ratio >= 1.0):
            raise ValueError(f"TrackerSettings.lost_search_ratio must be a finite number >= 1 (a multiple of the good "
                             f"frames' median E), got {self.lost_search_ratio!r}")
        if not isinstance(self.lost_searches, (int, np.integer)) or isinstance(self.lost_searches, bool) \
                or self.lost_searches < 0:
            raise ValueError(f"TrackerSettings.lost_searches must be a whole number >= 0 (searches judged bad in a "
                             f"row before the history of good frames is dropped; 0 = at every search), got "
                             f"{self.lost_searches!r}")
        for name in ("refine_share", "lost_min_overlap", "init_min_hand", "init_edge_hand", "flip_margin",
                     "thumb_margin"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"TrackerSettings.{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("predict", "refine_global_scale", "refine_finger_scale", "lost_score", "lost_ratio",
                     "lost_min_hand", "init_retry_ratio", "init_retry_mm", "finger_prior", "init_end_quat_sigma"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"TrackerSettings.{name} must be a finite number >= 0, got {v!r}")
        if not (np.isfinite(self.hold_tolerance) and (self.hold_tolerance >= 0 or self.hold_tolerance == -1)):
            raise ValueError(f"TrackerSettings.hold_tolerance must be a finite number >= 0, or -1 (off), got "
                             f"{self.hold_tolerance!r}")
        try:
            sigma = np.asarray(self.sigma, np.float64)
        except (TypeError, ValueError):
            sigma = None
        if sigma is None or sigma.shape != (P.NUM_PARAMS,) or not np.all(np.isfinite(sigma)) or np.any(sigma < 0):
            raise ValueError(f"TrackerSettings.sigma must be {P.NUM_PARAMS} finite non-negative numbers, "
                             f"got {self.sigma!r}")
        if self.tile > MAX_TILE:
            # a tile's buffers grow with its square per particle and view: beyond this they only cost memory
            raise ValueError(f"TrackerSettings.tile must be at most {MAX_TILE} pixels, got {self.tile!r}")
        if not isinstance(self.seed, (int, np.integer)) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"TrackerSettings.seed must be a whole number >= 0, got {self.seed!r}")
        if not all(isinstance(k, (int, np.integer)) and not isinstance(k, bool) and k >= 1 for k in self.flip_recheck):
            raise ValueError(f"TrackerSettings.flip_recheck must be whole numbers >= 1 (multiframes after a search), "
                             f"got {self.flip_recheck!r}")


class Estimate(NamedTuple):
    """One multiframe's result. pose (27,), score (E of the pose; None when nothing was scored),
    keypoints (21, 3) and reference_points (6, 3) in mm (world), generation_scores (G,) best E
    after each generation, timings (stage -> seconds), status, boxes (per view ROI or None); the
    observation tiles stay on the device (:meth:`Tracker.observation_tiles` reads them back).
    part_pixels (6,): the tile pixels where the estimate shows its palm and each finger (thumb ..
    little, :data:`taichand.pose.PARTS`) in front, summed over the views that see it (None when nothing was
    scored): a finger at or near 0 is one no camera sees, its angles the frames before's, held or
    guessed (docs/results.md, "What the cameras see of each finger"). smoothed: whether pose, keypoints and
    reference points were smoothed over time after tracking (:mod:`taichand.smoothing`)."""

    frame: int
    pose: np.ndarray
    score: float | None
    keypoints: np.ndarray
    reference_points: np.ndarray
    generation_scores: np.ndarray
    timings: dict
    status: str
    boxes: list
    part_pixels: np.ndarray | None = None
    smoothed: bool = False  # pose, keypoints and reference points from taichand.smoothing, not as tracked


def _per_view(result) -> float:
    """E per seeing view of a :meth:`Tracker._optimize` result."""
    return result[1] / max(float(result[4].sum()), 1.0)


def other_side_fits_better(tracker: "Tracker", score: float, init_pose=None) -> tuple[str, float | None, bool]:
    """The tracker's last multiframe tracked once more with the other hand's model (the same
    shape and settings, from ``init_pose`` or the automatic start; a throwaway tracker, so
    ``tracker`` is untouched). ``score``: the tracked model's E of that multiframe. Returns (the
    other side, its E or None, whether that is under HAND_SIDE_RATIO x ``score``)."""
    other = "left" if tracker.model.side == "right" else "right"
    probe = Tracker(HandModel(shape=tracker.model.shape, side=other), tracker.rig, tracker.settings, init_pose=init_pose)
    e = probe.step(tracker.last_observations).score
    return other, e, e is not None and score is not None and e < HAND_SIDE_RATIO * score


def flipped_about_long_axis(pose: np.ndarray) -> np.ndarray:
    """``pose`` (27,) turned 180 degrees about its palm's long axis (the hand frame's +y, through
    the palm centre): palm and back swapped, joint angles kept."""
    out = np.array(pose, np.float64)
    R = P.quat_to_matrix(out[3:7] / np.linalg.norm(out[3:7])) @ np.diag([-1.0, 1.0, -1.0])
    out[3:7] = P.matrix_to_quat(R)
    return out


class _Engine:
    """Renderer + objective + tile sampler + swarm for one batch size, the swarm writing the poses
    in place."""

    def __init__(self, model, cameras: Sequence[Camera], particles: int, tile: int, settings: TrackerSettings,
                 max_generations: int, recombine: bool = False):
        self.renderer = TileRenderer(model, particles, len(cameras), tile)
        # Part sums on for every engine (the wide initial search does not recombine): the main and
        # the wide search then share one compiled generation kernel.
        self.objective = Objective(self.renderer, settings.objective_settings(part_sums=True))
        self.swarm = Swarm(particles, P.NUM_PARAMS, P.LOWER, P.UPPER, settings.pso, max_generations=max_generations,
                           positions=self.renderer.kin.poses)
        self.search = HandSearch(self.objective, self.swarm, recombine)
        self.sampler = TileSampler(self.objective, cameras)

    def set_observation(self, maps, boxes, weights) -> list:
        """The observation tiles cut from ``maps`` (skin, edges, depth, with_depth) at ``boxes`` and
        the tile cameras (returned)."""
        skin, edges, depth, with_depth = maps
        return self.sampler.sample(skin, edges, boxes, weights, depth, with_depth)

    def run(self, centre, sigma, seed: int, generations: int, spread_centre=None, sigma_alt=None, split=None,
            jumps=None):
        sw = self.swarm
        sw.reset_around(centre, sigma, seed, spread_centre, sigma_alt, split)
        if jumps is not None:
            sw.set_particles(*jumps)
        self.search.run_generations(generations)
        return sw.result()

    def score_poses(self, poses) -> np.ndarray:
        """E (k,) of ``poses`` (k <= P, 27) on the current tiles, written over the first k particles
        after a run: one evaluation + tell (a pose that beats the swarm's best becomes it)."""
        poses = np.asarray(poses)
        self.swarm.set_particles(np.arange(len(poses)), poses)
        with self.renderer.live_poses(len(poses)):  # the other particles are not rendered again
            self.search.run_generation(step=False)
        return self.objective.scores()[:len(poses)]

    def hold_fingers(self, best, score: float, previous, tolerance: float):
        """``best`` (27,) with the largest set of fingers put back to their angles in ``previous``
        whose E stays within ``tolerance`` x ``score`` of the run's best, and its E; ``best`` and
        ``score`` when no set does. One more evaluation of the swarm's batch on the same tiles:
        every non-empty set of the five fingers when the swarm has 31 particles or more, else each
        finger alone and all five."""
        sets = _HOLD_SETS if self.swarm.P >= len(_HOLD_SETS) else _HOLD_SETS_SMALL[:self.swarm.P]
        rows = np.repeat(np.asarray(best, np.float64)[None], len(sets), axis=0)
        for r, fingers in enumerate(sets):
            for f in fingers:
                fs = P.finger_slice(P.FINGERS[f])
                rows[r, fs] = previous[fs]
        E = self.score_poses(rows)
        limit = score + tolerance * abs(score)
        ok = [r for r in range(len(sets)) if E[r] <= limit]
        if not ok:
            return best, score
        r = max(ok, key=lambda r: (len(sets[r]), -E[r]))
        return rows[r], float(E[r])


#: Finger sets (indices into pose.FINGERS) that Engine.hold_fingers tries: all 31 non-empty ones,
#: largest first; for swarms under 31 particles each finger alone and all five.
_HOLD_SETS = sorted((tuple(f for f in range(5) if m >> f & 1) for m in range(1, 32)), key=lambda t: (-len(t), t))
_HOLD_SETS_SMALL = [tuple(range(5))] + [(f,) for f in range(5)]


#: DepthSettings.segment = "auto": once the choice (skin or depth alone) has tracked this many
#: good frames, (re)initializations keep it until :meth:`Tracker.reset`. Measured: a hand leaving
#: a Kinect-like camera's view left a sliver at the border whose nearest blob, reaching into the
#: wall, was hand-sized with 5 % skin; the re-initialization switched to depth alone and tracked
#: the wall as the hand (E 12-17 per view, over a metre off) while the hand was out of view.
SEGMENT_SETTLED_FRAMES = 30


def touches_border(mask: np.ndarray) -> bool:
    """Whether a (H, W) blob mask reaches the image's outermost rows or columns."""
    return bool(mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())


def _frame_seed(seed: int, frame: int, salt: int = 0) -> int:
    return int(np.random.SeedSequence([seed, frame, salt]).generate_state(1)[0])


def normalize_pose(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, np.float64).copy()
    n = np.linalg.norm(x[3:7])
    x[3:7] = x[3:7] / n if n > 1e-9 else [1.0, 0.0, 0.0, 0.0]
    if x[3] < 0:
        x[3:7] *= -1
    return x


def triangulate(cameras: Sequence[Camera], points_px: Sequence[np.ndarray]) -> np.ndarray:
    """Linear (DLT) triangulation of one point seen at ``points_px[i]`` by ``cameras[i]``."""
    rows = []
    for cam, (u, v) in zip(cameras, points_px):
        Pm = cam.K @ np.c_[cam.R, cam.t]
        rows += [u * Pm[2] - Pm[0], v * Pm[2] - Pm[1]]
    _, _, vt = np.linalg.svd(np.array(rows))
    X = vt[-1]
    return X[:3] / X[3]


def blob_ends(points: np.ndarray, inward_mm: float, tail: float = 0.02) -> list:
    """Two (start, outward) pairs, one at each end of a blob's measured surface ``points`` (N, 3), mm:
    along the points' principal axis, the mean of the outermost ``tail`` share of the points at
    each end, moved ``inward_mm`` back along the axis (never past the centroid). With the forearm
    in view the blob is arm and hand and the hand's centre lies about half a hand length inside
    one end. Taken in 3-D, not in the image: an arm that points at the camera is short in the
    image and long in depth, and its image half nearer the hand lies at the arm's depth.
    outward: the unit axis pointing towards that end (:func:`end_orientation`)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) < 10:
        return []
    centroid = pts.mean(axis=0)
    d = pts - centroid
    axis = np.linalg.eigh(d.T @ d)[1][:, -1]
    t = d @ axis
    k = max(1, int(np.ceil(tail * len(t))))
    out = []
    for sign in (1.0, -1.0):
        far = np.argpartition(-sign * t, k - 1)[:k]
        reach = float(np.mean(sign * t[far]))
        start = pts[far].mean(axis=0) - sign * axis * min(inward_mm, max(reach, 0.0))
        out.append((start, sign * axis))
    return out


def end_orientation(points: np.ndarray, start: np.ndarray, outward: np.ndarray, radius_mm: float):
    """A hand orientation (quaternion w, x, y, z) for a start at one end of a blob: the hand
    frame's +y (the palm's long axis) along the principal axis of the blob's surface ``points``
    (N, 3), mm, within ``radius_mm`` of ``start``, pointing along ``outward`` (towards that end),
    and its +z (the palm's normal) along their thinnest direction; None where fewer than 10
    points lie there or the axis is ill-defined. The normal's sign is arbitrary: the turn
    about the long axis that swaps it is the mirror image every candidate is judged with
    (``init_flip``). Why: the wide search, drawing orientations around the rest pose, missed the
    hand at the right end of the blob (the truth scored E 9.8 on its tiles, the search's best
    15.5) and a hand on the forearm won (docs/results.md, "Orientation from the blob's end")."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    sel = pts[np.linalg.norm(pts - np.asarray(start, np.float64), axis=1) < radius_mm]
    if len(sel) < 10:
        return None
    d = sel - sel.mean(axis=0)
    w, v = np.linalg.eigh(d.T @ d)
    if not w[-1] > 1e-6 * len(sel) or not w[-1] > w[0]:  # all points within a micron: no axis
        return None
    y = v[:, -1] * (1.0 if float(v[:, -1] @ outward) >= 0 else -1.0)
    z = v[:, 0] - float(v[:, 0] @ y) * y
    z /= np.linalg.norm(z)
    R = np.stack([np.cross(y, z), y, z], axis=1)  # columns: the hand frame's axes in the world
    return P.matrix_to_quat(R)


def blob_points(cam: Camera, depth: np.ndarray, mask: np.ndarray, band, max_points: int = 20000) -> np.ndarray:
    """World points (N, 3), mm, of the pixels of ``mask`` whose measured depth lies strictly
    inside ``band`` (lo, hi) (lo >= 0: never an unmeasured pixel), back-projected through
    ``cam`` (an ideal camera: no distortion); at most about ``max_points`` of them, evenly
    strided."""
    vs, us = np.nonzero(mask & (depth > band[0]) & (depth < band[1]))
    step = max(1, len(us) // max_points)
    us, vs = us[::step], vs[::step]
    z = depth[vs, us].astype(np.float64)
    rays = np.linalg.solve(cam.K, np.stack([us, vs, np.ones_like(us)]).astype(np.float64))
    return ((rays * z).T - cam.t) @ cam.R  # R^T (p - t), row-wise


class Tracker:
    """Tracks one hand through multiframes from a calibrated rig.

    Args:
        model: the hand model (size settings included).
        rig: the cameras, in the order observations are given.
        settings: budget and behaviour.
        init_pose: the first frame's pose (27,); None = find the hand automatically.
    Needs Taichi initialized (:func:`taichand.init`).
    """

    def __init__(self, model: HandModel, rig: CameraRig, settings: TrackerSettings = TrackerSettings(), init_pose=None):
        if backend.current() is None:
            raise RuntimeError("call taichand.init() before building a Tracker (it chooses the backend: "
                               "taichand.init('auto'), 'cpu', 'vulkan' or 'cuda')")
        self.model, self.rig, self.settings = model, rig, settings
        # DepthSettings.segment: "depth" always, "auto" decides at the first frame and at every
        # (re)initialization (_decide_segment)
        self._by_depth = settings.depth.segment == "depth"
        self._auto_segment = settings.depth.segment == "auto"
        # Observations are undistorted onto each camera's ideal pinhole, so ROI maths uses those.
        self.ideal = [Camera(c.name, c.width, c.height, c.K, c.R, c.t) for c in rig]
        self._undistort = {c.name: Undistorter(c) for c in rig if c.has_distortion}
        gmax = max(settings.generations, settings.init_generations)
        self.engine = _Engine(model, self.ideal, settings.particles, settings.tile, settings, gmax, settings.recombine)
        self._wide: _Engine | None = None
        self.frame = 0
        self._bad = 0
        self._last_tiles = None  # (engine, zoomed cameras, boxes, in_view) of the last optimization
        self.last_observations: list[Observation] | None = None
        self._roi_joints = None  # (poses (2, 27), their joint frames) for the next ROI
        self.reset(init_pose)

    def reset(self, pose=None, found: bool = False) -> None:
        """Forget the past; start from ``pose`` (or search for the hand on the next frame).
        ``found``: the pose came from a search (a calibration's, say), so the mirror rechecks that
        follow a search (``flip_recheck``) follow it too."""
        if pose is not None:
            pose = P.check_poses(pose, "init pose")
            if pose.shape != (P.NUM_PARAMS,):
                raise ValueError(f"init pose must have {P.NUM_PARAMS} numbers, got shape {pose.shape}")
        self.pose = None if pose is None else normalize_pose(pose)
        self._previous = None
        self._roi_joints = None
        # (21, 3) of the last tracked estimate, for a depth view's forearm cut; a given start pose
        # is trusted like one (without it the first frame's arm pulled the hand down it)
        self._keypoints = None if pose is None else self.model.keypoints(self.pose[None])[0]
        self._good_scores: list[float] = []  # E per seeing view of the last good frames
        self._bad = 0
        # searches in a row whose result was bad, no good frame since (> 0: judged at lost_search_ratio)
        self._bad_searches = 0
        self._segment_open = self._auto_segment  # segment = "auto": decide on the next frame
        self._segment_good = 0  # good frames tracked with the current choice (SEGMENT_SETTLED_FRAMES)
        # multiframes tracked since a search found the hand (flip_recheck)
        self._since_search = 0 if found and pose is not None else None

    @property
    def by_depth(self) -> bool:
        """Whether depth views find the hand by depth alone now (DepthSettings.segment "depth", or
        "auto" once it found that the skin map misses the hand)."""
        return self._by_depth

    def _decide_segment(self, observations) -> None:
        """DepthSettings.segment = "auto": by depth alone when every depth view that shows
        something of a hand's area (:func:`taichand.cues.skin_misses_hand`) finds the skin map
        missing it; with no such view the choice stays as it was."""
        s = self.settings
        area = self.model.outline_area_mm2()
        votes = [skin_misses_hand(o.skin, o.depth, cam, area, s.depth.init_band_mm, s.min_blob_pixels)
                 for o, cam in zip(observations, self.ideal) if o.depth is not None]
        votes = [v for v in votes if v is not None]
        if votes and all(votes) != self._by_depth:
            self._by_depth = all(votes)
            self._segment_good = 0
        self._segment_open = False

    def set_model(self, model: HandModel) -> None:
        """Track on with another hand model (a calibrated shape, say): the tables are uploaded,
        nothing is compiled again."""
        self.model = model
        for engine in (self.engine, self._wide):
            if engine is not None:
                engine.renderer.kin.set_model(model)
        self._roi_joints = None

    # ------------------------------------------------------------------ observations
    def observe(self, images=None, masks=None, edges=None, skin: SkinSettings = SkinSettings(),
                edge: EdgeSettings = EdgeSettings(), depths=None) -> list[Observation]:
        """Cues for one multiframe from per-camera RGB images and / or masks and edge maps (and
        depth maps, entries None for cameras without one)."""
        V = len(self.rig)
        lists = {}
        for name, val in (("images", images), ("masks", masks), ("edges", edges), ("depths", depths)):
            if val is not None and len(val) != V:
                raise ValueError(f"{name}: expected {V} (one per camera), got {len(val)}")
            lists[name] = val if val is not None else [None] * V
        # Distances are left to make_tiles, which computes them around each ROI only; a depth
        # view whose D has no edge term gets no Canny (its tiles' distances are never read).
        edges_in_depth_views = self.engine.sampler.distances_in_depth_views
        return [observe(c, lists["images"][v], lists["masks"][v], lists["edges"][v], skin, edge, self._undistort.get(c.name),
                        distance=False, depth=lists["depths"][v],
                        edges_needed=lists["depths"][v] is None or edges_in_depth_views)
                for v, c in enumerate(self.rig)]

    def track(self, images=None, masks=None, edges=None, depths=None) -> Estimate:
        """Observe and :meth:`step` one multiframe; ``depths``: per camera a depth map registered
        to its image (uint16 / float mm of z, 0 = none) or None for a camera without depth."""
        t0 = time.perf_counter()
        obs = self.observe(images, masks, edges, depths=depths)
        t_obs = time.perf_counter() - t0
        est = self.step(obs)
        est.timings["observe"] = t_obs
        est.timings["total"] += t_obs
        return est

    # ------------------------------------------------------------------ the loop
    def step(self, observations: Sequence[Observation]) -> Estimate:
        """Process one multiframe of observations (one per camera) and return the estimate
        (the observations stay in ``last_observations`` until the next step)."""
        if len(observations) != len(self.rig):
            raise ValueError(f"expected {len(self.rig)} observations (one per camera), got {len(observations)}")
        if not all(isinstance(o, Observation) for o in observations):
            raise TypeError(f"expected Observations (Tracker.observe makes them from images), got "
                            f"{[type(o).__name__ for o in observations]}; Tracker.track takes images")
        for c, o in zip(self.rig, observations):
            for name in ("skin", "edges", "depth"):
                m = getattr(o, name)
                if name == "depth" and m is None:
                    continue
                if np.shape(m) != (c.height, c.width):
                    raise ValueError(f"camera {c.name!r}: observation {name} map has shape {np.shape(m)}, "
                                     f"calibration says {c.width}x{c.height} (expected ({c.height}, {c.width}))")
        if (self._auto_segment and self._segment_good < SEGMENT_SETTLED_FRAMES
                and (self._segment_open or self.pose is None or self._bad >= self.settings.lost_frames)):
            self._decide_segment(observations)
        if self._by_depth:  # segmented by depth alone: a depth view's skin is its measured pixels
            observations = [o if o.depth is None else o._replace(skin=measured_pixels(o.depth)) for o in observations]
        self.last_observations = list(observations)
        t_start = time.perf_counter()
        timings = {}
        frame = self.frame
        self.frame += 1
        self._last_tiles = None
        if not any(o.skin.any() for o in observations):
            # The hand left every view: keep the last pose, say so, search when it returns.
            self._bad = self.settings.lost_frames
            return self._estimate(frame, self.pose, None, np.zeros(0), timings, LOST, [None] * len(self.rig), t_start)
        t0 = time.perf_counter()
        shape = (self.engine.sampler.Hmax, self.engine.sampler.Wmax)
        edges = stack_maps([o.edges for o in observations], shape)
        depth, with_depth = self._depth_maps(observations, shape)
        timings["roi"] = time.perf_counter() - t0
        previous = None
        if self.pose is None or self._bad >= self.settings.lost_frames:
            status = INITIALIZED if self.pose is None else REINITIALIZED
            previous = self.pose if self.settings.init_keep else None
            starts = self._initialize(observations, edges, depth, with_depth, frame, timings)
            if starts is None:
                return self._estimate(frame, self.pose, None, np.zeros(0), timings, LOST, [None] * len(self.rig), t_start)
            self.pose = starts[0]
            self._bad = 0
            self._keypoints = None  # no forearm cut from a pose the wide search just found
        else:
            status = TRACKING
        run = (observations, shape, edges, depth, with_depth, frame, timings)
        rechecked = False
        if status != TRACKING:
            def more():  # the wide search again, other seeds
                return self._initialize(observations, edges, depth, with_depth, frame, timings, salt=200)

            result = self._track_from_starts(starts, run, keep=previous, more=more)
            self._since_search = 0
        elif self._since_search is not None and self._since_search in self.settings.flip_recheck and self.settings.init_flip:
            result, rechecked = self._track_or_mirror(run)
        else:
            result = self._track_from_pose(*run)
            if self.settings.thumb_recheck > 0:
                result, rechecked = self._thumb_recheck(result, run, frame)
        if status == TRACKING and self._since_search is not None:
            self._since_search += 1
        pose, score, history, boxes, weights = result
        per_view = _per_view(result)
        sees = self._sees_hand()
        astray = not sees or self._overlap(pose) < self.settings.lost_min_overlap
        parts = self._part_pixels() if sees else np.zeros(len(P.PARTS), np.int64)
        bad = True if astray else self._is_bad(per_view, status)
        if astray and status != TRACKING:
            # The search found nothing the views show: say so and search again next frame.
            status = LOST
            self._bad = self.settings.lost_frames
        else:
            self._bad = self._bad + 1 if bad else 0
        if status == TRACKING and not bad:
            self._segment_good += 1
        if status == TRACKING and self._bad >= self.settings.lost_frames:
            status = LOST
        self._previous = self.pose if status == TRACKING and not rechecked else None
        self.pose = pose
        return self._estimate(frame, pose, score, history, timings, status, boxes, t_start, parts)

    def _track_or_mirror(self, run):
        """A flip_recheck frame: the estimate's mirror image is tracked on the frame (as a
        search's candidates are, ``init_judge_passes`` times), then the frame as on any other
        (last, so its tiles stay on the device, and the very run a frame without a recheck
        makes); the mirror wins, tracked again, only with an E per seeing view under
        ``flip_margin`` of that run's. The mirror's runs predict no motion: the last frame's was
        the un-mirrored hand's (measured: docs/results.md, "A hand that leaves the view and comes back").
        Returns (result, whether the mirror won)."""
        start, previous = self.pose, self._previous
        self._previous = None  # the last frame's motion predicts nothing for the mirror image
        _, mirror_start, mirror_score = self._judged_run(flipped_about_long_axis(start), run)
        self.pose, self._previous = start, previous
        result = self._track_from_pose(*run)
        if self._sees_hand() and mirror_score < self.settings.flip_margin * _per_view(result):
            self.pose, self._previous = mirror_start, None
            return self._track_from_pose(*run, prior=False), True
        return result, False

    def _thumb_recheck(self, result, run, frame):
        """A tracked frame that a depth view sees: the estimate with its thumb's four angles
        drawn uniformly within their bounds (``thumb_recheck`` candidates, as many as the swarm
        holds at most) is scored on the frame's tiles, one evaluation; the best, tracked on the
        frame from that start, wins only where it scored under ``thumb_margin`` of the estimate's
        E. Otherwise the frame's result is the one without the recheck (the candidates only
        overwrite swarm rows the next frame draws again). Returns (result, whether it won)."""
        pose, score, weights = result[0], result[1], result[4]
        with_depth = run[4]
        if (with_depth is None or not (np.asarray(weights)[with_depth] > 0).any() or not np.isfinite(score)
                or score <= 0):
            return result, False
        k = min(self.settings.thumb_recheck, self.engine.swarm.P)
        fs = P.finger_slice("thumb")
        rng = np.random.default_rng(_frame_seed(self.settings.seed, frame, 300))
        cands = np.repeat(np.asarray(pose, np.float64)[None], k, axis=0)
        cands[:, fs] = rng.uniform(P.LOWER[fs], P.UPPER[fs], size=(k, fs.stop - fs.start))
        E = self.engine.score_poses(cands)
        j = int(np.argmin(E))
        if not E[j] < self.settings.thumb_margin * score:
            return result, False
        self.pose, self._previous = cands[j], None
        return self._track_from_pose(*run, prior=False), True

    def _track_from_starts(self, starts, run, keep=None, more=None):
        """The (re)initializing frame tracked from each of the wide search's results (best wide E
        first) and, with ``init_flip``, from each one's mirror image, and at a re-initialization
        from ``keep``, the pose before the loss; the lowest E per seeing view wins. The main
        engine judges: the wide engine's E, on the blob's box at the wide search's budget, picked
        wrong starts (docs/design.md section 4). ``more`` (a callable: the wide search again,
        other seeds) is called when the best two put the palm far apart at nearly the same E
        (``init_retry_*``), and its results are judged too. The winner runs last (again, if it
        was not), so the tiles left on the device are its.

        Why ``keep``: a loss in a grasp re-initialized onto the forearm, the hand turned to point
        down the arm (its per-hypothesis forearm cut then removes the real hand as arm), at E 10.9
        per view, and tracking kept it there, 176 mm off, for the remaining 125 frames; tracked
        from the pose before the loss the same frame scored 8.3 (docs/design.md section 4)."""
        def with_mirrors(poses):
            return [p for start in poses for p in ((start, flipped_about_long_axis(start)) if self.settings.init_flip
                                                   else (start,))]

        cands, scores, palms = with_mirrors(starts), [], []
        if keep is not None:
            cands.append(np.asarray(keep, np.float64))

        last_start = []  # per candidate, the start of its last pass (the winner's is run again)

        def judge(poses):
            """Each pose judged in turn (:meth:`_judged_run`); the result of the last (its tiles
            are on the device)."""
            for c in poses:
                result, start, score = self._judged_run(c, run)
                last_start.append(start)
                scores.append(score)
                palms.append(self.model.reference_points(result[0][None])[0][5])
            return result

        result = judge(cands)
        order = np.argsort(scores)
        s = self.settings
        if (more is not None and s.init_retry_ratio > 0 and len(order) > 1 and np.isfinite(scores[order[1]])
                and scores[order[1]] <= s.init_retry_ratio * scores[order[0]]
                and np.linalg.norm(palms[order[0]] - palms[order[1]]) > s.init_retry_mm):
            # Two far-apart hands score alike: search again (other seeds) before choosing.
            extra = with_mirrors(more())
            cands += extra
            result = judge(extra)
        k = int(np.argmin(scores))
        if k != len(cands) - 1:  # the last candidate is the one just run
            self.pose = last_start[k]
            result = self._track_from_pose(*run, prior=False)
        return result

    def _judged_run(self, pose, run):
        """``pose`` tracked on the frame ``init_judge_passes`` times, each pass from the one
        before's result, without the finger prior, as a search's candidates are judged: (the last
        pass's result, that pass's start, its E per seeing view: inf where no view sees it, whose
        E of 0 would win)."""
        self.pose = pose
        for _ in range(self.settings.init_judge_passes):
            start = self.pose
            result = self._track_from_pose(*run, prior=False)
            self.pose = result[0]
        return result, start, (_per_view(result) if self._sees_hand() else np.inf)

    def _track_from_pose(self, observations, shape, edges, depth, with_depth, frame, timings, prior=True):
        """One tracking run of this multiframe from ``self.pose``: the ROI, the hand masks and the
        optimization; returns :meth:`_optimize`'s (pose, score, history, boxes, weights).
        ``prior``: with the finger prior (off for the candidates a (re)initialization judges:
        their start is no estimate; measured, pulled toward their own starts the judge chose a
        hand turned over)."""
        t0 = time.perf_counter()
        predicted, boxes, points = self._tracking_roi()
        maps = (self._skin_maps(observations, shape, self._tracking_bands(points), self._keypoints, boxes), edges,
                depth, with_depth)
        timings["roi"] += time.perf_counter() - t0
        return self._optimize(self.engine, self.pose, maps, frame, timings, self.settings.generations,
                              np.asarray(self.settings.sigma), boxes, spread_centre=predicted, prior=prior)

    def _sees_hand(self) -> bool:
        """Whether the last optimization's tiles, in the views that see its estimate, hold at
        least ``lost_min_hand`` of one tile's pixels of observed hand (TrackerSettings)."""
        engine, _, _, in_view = self._last_tiles
        if not np.any(in_view):
            return False
        observed = engine.objective.obs.view_stats.to_numpy()[:, V_SKIN]
        tile = engine.renderer.H * engine.renderer.W
        return float(observed[np.asarray(in_view, bool)].sum()) >= self.settings.lost_min_hand * tile

    def _overlap(self, pose) -> float:
        """The share of ``pose``'s rendered hand pixels, summed over the views that see it, that
        lie on observed hand (skin, or a depth view's hand mask in front of the pose's own wrist),
        on the last optimization's tiles: one more one-pose evaluation. 1 when nothing is
        rendered there (the view test of :meth:`_sees_hand` covers that case)."""
        engine, _, _, in_view = self._last_tiles
        engine.score_poses(np.asarray(pose)[None])
        sums = engine.objective.result.sums.to_numpy()[0][np.asarray(in_view, bool)]
        rendered = float(sums[:, S_RS].sum())
        if rendered <= 0.0:
            return 1.0
        on_hand = 0.5 * float((sums[:, S_OBS] + sums[:, S_RS] - sums[:, S_XOR]).sum())  # sum(o AND r)
        return on_hand / rendered

    def _part_pixels(self) -> np.ndarray:
        """(6,) front pixels of each part (:data:`taichand.pose.PARTS`) of the pose :meth:`_overlap` just put in
        the first particle, on the last optimization's tiles, summed over the views that see it.
        That pose is rendered again, shaded: the generation's own pass leaves a depth view's
        atlas unshaded (hits, not primitive ids) and its empty bins stale."""
        engine, _, _, in_view = self._last_tiles
        r = engine.renderer
        with r.live_poses(1):
            r.render()
        counts = r.front_pixels()[np.asarray(in_view, bool)].sum(axis=0)
        return np.bincount(self.model.primitive_part, weights=counts, minlength=len(P.PARTS)).astype(np.int64)

    def _is_bad(self, per_view: float, status: str) -> bool:
        """Whether a frame's E per seeing view says the fit failed (TrackerSettings.lost_*). Good
        frames feed the running history; a search puts the track on probation (judged at
        ``lost_search_ratio``) until a good frame, and drops the history only after
        ``lost_searches`` bad searches in a row (every search when 0)."""
        s = self.settings
        if status != TRACKING and self._bad_searches >= s.lost_searches:
            self._good_scores.clear()
            self._bad_searches = 0
        hist = self._good_scores
        ratio = s.lost_search_ratio if status != TRACKING or self._bad_searches > 0 else s.lost_ratio
        bad = per_view > s.lost_score
        if s.lost_ratio > 0 and len(hist) >= s.lost_min_history:
            bad = bad or per_view > ratio * float(np.median(hist))
        if not bad:
            hist.append(per_view)
            del hist[:-s.lost_window]
            self._bad_searches = 0
        elif status != TRACKING:
            self._bad_searches += 1
        return bad

    def _predict(self):
        """Constant-velocity prediction x_t + k (x_t - x_(t-1)), clipped to the bounds."""
        k = self.settings.predict
        if self._previous is None or k == 0:
            return self.pose
        prev = self._previous.copy()
        if np.dot(prev[3:7], self.pose[3:7]) < 0:  # q and -q are one rotation
            prev[3:7] *= -1
        return normalize_pose(P.clip_to_bounds(self.pose + k * (self.pose - prev)))

    def _tracking_roi(self):
        """(prediction, ROI boxes) of a tracking step: the boxes span the current pose and its
        prediction; the last finish's prediction and FK are used when it saw this same pose."""
        cached = self._roi_joints
        if cached is not None and np.array_equal(cached[0][0], self.pose):
            pair, joints = cached
        else:
            pair, joints = np.stack([self.pose, self._predict()]), None
        points = self.model.surface_points(pair, joints)
        return pair[1], roi_boxes(self.ideal, points, self.settings.roi_margin), points

    # ------------------------------------------------------------------ depth views
    def _depth_maps(self, observations, shape):
        """(V, H, W) float32 depth maps (zero-padded) and the (V,) flags of views with depth, or
        (None, None) when no view has depth."""
        with_depth = np.array([o.depth is not None for o in observations])
        if not with_depth.any():
            return None, None
        z = observations[0].depth
        if len(observations) == 1 and z.shape == shape and z.dtype == np.float32:
            return z[None], with_depth  # one camera: its map as it is, not a copy
        out = np.zeros((len(observations),) + shape, np.float32)
        for v, o in enumerate(observations):
            if o.depth is not None:
                out[v, :o.depth.shape[0], :o.depth.shape[1]] = o.depth
        return out, with_depth

    def _tracking_bands(self, points):
        """Per view the depth band (z_min, z_max) mm of the hand mask from the model's surface
        points (the pose and its prediction); views without depth ignore theirs."""
        m = self.settings.depth.band_for(self._by_depth)
        p = np.asarray(points).reshape(-1, 3)
        out = []
        for c in self.ideal:
            z = p @ c.R[2] + c.t[2]
            out.append((float(z.min()) - m, float(z.max()) + m))
        return out

    def _skin_maps(self, observations, shape, bands, keypoints=None, boxes=None):
        """The stacked skin maps, each depth view's cut to its hand mask (skin in the depth band,
        less the forearm behind the estimated wrist when ``keypoints`` (21, 3) are known);
        ``boxes`` (the ROI boxes the tiles are cut from, None entries for a whole image): the
        masks are computed within them only (the bilinear samples reach one pixel beyond)."""
        cut = [o.depth is not None and band is not None for o, band in zip(observations, bands)]
        # Depth views are written in place below: no full-frame copies.
        maps = stack_maps([None if c else o.skin for o, c in zip(observations, cut)], shape)
        fm = self.settings.depth.margin_mm
        wrist = axis = None
        if keypoints is not None and self.settings.depth.forearm_cut == "estimate":
            wrist = keypoints[0]
            a = keypoints[9] - keypoints[0]  # wrist -> middle finger base: the palm's long axis
            axis = a / max(np.linalg.norm(a), 1e-9)
        for v, (o, cam, band) in enumerate(zip(observations, self.ideal, bands)):
            if cut[v]:
                h, w = o.skin.shape
                box = None if boxes is None else boxes[v]
                region = None if box is None else crop_rect(box, cam.width, cam.height, 2)
                hand_mask(o.skin, o.depth, band, cam, wrist, axis, fm, region, out=maps[v, :h, :w],
                          close_holes=self._by_depth, erode_px=self.settings.depth.depth_erode_px if self._by_depth else 0)
        return maps

    def _optimize(self, engine: _Engine, centre, maps, frame, timings, generations, sigma, boxes, salt=0,
                  spread_centre=None, prior=True):
        t0 = time.perf_counter()
        boxes, in_view = tile_boxes(self.ideal, boxes)
        weights = in_view.astype(np.float32)
        cameras = engine.set_observation(maps, boxes, weights)
        t1 = time.perf_counter()
        if spread_centre is not None and np.array_equal(spread_centre, centre):
            spread_centre = None  # no prediction: particle 1 is a perturbation, not a copy of particle 0
        split, sigma_alt, jumps = None, None, None
        if engine is self.engine:  # the wide initial search keeps the paper's plain sampling (and no prior)
            # The finger prior pulls toward x_t's angles, per seeing depth view (one upload per
            # frame while it is on).
            with_depth = maps[3]
            views = 0.0 if with_depth is None else float(weights[with_depth].sum())
            engine.objective.set_prior(np.asarray(centre)[7:], self.settings.finger_prior * views if prior else 0.0)
            base = centre if spread_centre is None else spread_centre
            split, sigma_alt, jumps = self._search_additions(engine.swarm.P, base, sigma, frame, salt)
        res = engine.run(centre, sigma, _frame_seed(self.settings.seed, frame, salt), generations, spread_centre,
                         sigma_alt, split, jumps)
        x, score = res.x, res.score
        if engine is self.engine and self.settings.hold_tolerance >= 0:
            x, score = engine.hold_fingers(x, score, centre, self.settings.hold_tolerance)
        t2 = time.perf_counter()
        timings["roi"] = timings.get("roi", 0.0) + (t1 - t0)
        timings["optimize"] = timings.get("optimize", 0.0) + (t2 - t1)
        self._last_tiles = (engine, cameras, boxes, in_view)
        return normalize_pose(x), score, res.history, boxes, weights

    def _search_additions(self, num_particles, base, sigma, frame, salt):
        """The local half (split index, its sigma) and the curl jumps (rows, poses) of one run."""
        s = self.settings
        split, sigma_alt = num_particles, None
        if s.refine_share > 0:
            split = num_particles - int(round(s.refine_share * num_particles))
            sigma = np.asarray(sigma)
            sigma_alt = np.r_[s.refine_global_scale * sigma[:7], s.refine_finger_scale * sigma[7:]]
        jumps = None
        jumps_wanted = default_jumps(num_particles) if s.jump_particles is None else s.jump_particles
        k = min(jumps_wanted, split - 2)  # the last particles of the wide part
        if k > 0:
            rng = np.random.default_rng(_frame_seed(s.seed, frame, salt + 7))
            values = np.repeat(np.asarray(base, np.float64)[None], k, axis=0)
            for j in range(k):
                fs = P.finger_slice(P.FINGERS[(frame * k + j) % len(P.FINGERS)])
                flex = np.arange(fs.start, fs.stop)[[0, 2, 3]]  # base, middle, distal flexion; abduction kept
                values[j, flex] = rng.uniform() * P.UPPER[flex]
            jumps = (np.arange(split - k, split), values)
        return (split if sigma_alt is not None else None), sigma_alt, jumps

    def _initialize(self, observations, edges, depth, with_depth, frame, timings, salt: int = 100):
        """Find the hand: the skin blobs' centre (triangulated across views, or back-projected at
        the blob's measured depth in a single depth view), then a wide PSO over orientation and
        fingers."""
        t0 = time.perf_counter()
        s = self.settings
        outline = self.model.outline_area_mm2()
        cams, cents, boxes, bands, located, blob_masks = [], [], [], [], [], {}
        for v, (cam, o) in enumerate(zip(self.ideal, observations)):
            by_depth = self._by_depth and o.depth is not None
            blob = largest_blob(nearest_blob(o.depth, s.depth.init_band_mm, s.min_blob_pixels) if by_depth else o.skin)
            band = None if o.depth is None else (0.0, np.inf)  # narrowed below when the blob has depth
            z = None if blob is None or o.depth is None else depth_of_blob(o.depth, blob[2])
            share = None if z is None else area_at_depth_mm2(blob[0], z, cam) / outline
            if (blob is None or blob[0] < s.min_blob_pixels or share is not None and (
                    share < s.init_min_hand or share < s.init_edge_hand and touches_border(blob[2]))):
                # nothing, a sliver, or less than a hand cut by the image's border (a hand coming
                # into view, say) at its depth: wait for more of it
                boxes.append(None)
                bands.append(band)
                continue
            cams.append(cam)
            blob_masks[v] = blob[2]
            cents.append(blob[1])
            boxes.append(box_from_mask(blob[2], margin=s.roi_margin))
            if z is not None:
                band = (z - s.depth.init_band_mm, z + s.depth.init_band_mm)
                ray = np.linalg.solve(cam.K, [blob[1][0], blob[1][1], 1.0])
                located.append((cam.R.T @ (ray * z - cam.t), v))
            bands.append(band)
        if not cams:
            return None
        centres, turns = None, None
        if len(cams) >= 2:
            position = triangulate(cams, cents)
        elif located:  # one view with depth: the blob's centre at its median measured depth
            position, dv = located[0]  # the depth view's index
            cam, z_map, mask = self.ideal[dv], observations[dv].depth, blob_masks[dv]
            # ... and half a hand length inside each end of the blob's surface: with the forearm
            # in the blob the hand lies at one end, so the restarts start at the centre and at
            # each end in turn, each with the depth band around its own start (an arm that points
            # at the camera puts the blob's median depth on the arm; docs/design.md section 4).
            kp = self.model.keypoints(P.rest_pose())
            inward = 0.5 * float(np.linalg.norm(kp[12] - kp[0]))  # wrist to middle fingertip
            z = z_map[mask & (z_map > 0)]
            reach = (float(np.percentile(z, 1)), float(np.percentile(z, 99)))  # not a few flying pixels
            surface = blob_points(cam, z_map, mask, reach)
            ends = blob_ends(surface, inward)
            centres = [position] + [e for e, _ in ends]
            if s.init_end_quat_sigma > 0:
                turns = [None] + [end_orientation(surface, e, out, 2.0 * inward) for e, out in ends]
        else:  # one view: depth from the blob's size against a typical hand extent
            cam, (u, v) = cams[0], cents[0]
            size = [b for b in boxes if b is not None][0][2]
            z = cam.K[0, 0] * 200.0 * self.model.size / size
            ray = np.linalg.solve(cam.K, [u, v, 1.0])
            position = cam.R.T @ (ray * z - cam.t)
        shape = (self.engine.sampler.Hmax, self.engine.sampler.Wmax)
        maps = (self._skin_maps(observations, shape, bands), edges, depth, with_depth)
        # The restarts: (start index, orientation or None for the rest pose's, drawn widely)
        runs = [(0 if centres is None else r % len(centres), None) for r in range(s.init_restarts)]
        if turns is not None:  # and one more at each end, turned to lie along the blob there
            runs += [(c, q) for c, q in enumerate(turns) if q is not None]
        maps_at = {}  # one depth view: each start's maps, its band around the start's own depth
        for c in sorted({c for c, _ in runs if c > 0}):
            z_c = float((cam.R @ centres[c] + cam.t)[2])
            bands_c = list(bands)
            bands_c[dv] = (z_c - s.depth.init_band_mm, z_c + s.depth.init_band_mm)
            maps_at[c] = (self._skin_maps(observations, shape, bands_c), edges, depth, with_depth)
        if self._wide is None:
            self._wide = _Engine(self.model, self.ideal, s.init_particles, s.tile, s, s.init_generations)
        sigma = np.r_[[s.init_position_sigma_mm] * 3, [1.0] * 4, [0.6] * 20]
        found = []
        for r, (c, turn) in enumerate(runs):
            centre = position if centres is None else centres[c]
            # Views that see no blob still constrain the search (absence of skin), via the guess's box.
            guess = P.rest_pose(centre)
            guess[7:] = np.clip([0.3, 0.0, 0.3, 0.2] * 5, P.LOWER[7:], P.UPPER[7:])  # a relaxed hand
            run_sigma = sigma
            if turn is not None:
                guess[3:7] = turn
                run_sigma = sigma.copy()
                run_sigma[3:7] = s.init_end_quat_sigma
            pts = self.model.surface_points(guess)
            run_boxes = [b if b is not None else wide for b, wide in zip(boxes, roi_boxes(self.ideal, pts, 0.5))]
            # A search window around the start: without it the swarm can escape to poses that
            # render nothing (E = 1 per view), which beat any misaligned hand's chamfer term.
            lo, hi = P.LOWER.copy(), P.UPPER.copy()
            lo[:3], hi[:3] = centre - 2.5 * s.init_position_sigma_mm, centre + 2.5 * s.init_position_sigma_mm
            self._wide.swarm.set_bounds(lo, hi)
            pose, score, _, _, _ = self._optimize(self._wide, guess, maps_at.get(c, maps), frame, timings,
                                                  s.init_generations, run_sigma, boxes=run_boxes, salt=salt + r)
            found.append((score, r, pose))
        timings["initialize"] = timings.get("initialize", 0.0) + time.perf_counter() - t0
        return [pose for _, _, pose in sorted(found, key=lambda f: (f[0], f[1]))]

    def _estimate(self, frame, pose, score, history, timings, status, boxes, t_start, parts=None) -> Estimate:
        t0 = time.perf_counter()
        if pose is None:
            pose = P.rest_pose()
        # One FK for the keypoints and for the next multiframe's ROI, which spans this pose and
        # its prediction (used there when the next step tracks on from here).
        pair = np.stack([pose, self._predict() if self.pose is not None else pose])
        joints = self.model.joint_transforms(pair)
        self._roi_joints = (pair, joints)
        kp = self.model.keypoints(pose, joints[0])
        ref = self.model.reference_points(pose, kp)
        self._keypoints = kp if score is not None else None
        timings["finish"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - t_start
        return Estimate(frame, pose, None if score is None else float(score), kp, ref, np.asarray(history), timings, status,
                        boxes, parts)

    def tile_buffers(self):
        """(ViewBuffers, ObservationBuffers) on the device of the last step's final optimization
        (its tile cameras and observation tiles; overwritten by the next step), or None when
        the last step scored nothing."""
        if self._last_tiles is None:
            return None
        engine = self._last_tiles[0]
        return engine.renderer.views, engine.objective.obs

    def part_pixels(self, pose) -> np.ndarray:
        """(V, 6) the pixels of ``pose`` (27,) rendered on the last step's tiles per view and hand
        part (palm, thumb, index, middle, ring, little: the part whose primitive is nearest at the
        pixel), one more evaluation (as :meth:`score_poses`; the last estimate is unchanged)."""
        self.score_poses(np.asarray(pose, np.float64)[None])
        return self._last_tiles[0].objective.result.part_sums.to_numpy()[0, :, :, S_RS]

    def score_poses(self, poses) -> np.ndarray:
        """E (k,) of ``poses`` (k, 27), k <= particles, on the tiles the last step's final
        optimization compared against (to ask whether the objective prefers the truth to the
        estimate, say). It writes them over the swarm's first particles, which the next step
        draws again; the last estimate is unchanged."""
        if self._last_tiles is None:
            raise RuntimeError("score_poses needs a step that scored something first")
        poses = np.atleast_2d(P.check_poses(poses, "poses"))
        engine = self._last_tiles[0]
        if poses.shape[1] != P.NUM_PARAMS or len(poses) > engine.swarm.P:
            raise ValueError(f"poses must be (k, {P.NUM_PARAMS}) with k <= {engine.swarm.P}, got {poses.shape}")
        return engine.score_poses(poses)

    def observation_tiles(self) -> Tiles | None:
        """The observation tiles the last step's final optimization compared against, read back
        from the device (for logging and inspection; None when the last step scored nothing)."""
        if self._last_tiles is None:
            return None
        engine, cameras, boxes, in_view = self._last_tiles
        obj = engine.objective
        return Tiles(*obj.observation_tiles(), cameras, boxes, in_view)

    def observed_depth_tiles(self) -> np.ndarray | None:
        """The observed depth tiles of the last step's final optimization, (V, S, S) mm of z along
        each tile camera's axis (0 = no measurement; all 0 in a view without depth), or None when
        the last step scored nothing or no view has depth."""
        if self._last_tiles is None:
            return None
        obj = self._last_tiles[0].objective
        if not (obj.view_kinds() == 1).any():
            return None
        return obj.observed_depth_tiles()
