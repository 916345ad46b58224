"""The 27-parameter pose vector.

Layout (docs/design.md): ``[tx, ty, tz, qw, qx, qy, qz]`` (mm; unit quaternion mapping hand to world,
``p_world = t + R(q) p_hand``) then for thumb, index, middle, ring, little:
``[base flexion, base abduction, middle flexion, distal flexion]`` in radians.

Finger bounds are the original brief's (docs/design.md, section 2). Thumb bounds are approximate active ranges of motion of the CMC
(flexion/extension, abduction), MCP and IP joints as summarized in the hand-model literature
(Albrecht, Haber & Seidel 2003, the paper's [15], and the clinical range-of-motion tables it cites),
rounded to 0.05 rad.
"""
from __future__ import annotations

import numpy as np

FINGERS = ("thumb", "index", "middle", "ring", "little")
#: The hand's parts: the palm, then the fingers (HandModel.primitive_part's 0..5, calibration's groups).
PARTS = ("palm",) + FINGERS
JOINT_PARAMS = ("base_flexion", "base_abduction", "middle_flexion", "distal_flexion")

NAMES: tuple[str, ...] = ("tx", "ty", "tz", "qw", "qx", "qy", "qz") + tuple(
    f"{f}_{j}" for f in FINGERS for j in JOINT_PARAMS
)
NUM_PARAMS = len(NAMES)  # 27
assert NUM_PARAMS == 27

#: Translation bounds (mm): a working volume of +-2 m around the world origin.
TRANSLATION_LIMIT_MM = 2000.0

_THUMB_LOWER = (-0.35, -0.45, 0.0, -0.2)
_THUMB_UPPER = (0.9, 0.75, 1.0, 1.4)
_FINGER_LOWER = (-0.35, -0.35, 0.0, 0.0)
_FINGER_UPPER = (1.6, 0.35, 1.9, 1.4)

LOWER = np.array(
    [-TRANSLATION_LIMIT_MM] * 3 + [-1.0] * 4 + list(_THUMB_LOWER) + list(_FINGER_LOWER) * 4,
    dtype=np.float64,
)
UPPER = np.array(
    [TRANSLATION_LIMIT_MM] * 3 + [1.0] * 4 + list(_THUMB_UPPER) + list(_FINGER_UPPER) * 4,
    dtype=np.float64,
)
LOWER.setflags(write=False)
UPPER.setflags(write=False)

#: Default per-parameter standard deviations of the per-multiframe perturbation (docs/design.md, section 4).
DEFAULT_SIGMA = np.array([10.0] * 3 + [0.1] * 4 + [0.1] * 20, dtype=np.float64)
DEFAULT_SIGMA.setflags(write=False)


def index(name: str) -> int:
    """Position of a parameter by name (e.g. ``"index_base_abduction"``)."""
    try:
        return NAMES.index(name)
    except ValueError:
        raise KeyError(f"no pose parameter named {name!r}") from None


def finger_slice(finger: str) -> slice:
    i = FINGERS.index(finger)
    return slice(7 + 4 * i, 11 + 4 * i)


def rest_pose(translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """A flat open hand: identity orientation, all joint angles zero, at ``translation`` (mm)."""
    x = np.zeros(NUM_PARAMS)
    x[:3] = check_finite(np.asarray(translation, dtype=np.float64).reshape(3), "translation")
    x[3] = 1.0
    return x


def is_whole(value, minimum: int | None = 0) -> bool:
    """Whether ``value`` is a whole number (a Python or numpy integer, not a bool) >= ``minimum``
    (None: any)."""
    return (not isinstance(value, bool) and isinstance(value, (int, np.integer))
            and (minimum is None or value >= minimum))


def check_finite(a: np.ndarray, what: str) -> np.ndarray:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains NaN or infinite values")
    return a


def check_poses(poses, what: str = "poses") -> np.ndarray:
    """Validate a (..., 27) array of poses; returns float64 with normalized quaternions.

    Raises ValueError naming the problem: wrong last dimension, NaN/inf, a zero quaternion.
    """
    a = np.asarray(poses, dtype=np.float64)
    if a.ndim == 0 or a.shape[-1] != NUM_PARAMS:
        raise ValueError(f"{what} must have shape (..., {NUM_PARAMS}), got {a.shape}")
    check_finite(a, what)
    q = a[..., 3:7]
    n = quat_norm(q)
    if np.any(n < 1e-9):
        raise ValueError(f"{what}: quaternion (qw, qx, qy, qz) is zero; it cannot encode a rotation")
    out = a.copy()
    out[..., 3:7] = q / n
    return out


def quat_norm(q: np.ndarray) -> np.ndarray:
    """(..., 4) -> (..., 1) Euclidean norms; np.linalg.norm's result without its Python-level
    dispatch, which costs more than the sum on the tracker's per-frame path."""
    return np.sqrt(np.add.reduce(q * q, axis=-1, keepdims=True))


def clip_to_bounds(poses: np.ndarray) -> np.ndarray:
    return np.clip(poses, LOWER, UPPER)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalized here, to (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    q = q / quat_norm(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix to a (w, x, y, z) quaternion with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def quat_from_axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])
