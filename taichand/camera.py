"""Pinhole cameras in OpenCV conventions: x right, y down, z forward, millimetres.

``R, t`` map world to camera: ``p_camera = R p_world + t``. Pixel centres sit at integer
coordinates, as in ``cv2.projectPoints``. Distortion is OpenCV's (k1, k2, p1, p2[, k3]); zoomed
tile cameras are ideal pinholes, so observation maps are undistorted before they are cropped.
"""
from __future__ import annotations

import json
import os
import reprlib
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np

from .pose import check_finite


#: How far R R^T may be from I for R to be taken as a rotation (and re-orthonormalized): an R
#: printed with 4 decimals is off by up to about 3e-4; 1.01 R is off by 0.02.
ROTATION_TOLERANCE = 1e-3


def _numbers(value) -> np.ndarray | None:
    """``value`` as a float array if it is a number or a rectangular nest of lists of numbers, else None."""
    try:
        a = np.asarray(value)
    except ValueError:  # ragged lists
        return None
    # Not np.asarray(value, float): that reads "1.5" and True as numbers and raises numpy's own
    # messages (no field named) for dicts and None.
    return a.astype(np.float64) if a.dtype.kind in "iuf" else None


def _as_array(value, shape, what: str) -> np.ndarray:
    a = _numbers(value)
    if a is None:
        raise ValueError(f"{what} must be numeric with shape {shape}, got {reprlib.repr(value)}")
    if a.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {a.shape}")
    return check_finite(a, what)


