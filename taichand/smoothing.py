"""Reported poses smoothed over time: local polynomial fits over the tracked poses, read a few frames late.

Each multiframe's estimate is the best of one PSO run, so it jitters from frame to frame by far
more than a hand moves: on the synthetic sequence the fingertips' second difference averages
2.6-3.9 mm per frame^2 in the tracker's output against 0.3 in the truth (docs/results.md, "Smoothed
output"). Each reported pose is the value at its frame of a Gaussian-weighted least-squares
parabola through its neighbours' poses, for the 20 joint angles as for the hand's position and
rotation (a plain weighted mean rounds off a hand sweeping 100 mm to and fro in 30 frames by
3 mm; a straight line for the angles, or a wider window, is better on the slow synthetic
motion and worse than no smoothing where the hand moves six or ten times as fast). A window
centred on the frame (not only the frames before it, which lags behind a moving hand) lowers
the error as well as the jitter. The cost is latency: a frame is reported once ``lag_frames``
more have been tracked.

Only what is reported is smoothed. The tracker searches each frame from its own raw estimate,
and the recording shows the raw estimate with the frame it was tracked on (the smoothed one
beside it: ``world/hand/smoothed``).

A window never crosses a (re)initialization (the pose jumps there on purpose) or a lost or
unscored multiframe (whose pose is the last one carried over); such multiframes are reported
as they were tracked. The quaternions are fitted component-wise with their signs aligned to the
frame's own, then normalized (the window's rotations differ by a few degrees); fitted joint
angles are clipped to their bounds.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .pose import NUM_PARAMS, clip_to_bounds
from .tracker import INITIALIZED, LOST, REINITIALIZED, Estimate


@dataclass(frozen=True)
class SmoothingSettings:
    """sigma_frames: the Gaussian weights' standard deviation in multiframes (0 = off: every
    estimate is reported as tracked, at once). lag_frames: how many later multiframes the window
    reads, so how many frames late each estimate is reported; the window reaches ceil(3 sigma)
    frames back. angle_degree / global_degree: the polynomial's degree for the joint angles and
    for the position and rotation (0 = a weighted mean). Defaults measured on ten synthetic
    sequences (docs/results.md, "Smoothed output")."""

    sigma_frames: float = 1.0
    lag_frames: int = 3
    angle_degree: int = 2
    global_degree: int = 2

    def __post_init__(self):
        if not (isinstance(self.sigma_frames, (int, float)) and math.isfinite(self.sigma_frames)
                and self.sigma_frames >= 0):
            raise ValueError(f"smoothing sigma_frames must be a number >= 0, got {self.sigma_frames!r}")
        if isinstance(self.lag_frames, bool) or not isinstance(self.lag_frames, int) or self.lag_frames < 0:
            raise ValueError(f"smoothing lag_frames must be an integer >= 0, got {self.lag_frames!r}")
        for name in ("angle_degree", "global_degree"):
            d = getattr(self, name)
            if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 3:
                raise ValueError(f"smoothing {name} must be an integer in 0..3, got {d!r}")

    @property
    def on(self) -> bool:
        return self.sigma_frames > 0

    @property
    def behind(self) -> int:
        """Frames before a multiframe that its window reads."""
        return int(math.ceil(3 * self.sigma_frames))


def window_weights(offsets: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian weights of frames at ``offsets`` (frames, relative to the smoothed one)."""
    return np.exp(-0.5 * (np.asarray(offsets, np.float64) / sigma) ** 2)


def local_fit(values: np.ndarray, offsets: np.ndarray, weights: np.ndarray, degree: int) -> np.ndarray:
    """The value at offset 0 of the weighted least-squares polynomial of ``degree`` (lowered to
    what the window's frames determine) through ``values`` (n, k) at ``offsets`` (n,). (k,)."""
    t = np.asarray(offsets, np.float64)
    d = min(degree, len(np.unique(t)) - 1)
    A = np.vander(t, d + 1, increasing=True)
    w = np.sqrt(np.asarray(weights, np.float64))[:, None]
    coef, *_ = np.linalg.lstsq(A * w, np.asarray(values, np.float64) * w, rcond=None)
    return coef[0]


