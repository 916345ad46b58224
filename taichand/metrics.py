"""3D errors in mm (paper Sec. 3.1): mean distance of the five fingertips and the palm centre."""
from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np


class ErrorSummary(NamedTuple):
    mean_mm: float  # the paper's metric, over all frames
    per_frame_mm: np.ndarray  # (F,)
    per_point_mm: np.ndarray  # (F, N) distance of each point
    share_under_10mm: float
    share_under_20mm: float


def point_errors(estimate, truth) -> np.ndarray:
    """(..., N, 3) estimated and true points (mm) -> (..., N) Euclidean distances."""
    a, b = np.asarray(estimate, np.float64), np.asarray(truth, np.float64)
    if a.shape != b.shape or a.shape[-1] != 3:
        raise ValueError(f"estimate and truth must have the same (..., N, 3) shape, got {a.shape} and {b.shape}")
    return np.linalg.norm(a - b, axis=-1)


def summarize(estimate, truth) -> ErrorSummary:
    """Errors of (F, N, 3) point sets: with the 6 reference points this is the paper's metric."""
    d = point_errors(estimate, truth)
    d = d.reshape(-1, d.shape[-1])
    per_frame = d.mean(axis=1)
    return ErrorSummary(float(per_frame.mean()), per_frame, d, float((per_frame < 10).mean()), float((per_frame < 20).mean()))


#: MediaPipe indices of the five fingertips.
FINGERTIPS = [4, 8, 12, 16, 20]


#: Short names of the reference points (HandModel.reference_points' order), for summaries.
POINT_NAMES = ("thumb", "index", "middle", "ring", "little", "palm")


@functools.lru_cache(maxsize=2)
def average_hand(side: str):
    """The average hand's model of ``side``: what pose-only ground truth is a pose of."""
    from .hand import HandModel

    return HandModel(side=side)


def frame_point_errors(model, estimate, truth: dict | None, n: int):
    """(true keypoints (21, 3) or None, per-point errors (N,) mm or None, the points' short names)
    of multiframe ``n`` against a source's ground truth (``poses`` (F, 27), ``keypoints`` (F, 21,
    3), ``reference_points`` (F, 6, 3)): the paper's fingertips + palm centre from the true
    reference points where given (a hand of another shape than the average one), else from the
    true poses through the average hand of ``model``'s side (the dataset format: poses alone are
    the average hand's; ``model`` itself may be calibrated to another shape); from keypoints
    alone only the fingertips (the palm centre is not among them)."""
    if truth is None:
        return None, None, None
    if "reference_points" in truth:
        kp = truth["keypoints"][n] if "keypoints" in truth else None
        return kp, point_errors(estimate.reference_points, truth["reference_points"][n]), POINT_NAMES
    if "poses" in truth:
        pose = truth["poses"][n]
        hand = average_hand(model.side)
        return hand.keypoints(pose), point_errors(estimate.reference_points, hand.reference_points(pose)), POINT_NAMES
    kp = truth["keypoints"][n]
    return kp, point_errors(estimate.keypoints[FINGERTIPS], kp[FINGERTIPS]), POINT_NAMES[:5]


def points_label(names) -> str:
    """What an error over these points is called: the paper's six, or the fingertips alone."""
    return "fingertips + palm centre" if "palm" in names else "fingertips"


def unseen_fingers_note(unseen, tip_errors=None, min_share: float = 0.05) -> str | None:
    """A run's closing line on the fingers no camera saw, or None. ``unseen`` (F, 5) bool, per
    scored multiframe whether each finger (thumb .. little) showed no tile pixel
    (``Estimate.part_pixels`` of it is 0); ``tip_errors`` (F, 5) mm, the fingertips' errors on
    the same frames, or None. Lists the fingers unseen on at least ``min_share`` of the frames,
    with their tip's mean error there and elsewhere where errors are given."""
    unseen = np.asarray(unseen, bool).reshape(-1, len(POINT_NAMES) - 1)
    F = len(unseen)
    errors = None if tip_errors is None else np.asarray(tip_errors, np.float64).reshape(F, -1)
    items = []
    for f, name in enumerate(POINT_NAMES[:5]):
        hidden = unseen[:, f]
        count = int(hidden.sum())
        if count == 0 or count < min_share * F:
            continue
        item = f"{name} on {count}"
        if errors is not None:
            item += f" (tip {errors[hidden, f].mean():.1f} mm off there"
            item += f", {errors[~hidden, f].mean():.1f} elsewhere)" if (~hidden).any() else ")"
        items.append(item)
    if not items:
        return None
    return f"fingers no camera saw (their angles carried over): {', '.join(items)} of {F} scored multiframes"
