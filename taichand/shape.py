"""The hand's dimensions as data: :class:`HandShape`, its bounds, its vector form and ``hand.json``.

A shape is a frozen value: bone lengths, finger base positions and rotations, the palm's size and
a radius factor per finger, all in the hand frame of :mod:`taichand.hand` (mm, rad) before the
global ``scale``. :class:`taichand.hand.HandModel` builds the primitive tables from it on the host;
:func:`taichand.fk.shape_tables_kernel` builds the same tables on the device from the vector form
(:meth:`HandShape.to_vector`), one shape per particle, which is how calibration
(:mod:`taichand.calibrate`) searches over shapes without leaving the device. Changing a shape is
an upload of data, never a kernel compile.

Bounds. ``VALID`` are the values any shape must respect (checked on construction and when a
``hand.json`` is read): wide ranges around the average adult hand of :mod:`taichand.hand`, about
+-50 % on lengths and sizes, +-25 mm on base positions and +-0.6 rad on base rotations; they
admit any adult hand (adult hand length, wrist crease to middle fingertip, spans roughly 160 to
215 mm between small women and large men in the large anthropometric surveys, e.g. ANSUR II; the
default is 190 mm) and reject what is not a hand (negative or zero lengths, a finger base outside
the palm). ``RANDOM`` are the ranges :meth:`HandShape.random` draws test hands from (the
issue's protocol: lengths +-15 %, finger bases +-8 mm, thumb base +-10 mm and +-15 deg), and
:func:`search_bounds` the box calibration searches, a little wider so the truth lies inside it.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .pose import FINGERS, PARTS


#: Average adult right hand, mm (thumb: metacarpal, proximal, distal; the others: proximal,
#: middle, distal phalanx). See :mod:`taichand.hand` for the frame and the source.
DEFAULT_LENGTHS = ((44.0, 31.0, 27.0), (41.0, 24.0, 20.0), (45.0, 28.0, 21.0), (42.0, 27.0, 20.0), (33.0, 19.0, 18.0))
#: Base joint (thumb CMC, finger MCP) positions in the hand frame, mm.
DEFAULT_BASES = ((-24.0, -28.0, -6.0), (-27.0, 46.0, 0.0), (-8.0, 49.0, 0.0), (11.0, 46.0, 0.0), (28.0, 39.0, 0.0))
#: Fixed Rz, Ry, Rx angles of each base joint's frame, rad.
DEFAULT_ROTATIONS = ((0.62, -0.8, 0.0), (0.10, 0.0, 0.0), (0.0, 0.0, 0.0), (-0.08, 0.0, 0.0), (-0.18, 0.0, 0.0))
#: Radii (mm) at the base, middle and distal joints and at the tip, before radius_scale.
DEFAULT_RADII = ((11.5, 10.5, 9.5, 8.5), (9.5, 8.6, 7.8, 7.0), (10.0, 9.0, 8.2, 7.2), (9.5, 8.6, 7.8, 7.0),
                 (8.5, 7.6, 7.0, 6.2))
#: Palm width (x), length (y, knuckle line to wrist line of the elliptic cylinder) and thickness (z), mm.
DEFAULT_PALM = (84.0, 72.0, 30.0)
#: The palm's ellipsoid caps and the wrist keypoint, as fractions of the palm length.
PALM_CAP_FRACTION = 12.0 / 72.0
WRIST_BELOW_PALM_FRACTION = 16.0 / 72.0

# ----------------------------------------------------------------------------- vector layout
#: Index of the global scale in the shape vector; then 5 x 3 lengths, 5 x 3 bases, 5 x 3 base
#: rotations, the palm's width, length, thickness and 5 radius factors.
SH_SCALE = 0
SH_LENGTHS = 1
SH_BASES = 16
SH_ROTATIONS = 31
SH_PALM = 46
SH_RADIUS = 49
NUM_SHAPE = 54


def _t(a):
    a = np.asarray(a, dtype=np.float64)
    return tuple(tuple(float(v) for v in row) for row in a) if a.ndim == 2 else tuple(float(v) for v in a)


@dataclass(frozen=True)
class HandShape:
    """A hand's dimensions (mm, rad; hand frame of :mod:`taichand.hand`, before ``scale``).

    scale: global size factor. lengths: (5, 3) bone lengths per finger (thumb..little).
    bases: (5, 3) base joint positions. base_rotations: (5, 3) fixed Rz, Ry, Rx of each base
    frame. palm: width, length, thickness. radius_scale: (5,) factor on each finger's radii.
    """

    scale: float = 1.0
    lengths: tuple = DEFAULT_LENGTHS
    bases: tuple = DEFAULT_BASES
    base_rotations: tuple = DEFAULT_ROTATIONS
    palm: tuple = DEFAULT_PALM
    radius_scale: tuple = (1.0, 1.0, 1.0, 1.0, 1.0)

    def __post_init__(self):
        for name, shape in (("lengths", (5, 3)), ("bases", (5, 3)), ("base_rotations", (5, 3)), ("palm", (3,)),
                            ("radius_scale", (5,))):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            if a.shape != shape:
                raise ValueError(f"HandShape.{name} must have shape {shape}, got {a.shape}")
            object.__setattr__(self, name, _t(a))
        object.__setattr__(self, "scale", float(self.scale))
        for path, value, lo, hi in _checks(self):
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"hand shape: {path} = {value!r} is outside the valid range [{lo:g}, {hi:g}]")

    # ------------------------------------------------------------------ vector form
    def to_vector(self) -> np.ndarray:
        """(NUM_SHAPE,) float64 in the layout of ``SH_*`` (what the device table builder reads)."""
        return np.concatenate([[self.scale], np.ravel(self.lengths), np.ravel(self.bases), np.ravel(self.base_rotations),
                               self.palm, self.radius_scale])

    @classmethod
    def from_vector(cls, x) -> "HandShape":
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (NUM_SHAPE,):
            raise ValueError(f"shape vector must have {NUM_SHAPE} numbers, got shape {x.shape}")
        return cls(x[SH_SCALE], x[SH_LENGTHS:SH_BASES].reshape(5, 3), x[SH_BASES:SH_ROTATIONS].reshape(5, 3),
                   x[SH_ROTATIONS:SH_PALM].reshape(5, 3), x[SH_PALM:SH_RADIUS], x[SH_RADIUS:NUM_SHAPE])

    def scaled(self, scale: float = 1.0, finger_lengths=(1.0,) * 5) -> "HandShape":
        """This shape with its scale times ``scale`` and finger f's lengths times ``finger_lengths[f]``."""
        fl = np.asarray(finger_lengths, dtype=np.float64)
        return replace(self, scale=self.scale * float(scale), lengths=np.asarray(self.lengths) * fl[:, None])

    # ------------------------------------------------------------------ measures
    def bone_lengths_mm(self) -> np.ndarray:
        """(5, 3) bone lengths in mm, scale applied."""
        return np.asarray(self.lengths) * self.scale

    def base_positions_mm(self) -> np.ndarray:
        """(5, 3) base joint positions in mm, scale applied."""
        return np.asarray(self.bases) * self.scale

    def hand_length_mm(self) -> float:
        """Wrist keypoint to the middle fingertip along the hand's long axis, flat hand, mm."""
        wrist = -self.palm[1] * (0.5 + WRIST_BELOW_PALM_FRACTION)
        return float((self.bases[2][1] + sum(self.lengths[2]) - wrist) * self.scale)

    # ------------------------------------------------------------------ random hands
    @classmethod
    def random(cls, rng: np.random.Generator, base: "HandShape | None" = None, lengths: float = 0.15,
               finger_base_mm: float = 8.0, thumb_base_mm: float = 10.0, thumb_rotation_deg: float = 15.0,
               palm: float = 0.08, radius: float = 0.10) -> "HandShape":
        """A hand drawn uniformly around ``base`` (default: the average hand): every bone length
        times U(1 +- lengths); finger bases + U(+-finger_base_mm) in x and y, half that in z;
        the thumb's base + U(+-thumb_base_mm) per axis and its base rotation +
        U(+-thumb_rotation_deg) per angle; palm sizes times U(1 +- palm); radius factors
        times U(1 +- radius). The random stream is the caller's (explicit seed)."""
        b = base or cls()
        L = np.asarray(b.lengths) * rng.uniform(1 - lengths, 1 + lengths, (5, 3))
        B = np.asarray(b.bases).copy()
        B[1:] += rng.uniform(-1, 1, (4, 3)) * np.array([1.0, 1.0, 0.5]) * finger_base_mm
        B[0] += rng.uniform(-1, 1, 3) * thumb_base_mm
        R = np.asarray(b.base_rotations).copy()
        R[0] += np.deg2rad(rng.uniform(-1, 1, 3) * thumb_rotation_deg)
        Pm = np.asarray(b.palm) * rng.uniform(1 - palm, 1 + palm, 3)
        rs = np.asarray(b.radius_scale) * rng.uniform(1 - radius, 1 + radius, 5)
        return cls(b.scale, L, B, R, Pm, rs)

    # ------------------------------------------------------------------ hand.json
    def to_json_dict(self) -> dict:
        return {
            "format": JSON_FORMAT,
            "units": "mm and rad, hand frame (docs/design.md), before scale",
            "scale": self.scale,
            "palm": dict(zip(("width", "length", "thickness"), self.palm)),
            "fingers": {f: {"lengths": list(self.lengths[i]), "base": list(self.bases[i]),
                            "base_rotation": list(self.base_rotations[i]), "radius_scale": self.radius_scale[i]}
                        for i, f in enumerate(FINGERS)},
        }

    def save(self, path) -> Path:
        """Write ``hand.json`` (atomically: a crash leaves the old file or none, never half of one)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".part")
        tmp.write_text(json.dumps(self.to_json_dict(), indent=2) + "\n")
        tmp.replace(path)
        return path

    @classmethod
    def from_json_dict(cls, d: dict, where: str = "hand shape") -> "HandShape":
        """Parse :meth:`to_json_dict`'s form; missing entries take the average hand's values, a
        wrong or out-of-range value raises ValueError naming the field."""
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected a JSON object")
        fmt = d.get("format", JSON_FORMAT)
        if fmt != JSON_FORMAT:
            raise ValueError(f"{where}: format {fmt!r} is not {JSON_FORMAT!r}")
        unknown = set(d) - {"format", "units", "scale", "palm", "fingers"}
        if unknown:
            raise ValueError(f"{where}: unknown field(s) {sorted(unknown)}")
        default = cls()

        def number(value, path):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{where}: {path} must be a number, got {value!r}")
            return float(value)

        def numbers(value, n, path):
            if not isinstance(value, (list, tuple)) or len(value) != n:
                raise ValueError(f"{where}: {path} must be a list of {n} numbers, got {value!r}")
            return [number(v, f"{path}[{i}]") for i, v in enumerate(value)]

        scale = number(d.get("scale", default.scale), "scale")
        palm_d = d.get("palm", {})
        if not isinstance(palm_d, dict) or set(palm_d) - {"width", "length", "thickness"}:
            raise ValueError(f"{where}: palm must be an object with width, length, thickness")
        palm = [number(palm_d.get(k, default.palm[i]), f"palm.{k}") for i, k in enumerate(("width", "length", "thickness"))]
        fingers = d.get("fingers", {})
        if not isinstance(fingers, dict) or set(fingers) - set(FINGERS):
            raise ValueError(f"{where}: fingers must be an object with entries among {list(FINGERS)}")
        L, B, R, rs = [list(map(list, a)) for a in (default.lengths, default.bases, default.base_rotations)] + [
            list(default.radius_scale)]
        for i, f in enumerate(FINGERS):
            e = fingers.get(f, {})
            if not isinstance(e, dict) or set(e) - {"lengths", "base", "base_rotation", "radius_scale"}:
                raise ValueError(f"{where}: fingers.{f} must be an object with lengths, base, base_rotation, radius_scale")
            if "lengths" in e:
                L[i] = numbers(e["lengths"], 3, f"fingers.{f}.lengths")
            if "base" in e:
                B[i] = numbers(e["base"], 3, f"fingers.{f}.base")
            if "base_rotation" in e:
                R[i] = numbers(e["base_rotation"], 3, f"fingers.{f}.base_rotation")
            if "radius_scale" in e:
                rs[i] = number(e["radius_scale"], f"fingers.{f}.radius_scale")
        try:
            return cls(scale, L, B, R, palm, rs)
        except ValueError as exc:
            raise ValueError(f"{where}: {str(exc).removeprefix('hand shape: ')}") from None

    @classmethod
    def load(cls, path) -> "HandShape":
        """Read a ``hand.json``; ValueError with the file and the field on bad content."""
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except OSError as exc:
            raise ValueError(f"{path}: cannot read ({exc.strerror or exc})") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
        return cls.from_json_dict(d, str(path))


JSON_FORMAT = "taichand.hand/1"

# ----------------------------------------------------------------------------- bounds
#: Valid ranges: (lo, hi) absolute for scale, lengths, palm and radius factors (mm / factor);
#: base positions and rotations as offsets from the average hand's (mm, rad).
VALID = dict(scale=(0.5, 2.0), lengths=(8.0, 80.0), base_offset_mm=25.0, rotation_offset=0.6,
             palm_width=(45.0, 130.0), palm_length=(40.0, 110.0), palm_thickness=(15.0, 50.0), radius_scale=(0.5, 2.0))


def _checks(s: HandShape):
    """(field path, value, lo, hi) of every number of a shape against ``VALID``."""
    out = [("scale", s.scale, *VALID["scale"])]
    for i, f in enumerate(FINGERS):
        for b in range(3):
            out.append((f"fingers.{f}.lengths[{b}]", s.lengths[i][b], *VALID["lengths"]))
        for a in range(3):
            d0 = DEFAULT_BASES[i][a]
            out.append((f"fingers.{f}.base[{a}]", s.bases[i][a], d0 - VALID["base_offset_mm"], d0 + VALID["base_offset_mm"]))
            r0 = DEFAULT_ROTATIONS[i][a]
            out.append((f"fingers.{f}.base_rotation[{a}]", s.base_rotations[i][a], r0 - VALID["rotation_offset"],
                        r0 + VALID["rotation_offset"]))
        out.append((f"fingers.{f}.radius_scale", s.radius_scale[i], *VALID["radius_scale"]))
    for k, name in enumerate(("width", "length", "thickness")):
        out.append((f"palm.{name}", s.palm[k], *VALID[f"palm_{name}"]))
    return out


#: Parameter groups of the shape vector (indices), for calibration's block search and reports.
def group_indices(name: str) -> np.ndarray:
    """Indices of a group: "palm" (width, length, thickness), a finger name (its 3 lengths, its
    base position, its radius factor, and for the thumb its base rotation), or "all"."""
    if name == "palm":
        return np.arange(SH_PALM, SH_PALM + 3)
    if name == "all":
        return np.concatenate([group_indices(g) for g in PARTS])
    if name not in FINGERS:
        raise ValueError(f"unknown shape group {name!r}: expected 'palm', 'all' or one of {FINGERS}")
    i = FINGERS.index(name)
    idx = [SH_LENGTHS + 3 * i + b for b in range(3)] + [SH_BASES + 3 * i + a for a in range(3)] + [SH_RADIUS + i]
    if name == "thumb":
        idx += [SH_ROTATIONS + a for a in range(3)]
    return np.array(idx)


def search_bounds(shape: HandShape, lengths: float = 0.25, finger_base_mm: float = 12.0, thumb_base_mm: float = 15.0,
                  thumb_rotation: float = 0.35, palm: float = 0.15, radius: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) (NUM_SHAPE,) of calibration's search around ``shape``: the groups of
    :func:`group_indices` free within these margins, the rest (scale, the fingers' base
    rotations) fixed; clipped to ``VALID``."""
    x = shape.to_vector()
    lo, hi = x.copy(), x.copy()
    Ls = slice(SH_LENGTHS, SH_BASES)
    lo[Ls], hi[Ls] = x[Ls] * (1 - lengths), x[Ls] * (1 + lengths)
    for i in range(5):
        m = np.array([1.0, 1.0, 0.5]) * finger_base_mm if i else np.full(3, thumb_base_mm)
        s = slice(SH_BASES + 3 * i, SH_BASES + 3 * i + 3)
        lo[s], hi[s] = x[s] - m, x[s] + m
    s = slice(SH_ROTATIONS, SH_ROTATIONS + 3)
    lo[s], hi[s] = x[s] - thumb_rotation, x[s] + thumb_rotation
    s = slice(SH_PALM, SH_RADIUS)
    lo[s], hi[s] = x[s] * (1 - palm), x[s] * (1 + palm)
    s = slice(SH_RADIUS, NUM_SHAPE)
    lo[s], hi[s] = x[s] * (1 - radius), x[s] * (1 + radius)
    vlo, vhi = valid_bounds()
    return np.clip(lo, vlo, vhi), np.clip(hi, vlo, vhi)


def valid_bounds() -> tuple[np.ndarray, np.ndarray]:
    """``VALID`` as (lower, upper) vectors of the shape layout."""
    lo, hi = np.empty(NUM_SHAPE), np.empty(NUM_SHAPE)
    lo[SH_SCALE], hi[SH_SCALE] = VALID["scale"]
    lo[SH_LENGTHS:SH_BASES], hi[SH_LENGTHS:SH_BASES] = VALID["lengths"]
    b = np.ravel(DEFAULT_BASES)
    lo[SH_BASES:SH_ROTATIONS], hi[SH_BASES:SH_ROTATIONS] = b - VALID["base_offset_mm"], b + VALID["base_offset_mm"]
    r = np.ravel(DEFAULT_ROTATIONS)
    lo[SH_ROTATIONS:SH_PALM], hi[SH_ROTATIONS:SH_PALM] = r - VALID["rotation_offset"], r + VALID["rotation_offset"]
    for k, name in enumerate(("width", "length", "thickness")):
        lo[SH_PALM + k], hi[SH_PALM + k] = VALID[f"palm_{name}"]
    lo[SH_RADIUS:], hi[SH_RADIUS:] = VALID["radius_scale"]
    return lo, hi