def smooth_pose(poses: np.ndarray, offsets: np.ndarray, centre: int, settings: SmoothingSettings) -> np.ndarray:
    """The smoothed pose (27,) of ``poses[centre]`` from its window ``poses`` (n, 27) at frame
    ``offsets`` (n,) from it: :func:`local_fit` of the position and the quaternion (signs aligned
    to the centre's, then normalized) and of the joint angles (clipped to their bounds)."""
    x = np.array(poses, np.float64)
    q = x[:, 3:7]
    x[:, 3:7] = q * np.where(q @ q[centre] < 0.0, -1.0, 1.0)[:, None]
    w = window_weights(offsets, settings.sigma_frames)
    out = np.empty(NUM_PARAMS)
    out[:7] = local_fit(x[:, :7], offsets, w, settings.global_degree)
    out[3:7] /= np.linalg.norm(out[3:7])
    out[7:] = local_fit(x[:, 7:], offsets, w, settings.angle_degree)
    return clip_to_bounds(out)


def breaks_window(est: Estimate) -> bool:
    """Whether a multiframe is reported as tracked and ends the window before it."""
    return est.status == LOST or est.score is None


class PoseSmoother:
    """Feed tracked estimates in order with :meth:`push`; it returns those now final (each
    ``lag_frames`` behind, keypoints and reference points recomputed from the smoothed pose by
    ``model``'s kinematics). :meth:`flush` returns the rest at the end of a run. With smoothing
    off every estimate comes back at once, unchanged.

    ``model``: the :class:`~taichand.hand.HandModel` the tracker uses (:meth:`set_model` after
    it changes: the estimates still to come out are recomputed with the new one). Each pushed
    estimate's time is its source frame number (``time``; by default ``est.frame``, the tracker's
    count), so that frames a real-time run dropped count in the window's offsets."""

    def __init__(self, model, settings: SmoothingSettings = SmoothingSettings()):
        self.model = model
        self.settings = settings
        self._segment = 0
        self._entries = deque()  # (estimate, segment, index, time) of the window's reach, oldest first
        self._pending = deque()  # indices into the stream of the estimates not yet reported
        self._count = 0  # estimates pushed

    def set_model(self, model) -> None:
        self.model = model

    def push(self, est: Estimate, time: int | None = None) -> list[Estimate]:
        if not self.settings.on:
            return [est]
        if breaks_window(est):  # reported as tracked; nothing after it shares a window with what came before
            seg = -1
            self._segment += 1
        else:
            if est.status in (INITIALIZED, REINITIALIZED):
                self._segment += 1
            seg = self._segment
        self._entries.append((est, seg, self._count, est.frame if time is None else int(time)))
        self._pending.append(self._count)
        self._count += 1
        out = []
        while self._pending and self._pending[0] + self.settings.lag_frames < self._count:
            out.append(self._report(self._pending.popleft()))
        self._forget()
        return out

    def flush(self) -> list[Estimate]:
        out = [self._report(i) for i in list(self._pending)]
        self._pending.clear()
        self._entries.clear()
        return out

    def _forget(self) -> None:
        oldest = self._pending[0] if self._pending else self._count
        while self._entries and self._entries[0][2] < oldest - self.settings.behind:
            self._entries.popleft()

    def _report(self, i: int) -> Estimate:
        est, seg, _, t0 = next(entry for entry in self._entries if entry[2] == i)
        if seg < 0:
            return est
        s = self.settings
        near = [(k, e, t - t0) for e, sk, k, t in self._entries if sk == seg and -s.behind <= t - t0 <= s.lag_frames]
        if len(near) == 1:
            return est
        poses = np.stack([e.pose for _, e, _ in near])
        offsets = np.array([dt for _, _, dt in near], np.float64)
        centre = [k for k, _, _ in near].index(i)
        pose = smooth_pose(poses, offsets, centre, s).astype(np.asarray(est.pose).dtype)
        kp = self.model.keypoints(pose)
        return est._replace(pose=pose, keypoints=kp, reference_points=self.model.reference_points(pose, kp),
                            smoothed=True)