@dataclass
class Camera:
    """One calibrated camera.

    Attributes:
        name: camera name (also its folder in a dataset).
        width, height: image size in pixels.
        K: (3, 3) intrinsics. dist: (5,) distortion (k1, k2, p1, p2, k3).
        R: (3, 3) rotation world -> camera. t: (3,) translation world -> camera, mm.
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"camera name must be a non-empty string, got {self.name!r}")
        for what in ("width", "height"):
            v = getattr(self, what)
            if (isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating))
                    or not float(v).is_integer() or int(v) <= 0):
                raise ValueError(f"camera {self.name!r}: {what} must be a positive integer, got {reprlib.repr(v)}")
            setattr(self, what, int(v))
        self.K = _as_array(self.K, (3, 3), f"camera {self.name!r}: K")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or np.any(self.K[2] != [0, 0, 1]) or self.K[1, 0] != 0 or self.K[0, 1] != 0:
            raise ValueError(f"camera {self.name!r}: K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0")
        self.R = _as_array(self.R, (3, 3), f"camera {self.name!r}: R")
        off = np.abs(self.R @ self.R.T - np.eye(3)).max()
        if off > ROTATION_TOLERANCE or np.linalg.det(self.R) < 0:
            raise ValueError(f"camera {self.name!r}: R is not a rotation matrix (R R^T != I or det(R) < 0)")
        if off > 1e-9:  # the nearest rotation; one already exact to rounding is kept bit for bit (save/load is lossless)
            U, _, Vt = np.linalg.svd(self.R)
            self.R = U @ Vt  # det +1: det(R) > 0 and R is near orthonormal
        self.t = _as_array(self.t, (3,), f"camera {self.name!r}: t")
        d = _numbers(self.dist)
        if d is None:
            raise ValueError(f"camera {self.name!r}: dist must be 4 or 5 numbers (k1,k2,p1,p2[,k3]), "
                             f"got {reprlib.repr(self.dist)}")
        d = d.ravel()
        if d.size not in (4, 5):
            raise ValueError(f"camera {self.name!r}: dist must have 4 or 5 coefficients (k1,k2,p1,p2[,k3]), got {d.size}")
        self.dist = check_finite(np.pad(d, (0, 5 - d.size)), f"camera {self.name!r}: dist")

    # ------------------------------------------------------------------ geometry
    @property
    def size(self) -> tuple[int, int]:
        return (self.width, self.height)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    @property
    def camera_from_world(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = self.R, self.t
        return M

    @property
    def world_from_camera(self) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3], M[:3, 3] = self.R.T, -self.R.T @ self.t
        return M

    @property
    def centre(self) -> np.ndarray:
        """Camera centre in world coordinates (mm)."""
        return -self.R.T @ self.t

    def points_in_camera(self, points_in_world) -> np.ndarray:
        p = np.asarray(points_in_world, dtype=np.float64)
        if p.shape[-1:] != (3,):
            raise ValueError(f"points must have shape (..., 3), got {p.shape}")
        return p @ self.R.T + self.t

    def project(self, points_in_world) -> np.ndarray:
        """(..., 3) world points (mm) -> (..., 2) pixels, with distortion, as ``cv2.projectPoints``.

        Points at or behind the camera plane project to NaN."""
        pc = self.points_in_camera(points_in_world)
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = pc[..., 0] / z, pc[..., 1] / z
        x = np.where(z > 0, x, np.nan)
        y = np.where(z > 0, y, np.nan)
        k1, k2, p1, p2, k3 = self.dist
        if self.has_distortion:
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = xd, yd
        K = self.K
        u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
        v = K[1, 1] * y + K[1, 2]
        return np.stack([u, v], axis=-1)

    def zoom(self, box: Sequence[float], tile: int) -> "Camera":
        """The ideal-pinhole camera whose ``tile x tile`` image is ``box`` of this one resampled.

        ``box = (x0, y0, size)``: a square of ``size`` pixels whose top-left pixel edge is at
        (x0, y0). A point at pixel u here lands at ``(u + 0.5 - x0) * tile / size - 0.5`` there.
        """
        x0, y0, size = (float(b) for b in box)
        if not np.isfinite([x0, y0, size]).all() or size <= 0:
            raise ValueError(f"zoom box must be finite with positive size, got {box!r}")
        if int(tile) <= 0:
            raise ValueError(f"tile must be a positive integer, got {tile!r}")
        s = tile / size
        A = self.zoom_affine(box, tile)
        K = self.K.copy()
        K[0, 0] *= s
        K[1, 1] *= s
        K[0, 1] *= s
        K[0, 2] = A[0, 0] * self.K[0, 2] + A[0, 2]
        K[1, 2] = A[1, 1] * self.K[1, 2] + A[1, 2]
        # Valid by construction (R, t checked when this camera was made, K keeps its form), and made
        # per view per multiframe: skip the constructor's checks (a rotation test, allclose, det).
        zoomed = object.__new__(Camera)
        zoomed.name, zoomed.width, zoomed.height = f"{self.name}_tile", int(tile), int(tile)
        zoomed.K, zoomed.R, zoomed.t, zoomed.dist = K, self.R, self.t, np.zeros(5)
        return zoomed

    @staticmethod
    def zoom_affine(box: Sequence[float], tile: int) -> np.ndarray:
        """(2, 3) affine map from this camera's pixels to the tile's (for ``cv2.warpAffine``)."""
        x0, y0, size = (float(b) for b in box)
        s = tile / size
        return np.array([[s, 0.0, s * (0.5 - x0) - 0.5], [0.0, s, s * (0.5 - y0) - 0.5]])

    def scaled(self, factor: float, name: str | None = None) -> "Camera":
        """The same camera at ``factor`` times the resolution."""
        A = np.array([[factor, 0, 0.5 * factor - 0.5], [0, factor, 0.5 * factor - 0.5], [0, 0, 1]])
        return Camera(name or self.name, round(self.width * factor), round(self.height * factor),
                      A @ self.K, self.R, self.t, self.dist)

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        return {"name": self.name, "width": self.width, "height": self.height, "K": self.K.tolist(),
                "dist": self.dist.tolist(), "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict, where: str = "camera") -> "Camera":
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected an object, got {type(d).__name__}")
        missing = [k for k in ("name", "width", "height", "K", "dist", "R", "t") if k not in d]
        if missing:
            raise ValueError(f"{where}: missing key(s) {', '.join(missing)}")
        return cls(d["name"], d["width"], d["height"], d["K"], d["R"], d["t"], d["dist"])

    @classmethod
    def look_at(cls, name: str, position, target, width: int, height: int, fov_deg: float = 40.0,
                up=(0.0, 0.0, 1.0)) -> "Camera":
        """A camera at ``position`` looking at ``target`` (world, mm) with a horizontal field of view."""
        c = np.asarray(position, dtype=np.float64)
        f = np.asarray(target, dtype=np.float64) - c
        f /= np.linalg.norm(f)
        right = np.cross(f, np.asarray(up, dtype=np.float64))
        if np.linalg.norm(right) < 1e-9:
            right = np.cross(f, [0.0, 1.0, 0.0])
        right /= np.linalg.norm(right)
        down = np.cross(f, right)
        R = np.stack([right, down, f])
        fx = 0.5 * width / np.tan(np.radians(fov_deg) / 2)
        K = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1]])
        return cls(name, width, height, K, R, -R @ c)


@dataclass
class CameraRig:
    """A set of synchronized, calibrated cameras (one multiframe = one image from each)."""

    cameras: list[Camera]

    def __post_init__(self):
        if not self.cameras:
            raise ValueError("a camera rig needs at least one camera")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self):
        return iter(self.cameras)

    def __getitem__(self, i) -> Camera:
        return self.cameras[i]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def cameras_seeing(self, point_in_world, margin: float = 0.25, min_depth_mm: float = 50.0) -> list[str]:
        """The names of the cameras in front of which ``point_in_world`` (3,) mm lies (at least
        ``min_depth_mm`` along the axis) and projects within the image grown by ``margin`` of its
        size on each side."""
        p = np.asarray(point_in_world, np.float64).reshape(3)
        out = []
        for c in self.cameras:
            if (c.R @ p + c.t)[2] < min_depth_mm:
                continue
            u, v = c.project(p[None])[0]
            if -margin * c.width <= u <= (1 + margin) * c.width and -margin * c.height <= v <= (1 + margin) * c.height:
                out.append(c.name)
        return out

    def subset(self, indices: Iterable[int]) -> "CameraRig":
        return CameraRig([self.cameras[i] for i in indices])

    def to_dict(self) -> dict:
        return {"units": "mm", "cameras": [c.to_dict() for c in self.cameras]}

    @classmethod
    def from_dict(cls, d: dict, where: str = "calibration") -> "CameraRig":
        if not isinstance(d, dict) or "cameras" not in d:
            raise ValueError(f"{where}: missing key 'cameras'")
        if d.get("units", "mm") != "mm":
            raise ValueError(f"{where}: units must be 'mm', got {d.get('units')!r}")
        if not isinstance(d["cameras"], list) or not d["cameras"]:
            raise ValueError(f"{where}: 'cameras' must be a non-empty list")
        rig = cls([Camera.from_dict(c, f"{where}: cameras[{i}]") for i, c in enumerate(d["cameras"])])
        if "units" not in d and len(rig) > 1:
            # Units are not guessed, but real cameras are never all within a centimetre of each
            # other: that is a rig whose t is in metres, which would be read as millimetres.
            c = np.array([cam.centre for cam in rig])
            spread = np.linalg.norm(c[:, None] - c[None], axis=-1).max()
            if spread < 10.0:
                raise ValueError(f"{where}: the cameras' centres are all within {spread:.3g} mm of each other, which "
                                 f"looks like t in metres: give t in millimetres and add \"units\": \"mm\"")
        return rig

    def save(self, path: str | os.PathLike) -> None:
        """Write ``calibration.json`` (floats written with full precision: loading is lossless)."""
        with open(path, "w") as f:
            json.dump(self.to_dict(), f, indent=1)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "CameraRig":
        try:
            with open(path) as f:
                d = json.load(f)
        except FileNotFoundError:
            raise FileNotFoundError(f"calibration file not found: {path}") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from None
        return cls.from_dict(d, str(path))

    @classmethod
    def ring(cls, n: int = 8, radius: float = 650.0, target=(0.0, 0.0, 0.0), width: int = 320,
             height: int = 240, fov_deg: float = 40.0, elevations_deg: Sequence[float] = (25.0, 55.0, -20.0)) -> "CameraRig":
        """``n`` cameras evenly spaced in azimuth around ``target`` at distance ``radius`` (mm),
        cycling through ``elevations_deg`` so that no two neighbours share a plane (the paper's
        eight surrounding views)."""
        if int(n) < 1:
            raise ValueError(f"a ring needs at least one camera, got n={n}")
        target = np.asarray(target, dtype=np.float64)
        cams = []
        for i in range(int(n)):
            az = 2 * np.pi * i / n
            el = np.radians(elevations_deg[i % len(elevations_deg)])
            pos = target + radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            cams.append(Camera.look_at(f"cam{i}", pos, target, width, height, fov_deg))
        return cls(cams)


def z_along_axis(depth_along_ray: np.ndarray, camera: "Camera") -> np.ndarray:
    """(H, W) depth along each pixel's ray (mm; inf where empty stays inf) -> z along the camera's
    optical axis (integer pixel coordinates are pixel centres)."""
    H, W = depth_along_ray.shape
    K = camera.K
    x = (np.arange(W) - K[0, 2]) / K[0, 0]
    y = (np.arange(H) - K[1, 2]) / K[1, 1]
    return (depth_along_ray / np.sqrt(1.0 + x[None, :] ** 2 + y[:, None] ** 2)).astype(np.float32)


def square_box(points_px: np.ndarray, margin: float = 0.1, min_size: float = 16.0) -> tuple[float, float, float]:
    """The square (x0, y0, size) around 2D points (N, 2), grown by ``margin`` of its size."""
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) == 0:
        raise ValueError("no finite points to bound")
    return square_extent(pts.min(axis=0), pts.max(axis=0), margin, min_size)


def square_extent(lo, hi, margin: float = 0.1, min_size: float = 16.0) -> tuple[float, float, float]:
    """The square (x0, y0, size) around the extent lo = (u_min, v_min), hi = (u_max, v_max),
    grown by ``margin`` of its size."""
    cu, cv = 0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])
    size = max(max(float(hi[0] - lo[0]), float(hi[1] - lo[1])) * (1.0 + 2.0 * margin), min_size)
    return (float(cu - size / 2 + 0.5), float(cv - size / 2 + 0.5), size)
