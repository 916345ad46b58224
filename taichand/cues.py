"""The observation model (paper Sec. 2.1), once per multiframe, on the host with OpenCV.

Per view: a skin map o_s (skin-colour classifier or a given mask), an edge map o_e (Canny or a
given map) and its distance transform o_d. The ROI step crops and resamples them into the S x S
tiles the objective compares against, using the zoomed camera of each view.

Default skin model: a box in YCrCb chroma, Cr in [133, 173] and Cb in [77, 127] (Chai & Ngan,
1999), which ignores luma and so tolerates shading. The paper uses the Bayesian classifier of
Argyros & Lourakis [14], which needs training data this package does not ship; pass your own
masks (``mask=``) to use any other segmentation.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import cv2
import numpy as np

from .camera import Camera, square_box, square_extent
from .pose import is_whole


@dataclass(frozen=True)
class SkinSettings:
    cr_range: tuple[int, int] = (133, 173)
    cb_range: tuple[int, int] = (77, 127)
    open_kernel: int = 3  # morphological opening (pixels) that removes speckle; 0 disables


@dataclass(frozen=True)
class EdgeSettings:
    canny_low: int = 50
    canny_high: int = 150


class Observation(NamedTuple):
    """One view's cues at camera resolution: skin (H, W) uint8 0/1, edges (H, W) uint8 0/1 and
    dist (H, W) float32 distance (pixels) to the nearest edge pixel, or None: then
    :func:`make_tiles` computes it around each box only (the tracker's default, exact within the
    clamp and several times cheaper than the whole frame). depth: (H, W) float32 mm of z along
    the camera's optical axis, 0 = no measurement, or None for a view without depth."""

    skin: np.ndarray
    edges: np.ndarray
    dist: np.ndarray
    depth: np.ndarray | None = None


def _check_image(image: np.ndarray, camera: Camera | None, what: str, channels: int | None) -> np.ndarray:
    a = np.asarray(image)
    if channels == 3 and (a.ndim != 3 or a.shape[2] != 3):
        raise ValueError(f"{what} must be an (H, W, 3) colour image, got shape {a.shape}")
    if channels == 1 and a.ndim != 2:
        raise ValueError(f"{what} must be an (H, W) map, got shape {a.shape}")
    if camera is not None and a.shape[:2] != (camera.height, camera.width):
        raise ValueError(f"{what} is {a.shape[1]}x{a.shape[0]} but camera {camera.name!r} is "
                         f"{camera.width}x{camera.height}")
    if channels == 3 and a.dtype != np.uint8:
        # Skin and edges read 8-bit colour: a cast would wrap 16-bit values and zero 0..1 floats.
        if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
            raise ValueError(f"{what} must be 8-bit colour (uint8), got {a.dtype}")
        top = float(a.max(initial=0))
        if top > 255 or float(a.min(initial=0)) < 0:
            raise ValueError(f"{what} is {a.dtype} with values up to {top:g}: colour must be 8-bit, 0..255 "
                             f"(16-bit? divide by 257)")
        if np.issubdtype(a.dtype, np.floating) and 0 < top <= 1.0:
            raise ValueError(f"{what} is {a.dtype} within 0..1: colour must be 0..255 (multiply by 255)")
    return a


@functools.lru_cache(maxsize=8)
def _ellipse(size: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))


def skin_map(rgb: np.ndarray, settings: SkinSettings = SkinSettings()) -> np.ndarray:
    """RGB (H, W, 3) uint8 -> skin map (H, W) uint8 0/1."""
    rgb = _check_image(rgb, None, "image", 3)
    ycrcb = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2YCrCb)
    lo = np.array([0, settings.cr_range[0], settings.cb_range[0]], np.uint8)
    hi = np.array([255, settings.cr_range[1], settings.cb_range[1]], np.uint8)
    m = cv2.inRange(ycrcb, lo, hi)
    if settings.open_kernel > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _ellipse(settings.open_kernel))
    return np.bitwise_and(m, 1, out=m)  # 0/255 -> 0/1 in place


def edge_map(rgb: np.ndarray, settings: EdgeSettings = EdgeSettings()) -> np.ndarray:
    """RGB (H, W, 3) or grey (H, W) uint8 -> Canny edge map (H, W) uint8 0/1."""
    a = np.asarray(rgb)
    grey = cv2.cvtColor(np.ascontiguousarray(a, np.uint8), cv2.COLOR_RGB2GRAY) if a.ndim == 3 else a.astype(np.uint8)
    e = cv2.Canny(grey, settings.canny_low, settings.canny_high)
    return np.bitwise_and(e, 1, out=e)  # 0/255 -> 0/1 in place


def distance_transform(edges: np.ndarray) -> np.ndarray:
    """Edge map (H, W) -> float32 Euclidean distance (pixels) to the nearest edge pixel; a map with
    no edges gives the image diagonal everywhere."""
    e = np.asarray(edges) > 0
    if not e.any():
        return np.full(e.shape, float(np.hypot(*e.shape)), np.float32)
    return cv2.distanceTransform((~e).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


class Undistorter:
    """Maps a distorted camera's images onto its ideal pinhole (same K), cached per camera."""

    def __init__(self, camera: Camera):
        self.camera = camera
        self.maps = cv2.initUndistortRectifyMap(camera.K, camera.dist, None, camera.K, camera.size, cv2.CV_32FC1)
        # Where the ideal image has data (its pixels' distorted points lie in the recorded image),
        # less a 2-pixel margin: edges found beyond are the border of the empty part, not the scene.
        seen = cv2.remap(np.ones((camera.height, camera.width), np.uint8), *self.maps, cv2.INTER_NEAREST,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        self.valid = cv2.erode(seen, np.ones((5, 5), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=1)

    def __call__(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        return cv2.remap(image, *self.maps, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)


#: A float depth map whose largest measurement is under this is taken for metres and refused.
FLOAT_DEPTH_MIN_MM = 20.0


def check_depth(depth: np.ndarray, camera: Camera | None, what: str = "depth map") -> np.ndarray:
    """A depth map (H, W), uint16 or float mm of z along the optical axis, 0 = no measurement ->
    float32 mm; raises ValueError naming ``what`` for a wrong shape, type or value."""
    a = np.asarray(depth)
    if a.ndim != 2:
        raise ValueError(f"{what} must be an (H, W) map, got shape {a.shape}")
    if camera is not None and a.shape != (camera.height, camera.width):
        raise ValueError(f"{what} is {a.shape[1]}x{a.shape[0]} but camera {camera.name!r} is {camera.width}x{camera.height}")
    if a.dtype == np.uint16:
        return a.astype(np.float32)
    if not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"{what} must be uint16 or float millimetres, got {a.dtype}")
    a = a.astype(np.float32)
    if not np.isfinite(a).all() or (a < 0).any():
        raise ValueError(f"{what} must be finite and >= 0 mm (0 = no measurement)")
    top = float(a.max(initial=0.0))
    if 0.0 < top < FLOAT_DEPTH_MIN_MM:
        # No camera measures a whole scene within 2 cm: these are metres (or another unit).
        raise ValueError(f"{what} is float with every measurement under {FLOAT_DEPTH_MIN_MM:g} (the largest "
                         f"{top:.3g}): depth must be millimetres; for metres multiply by 1000 "
                         f"(taichand.cues.scale_depths, apps.track --depth-scale)")
    return a


def observe(camera: Camera, rgb: np.ndarray | None = None, mask: np.ndarray | None = None,
            edges: np.ndarray | None = None, skin: SkinSettings = SkinSettings(),
            edge: EdgeSettings = EdgeSettings(), undistorter: Undistorter | None = None,
            distance: bool = True, depth: np.ndarray | None = None, edges_needed: bool = True) -> Observation:
    """One view's observation cues. ``mask`` / ``edges`` (0/1 or 0/255) replace skin detection /
    Canny; ``rgb`` is needed for whichever is not given. Distorted cameras are undistorted first.
    ``distance=False`` leaves ``dist`` None (computed per tile by :func:`make_tiles`). ``depth``:
    the view's depth map registered to ``rgb`` (:func:`check_depth`), resampled nearest when
    undistorted (no value mixes a measurement with a hole). ``edges_needed=False``: no Canny
    when no edge map is given, ``edges`` all 0 (for a depth view whose D reads no edges). A depth
    map with no measured pixel gives ``depth`` None (a colour view for this frame, edges found)."""
    if rgb is None and (mask is None or (edges is None and edges_needed)):
        raise ValueError(f"camera {camera.name!r}: need an RGB image unless both a mask and an edge map are given")
    if rgb is not None:
        rgb = _check_image(rgb, camera, f"camera {camera.name!r}: image", 3)
    und = (undistorter or Undistorter(camera)) if camera.has_distortion else None
    if und is not None and rgb is not None and (mask is None or edges is None):
        # The image is undistorted before skin and edges are found in it: an edge map undistorted
        # pixel by pixel breaks its lines where the lens stretches the image and doubles them
        # where it squeezes (measured: docs/results.md, "Lens distortion").
        rgb = und(rgb)
    if mask is not None:
        s = (_check_image(mask, camera, f"camera {camera.name!r}: mask", 1) > 0).astype(np.uint8)
        s = s if und is None else und(s, nearest=True)
    else:
        s = skin_map(rgb, skin)
    z = None if depth is None else check_depth(depth, camera, f"camera {camera.name!r}: depth map")
    if z is not None and not (z > 0).any():
        # A depth map without one measurement (a sensor that dropped out, a unit that rounded to
        # 0) says nothing: the view is a colour view this frame, not one whose hand is nowhere.
        z, edges_needed = None, rgb is not None or edges_needed
    if und is not None and z is not None:
        z = und(z, nearest=True)
    if edges is not None:
        e = (_check_image(edges, camera, f"camera {camera.name!r}: edge map", 1) > 0).astype(np.uint8)
        e = e if und is None else und(e, nearest=True)
    else:
        e = edge_map(rgb, edge) if edges_needed else np.zeros(s.shape, np.uint8)
        if und is not None:
            e = e & und.valid
    return Observation(s, e, distance_transform(e) if distance else None, z)


# ----------------------------------------------------------------------------- depth views
#: DepthSettings.forearm_cut's choices.
FOREARM_CUTS = ("hypothesis", "estimate", "off")
#: DepthSettings.segment's choices.
SEGMENTS = ("auto", "skin", "depth")
#: segment = "auto" segments by depth alone when skin covers less than this share of the nearest
#: surface's blob ...
AUTO_SKIN_SHARE = 0.6
#: ... and that blob's area (mm^2 at its median depth) lies within these multiples of the hand
#: model's outline (its length x palm width), so that a wall or a table filling the view, or a
#: speck, is not taken for a hand that shows no skin (the forearm in view about doubles it).
AUTO_HAND_AREA = (0.1, 6.0)
#: Each segmentation's default band margin, mm (measured: docs/design.md section 9).
BAND_MARGINS = {"skin": 60.0, "depth": 20.0}
#: Each cut's default margin, mm (measured: docs/design.md section 9).
FOREARM_MARGINS = {"hypothesis": 0.0, "estimate": 25.0, "off": 0.0}


@dataclass(frozen=True)
class DepthSettings:
    """How a depth view's hand mask o_m is cut from its skin map (docs/design.md, "Depth views").

    band_margin_mm: while tracking, skin counts as hand where its depth lies within the estimated
    hand's depth range (its surface points, z in that camera, over the pose and its prediction)
    grown by this margin; None (the default) takes the segmentation's measured default,
    :data:`BAND_MARGINS` (60 mm by skin, 20 by depth alone, where nothing but the band keeps a
    wall out). init_band_mm: at (re)initialization, within this of the skin blob's
    median depth. The forearm is skin, and as near as the hand; ``forearm_cut`` says how it is kept
    out: "hypothesis" (the default): every hypothesis the swarm scores drops the skin that lies
    more than ``forearm_margin_mm`` behind its own wrist plane (through its wrist keypoint,
    normal to its palm's long axis; in the objective's kernels, ObjectiveSettings.forearm_cut);
    "estimate": the mask drops, once per frame, the skin more than ``forearm_margin_mm`` behind
    the previous estimate's wrist plane (0 disables it); "off": no cut. ``forearm_margin_mm``
    None (the default) takes each cut's measured default, :data:`FOREARM_MARGINS`
    (docs/design.md section 9). Skin without a measurement stays hand (a hole in the depth is
    not evidence against it).

    segment: what a depth view's hand is cut from. "skin" (the default, BMVC 2011): its skin
    map (skin colour, or a given mask). "depth": the depth alone, no colour: every pixel with a
    measurement counts as "skin", so the hand is what lies in the band (with its one-pixel
    dropouts, :func:`hand_mask`'s ``close_holes``), and at (re)initialization the blob is the
    nearest surface's nearest blob (:func:`nearest_blob`, within ``init_band_mm`` of the nearest
    measured depth). For hands in gloves, lighting or cameras the skin model misses, renderers whose hand
    is not skin-coloured; it needs the hand to be the nearest thing in view when it is found.
    "auto" (the default): "skin", unless at the first frame or a (re)initialization the skin
    map misses the hand in every depth view that sees something hand-sized
    (:func:`skin_misses_hand`: skin covers less than :data:`AUTO_SKIN_SHARE` of the nearest
    surface's blob, whose area lies within :data:`AUTO_HAND_AREA` x the model's outline); then
    "depth" until the next (re)initialization decides again (docs/design.md section 9).
    depth_erode_px: while the hand is segmented by depth alone, its mask is eroded by this many
    pixels (0, the default; :func:`hand_mask`'s ``erode_px``): a stereo camera's depth edges
    spread the hand outwards, which colour does not, and by depth alone the model follows them
    (docs/results.md, "Depth artefacts of real sensors", has the measurement)."""

    band_margin_mm: float | None = None
    init_band_mm: float = 150.0
    forearm_cut: str = "hypothesis"
    forearm_margin_mm: float | None = None
    segment: str = "auto"
    depth_erode_px: int = 0

    def __post_init__(self):
        if self.forearm_cut not in FOREARM_CUTS:
            raise ValueError(f"DepthSettings.forearm_cut must be one of {', '.join(FOREARM_CUTS)}, "
                             f"got {self.forearm_cut!r}")
        if self.segment not in SEGMENTS:
            raise ValueError(f"DepthSettings.segment must be one of {', '.join(SEGMENTS)}, got {self.segment!r}")
        if not is_whole(self.depth_erode_px):
            raise ValueError(f"DepthSettings.depth_erode_px must be a whole number >= 0, got {self.depth_erode_px!r}")
        for name in ("band_margin_mm", "init_band_mm", "forearm_margin_mm"):
            v = getattr(self, name)
            if v is None and name in ("forearm_margin_mm", "band_margin_mm"):
                continue
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"DepthSettings.{name} must be a finite number >= 0, got {v!r}")

    @property
    def band_mm(self) -> float:
        """The band margin in force: ``band_margin_mm``, or the segmentation's default ("auto"
        while it segments by skin; :meth:`band_for` once it has decided)."""
        return self.band_for(self.segment == "depth")

    def band_for(self, by_depth: bool) -> float:
        """The band margin when the hand is segmented by depth alone (``by_depth``) or by skin."""
        m = self.band_margin_mm
        return BAND_MARGINS["depth" if by_depth else "skin"] if m is None else float(m)

    @property
    def margin_mm(self) -> float:
        """The forearm cut's margin in force: ``forearm_margin_mm``, or the cut's default."""
        m = self.forearm_margin_mm
        return FOREARM_MARGINS[self.forearm_cut] if m is None else float(m)


def hand_mask(skin: np.ndarray, depth: np.ndarray, z_range, camera: Camera | None = None, wrist=None,
              axis=None, forearm_margin_mm: float = 0.0, region=None, out: np.ndarray | None = None,
              close_holes: bool = False, erode_px: int = 0) -> np.ndarray:
    """A depth view's hand mask o_m (H, W) uint8 0/1: skin whose depth is missing or within
    ``z_range`` = (z_min, z_max) mm, less the forearm: skin whose back-projected point lies more than
    ``forearm_margin_mm`` behind the plane through ``wrist`` (3,) world mm with normal ``axis`` (3,)
    (wrist -> fingers), when both are given with the ideal-pinhole ``camera``. ``region`` (x0, y0,
    x1, y1) frame pixels: the mask is computed there only and is 0 elsewhere (for a caller that
    reads nothing outside it: the tracker cuts its tiles from the ROI). ``out``: an (H, W) uint8
    array of zeros to write the mask into (returned), instead of a new one. ``close_holes``: the
    pixels in the band are closed with OpenCV's 3 x 3 disc (a cross) before the forearm cut, which fills
    one-pixel dropouts inside the hand and notches of its border, and one-pixel gaps (for a
    ``skin`` that is the measured pixels themselves, DepthSettings.segment = "depth": such a
    dropout is no evidence against the hand, as skin without a measurement is not in the skin
    mode); a dropout away from the hand stays out, and so does a ring of them along its border.
    Measured against two variants that add only pixels without a measurement (docs/design.md
    section 9). ``erode_px``: then the mask is eroded by a disc of that radius (pixels), for a
    depth-only mask whose sensor spreads the nearer side of its depth edges outwards (a stereo
    camera's edge fattening, :class:`taichand.synth.DepthSensor`'s ``fattening_px``)."""
    H, W = np.shape(skin)
    x0, y0, x1, y1 = (0, 0, W, H) if region is None else (int(c) for c in region)
    if out is None:
        out = np.zeros((H, W), np.uint8)
    elif out.shape != (H, W) or out.dtype != np.uint8:
        raise ValueError(f"out must be a uint8 array of shape {(H, W)}, got {out.dtype} {out.shape}")
    if x1 <= x0 or y1 <= y0:
        return out
    s, d = skin[y0:y1, x0:x1], depth[y0:y1, x0:x1]
    z0, z1 = z_range
    valid = d > 0
    keep = (s > 0) & (~valid | ((d >= z0) & (d <= z1)))
    if close_holes:
        keep = cv2.morphologyEx(keep.astype(np.uint8), cv2.MORPH_CLOSE, _ellipse(3)) > 0
    if erode_px > 0:
        keep = cv2.erode(keep.astype(np.uint8), _ellipse(2 * int(erode_px) + 1)) > 0
    if wrist is not None and axis is not None and camera is not None and forearm_margin_mm > 0:
        # The pixel's point p = z ((x - cx) / fx, (y - cy) / fy, 1) is behind the plane when
        # (p - wrist) . axis = z L(x, y) - wrist . axis < -margin, L affine in the pixel: one
        # product per pixel of the region instead of gathering its hand pixels' points.
        K = camera.K
        w_cam = camera.R @ np.asarray(wrist, np.float64) + camera.t
        a_cam = camera.R @ np.asarray(axis, np.float64)
        lx = (np.arange(x0, x1) - K[0, 2]) / K[0, 0] * a_cam[0]
        ly = (np.arange(y0, y1) - K[1, 2]) / K[1, 1] * a_cam[1] + a_cam[2]
        behind = d * (ly[:, None] + lx[None, :]) < float(w_cam @ a_cam) - forearm_margin_mm
        keep &= ~(valid & behind)
    out[y0:y1, x0:x1] = keep
    return out


def measured_pixels(depth: np.ndarray) -> np.ndarray:
    """The "skin" map of a view segmented by depth alone (DepthSettings.segment = "depth"):
    (H, W) uint8 1 where the depth map has a measurement."""
    return (np.asarray(depth) > 0).astype(np.uint8)


def nearest_surface(depth: np.ndarray, band_mm: float, min_pixels: int = 30) -> np.ndarray:
    """(H, W) uint8 0/1: the measured pixels within ``band_mm`` of the nearest measured depth,
    where "nearest" is the depth that max(min_pixels, 0.1 % of the measured pixels) pixels are
    nearer than (so a few flying pixels or noise in front do not set it). All 0 when fewer
    pixels than that are measured. What a depth-only initialization takes the hand's blob from."""
    z = np.asarray(depth, np.float32)
    valid = z > 0
    n = int(valid.sum())
    k = max(int(min_pixels), n // 1000)
    if n < max(k, 1):
        return np.zeros(z.shape, np.uint8)
    near = float(np.partition(z[valid], k - 1)[k - 1])
    return (valid & (z <= near + float(band_mm))).astype(np.uint8)


def largest_blob(skin: np.ndarray):
    """(pixel count, centroid (u, v), mask) of the largest connected skin blob, or None."""
    n, labels, stats, cents = cv2.connectedComponentsWithStats(skin.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return int(stats[k, cv2.CC_STAT_AREA]), cents[k], labels == k


def nearest_blob(depth: np.ndarray, band_mm: float, min_pixels: int = 30) -> np.ndarray:
    """(H, W) uint8 0/1: of the 8-connected blobs of the nearest surface (:func:`nearest_surface`)
    with at least ``min_pixels`` pixels, the one of the smallest mean depth; all 0 when there is
    none. Not the largest: a wall tilting back, or a table, can reach into the band beside the
    hand in a patch larger than the hand (found on the Kinect-like camera's wall, whose top rows
    lie within 150 mm of the hand's nearest pixels)."""
    near = nearest_surface(depth, band_mm, min_pixels)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(near, connectivity=8)
    count = stats[:, cv2.CC_STAT_AREA].astype(np.float64)
    ok = np.flatnonzero(count[1:] >= min_pixels) + 1
    if len(ok) == 0:
        return np.zeros(near.shape, np.uint8)
    mean_z = np.bincount(labels.ravel(), weights=np.asarray(depth, np.float64).ravel(), minlength=n) / np.maximum(count, 1)
    k = ok[int(np.argmin(mean_z[ok]))]
    return (labels == k).astype(np.uint8)


def area_at_depth_mm2(pixels: float, z_mm: float, camera: Camera) -> float:
    """The area, mm^2, that ``pixels`` pixels of ``camera`` cover on a plane facing it at depth
    ``z_mm``: pixels x z^2 / (fx fy)."""
    return pixels * z_mm * z_mm / (float(camera.K[0, 0]) * float(camera.K[1, 1]))


def skin_misses_hand(skin: np.ndarray, depth: np.ndarray, camera: Camera, hand_area_mm2: float, band_mm: float,
                     min_pixels: int = 30) -> bool | None:
    """Whether a depth view's skin map misses a hand that its depth shows (DepthSettings.segment
    = "auto"): the nearest surface's nearest blob (:func:`nearest_blob` within ``band_mm``) has
    the area of a hand (:data:`AUTO_HAND_AREA` x ``hand_area_mm2``, its
    pixels' area at the blob's median depth through ``camera``'s focal lengths) and skin covers
    less than :data:`AUTO_SKIN_SHARE` of it. None when no blob of a hand's area is there to tell
    (nothing near, a wall filling the view, a speck)."""
    blob = nearest_blob(depth, band_mm, min_pixels) > 0
    count = int(np.count_nonzero(blob))
    if count == 0:
        return None
    z = float(np.median(np.asarray(depth)[blob]))
    area = area_at_depth_mm2(count, z, camera)
    lo, hi = AUTO_HAND_AREA
    if not lo * hand_area_mm2 <= area <= hi * hand_area_mm2:
        return None
    return float(np.count_nonzero(np.asarray(skin)[blob])) < AUTO_SKIN_SHARE * count


def depth_size_ratio(skin: np.ndarray, depth: np.ndarray, camera: Camera, hand_area_mm2: float,
                     min_pixels: int = 30) -> float | None:
    """How many times the hand's size the largest skin blob measures at its median depth: the
    square root of its pixels' area (pixels x z^2 / (fx fy)) over ``hand_area_mm2``. About 0.5-2
    for a hand (seen edge-on, part hidden, the forearm with it); about 10 when the depth is in
    tenths of millimetres, 0.1 in centimetres (``apps.track`` says so, naming ``--depth-scale``).
    None when no skin blob of ``min_pixels`` with a measurement is there."""
    found = largest_blob(np.asarray(skin) > 0)
    if found is None or found[0] < min_pixels:
        return None
    z = depth_of_blob(np.asarray(depth, np.float32), found[2])
    if z is None:
        return None
    return float(np.sqrt(area_at_depth_mm2(found[0], z, camera) / hand_area_mm2))


def scale_depths(depths, scale: float):
    """A multiframe's depth maps (a list with None for views without depth, or None) times
    ``scale``, as uint16 mm (rounded, clipped to 65535; 0 stays 0): depth stored in another unit
    (``apps.track --depth-scale``: 0.1 for tenths of a millimetre). None or 1 leaves them."""
    if depths is None or scale is None or scale == 1:
        return depths
    out = []
    for v, d in enumerate(depths):
        if d is None:
            out.append(None)
            continue
        z = np.rint(np.asarray(d, np.float64) * scale)
        measured = z > 0
        if measured.any() and np.count_nonzero(z > 65535) * 2 > np.count_nonzero(measured):
            # Most of the scene beyond 65 m: the scale is wrong for this data, not the scene that far.
            raise ValueError(f"depth map {v} times {scale:g} puts most measurements beyond 65535 mm (median "
                             f"{np.median(z[measured]):.0f}): that scale does not fit this depth's unit")
        out.append(np.clip(z, 0, 65535).astype(np.uint16))
    return out


def shift_map(image: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """(H, W) map moved by whole pixels: out[y + dy, x + dx] = image[y, x]; what moves in from
    outside is 0 (for a depth map: no measurement)."""
    a = np.asarray(image)
    H, W = a.shape[:2]
    out = np.zeros_like(a)
    if abs(dx) < W and abs(dy) < H:
        out[max(dy, 0):H + min(dy, 0), max(dx, 0):W + min(dx, 0)] = \
            a[max(-dy, 0):H + min(-dy, 0), max(-dx, 0):W + min(-dx, 0)]
    return out


def register_depths(depths, offset):
    """A multiframe's depth maps (a list with None for views without depth, or None) moved back
    by ``offset`` = (dx, dy) whole pixels, for depth that lies dx right and dy down of its colour
    image (``apps.track`` / ``apps.batch --depth-offset``); None or (0, 0) leaves them as they are."""
    if depths is None or offset is None or tuple(offset) == (0, 0):
        return depths
    dx, dy = (int(d) for d in offset)
    return [None if d is None else shift_map(d, -dx, -dy) for d in depths]


def registration_offset(skin: np.ndarray, depth: np.ndarray, band_mm: float = 150.0, max_shift: int = 6,
                        min_pixels: int = 30) -> tuple[int, int, float, float] | None:
    """How far a depth map lies off the colour image it should be registered to, from one frame:
    (dx, dy, iou_as_is, iou_best), the whole-pixel shift (right, down) of the depth for which the
    largest skin blob best overlaps the measured pixels within ``band_mm`` of the blob's median
    depth (intersection over union, searched within +-``max_shift``), and the overlap as the maps
    are and at that shift. :func:`shift_map` by (-dx, -dy) registers the depth. None when no skin
    blob of ``min_pixels`` with depth is there."""
    found = largest_blob(np.asarray(skin) > 0)
    if found is None or found[0] < min_pixels:
        return None
    blob = found[2]
    z = np.asarray(depth, np.float32)
    zb = z[blob & (z > 0)]
    if len(zb) < min_pixels:
        return None
    med = float(np.median(zb))
    m = int(max_shift)
    # Padded by m, so that the depth moved back by a candidate offset is a slice (unmeasured outside)
    near = np.pad((z >= med - band_mm) & (z <= med + band_mm), m)
    x, y, w, h = cv2.boundingRect(blob.astype(np.uint8))
    H, W = blob.shape
    x0, y0, x1, y1 = max(x - m, 0), max(y - m, 0), min(x + w + m, W), min(y + h + m, H)
    s = blob[y0:y1, x0:x1]
    best = None
    for dy in range(-m, m + 1):
        for dx in range(-m, m + 1):
            d = near[y0 + dy + m:y1 + dy + m, x0 + dx + m:x1 + dx + m]
            iou = float(np.count_nonzero(s & d)) / max(float(np.count_nonzero(s | d)), 1.0)
            if dx == 0 and dy == 0:
                as_is = iou
            if best is None or iou > best[2] + 1e-12:
                best = (dx, dy, iou)
    return best[0], best[1], as_is, best[2]


def depth_of_blob(depth: np.ndarray, blob: np.ndarray) -> float | None:
    """Median measured depth (mm) over a blob's pixels, or None when none has a measurement."""
    z = depth[blob & (depth > 0)]
    return float(np.median(z)) if len(z) else None


# ----------------------------------------------------------------------------- noise (Sec. 3.1)
def add_disc_noise(label_map: np.ndarray, fraction: float, rng: np.random.Generator,
                   max_radius: float | None = None) -> np.ndarray:
    """Flip all labels in discs of random centre and radius until ``fraction`` of the pixels differ
    from the input (the paper's segmentation noise). Returns a new uint8 0/1 map."""
    if not 0.0 <= fraction < 1.0:
        raise ValueError(f"noise fraction must be in [0, 1), got {fraction}")
    src = (np.asarray(label_map) > 0).astype(np.uint8)
    out = src.copy()
    H, W = src.shape
    target = fraction * H * W
    if target <= 0:
        return out
    rmax = max_radius if max_radius is not None else max(2.0, 0.03 * min(H, W))
    flipped = 0
    while flipped < target:
        cy, cx = rng.uniform(0, H), rng.uniform(0, W)
        r = rng.uniform(1.0, rmax)
        y0, y1 = max(int(cy - r), 0), min(int(cy + r) + 1, H)
        x0, x1 = max(int(cx - r), 0), min(int(cx + r) + 1, W)
        yy, xx = np.ogrid[y0:y1, x0:x1]
        disc = (yy - cy) ** 2 + (xx - cx) ** 2 <= r * r
        before = (out[y0:y1, x0:x1] != src[y0:y1, x0:x1])[disc].sum()
        out[y0:y1, x0:x1][disc] ^= 1
        after = (out[y0:y1, x0:x1] != src[y0:y1, x0:x1])[disc].sum()
        flipped += int(after) - int(before)
    return out


def noisy_observation(obs: Observation, skin_fraction: float, rng: np.random.Generator) -> Observation:
    """Skin map flipped at ``skin_fraction``, edge map at a third of it (the paper's protocol)."""
    s = add_disc_noise(obs.skin, skin_fraction, rng)
    e = add_disc_noise(obs.edges, skin_fraction / 3.0, rng, max_radius=2.0)
    return Observation(s, e, distance_transform(e), obs.depth)


# ----------------------------------------------------------------------------- ROI and tiles
class Tiles(NamedTuple):
    """Observation tiles for V views: skin (V, S, S) float32 0/1, dist (V, S, S) float32 in tile
    pixels (clamped), the zoomed cameras, the boxes (x0, y0, size) and whether each view's box
    meets its image."""

    skin: np.ndarray
    dist: np.ndarray
    cameras: list
    boxes: list
    in_view: np.ndarray


def roi_box(camera: Camera, points_in_world: np.ndarray, margin: float = 0.1, min_size: float = 24.0):
    """Square box (x0, y0, size) around the projection of ``points_in_world`` plus ``margin``."""
    uv = camera.project(points_in_world)
    if not np.isfinite(uv).any():
        return None
    return square_box(uv, margin=margin, min_size=min_size)


def roi_boxes(cameras: Sequence[Camera], points_in_world: np.ndarray, margin: float = 0.1,
              min_size: float = 24.0) -> list:
    """:func:`roi_box` for each camera; ideal-pinhole cameras share one projection (the tracker's
    per-multiframe ROI, where a chain of small numpy calls per view is what costs)."""
    p = np.asarray(points_in_world, np.float64).reshape(-1, 3)
    if any(c.has_distortion for c in cameras):
        return [roi_box(c, p, margin, min_size) for c in cameras]
    R = np.stack([c.R for c in cameras])
    t = np.stack([c.t for c in cameras])
    K = np.stack([c.K for c in cameras])
    pc = R @ p.T + t[:, :, None]  # (V, 3, N) points in each camera
    z = pc[:, 2]
    front = z > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = pc[:, 0] / z, pc[:, 1] / z
    uv = np.stack([K[:, 0, 0, None] * x + K[:, 0, 1, None] * y + K[:, 0, 2, None],
                   K[:, 1, 1, None] * y + K[:, 1, 2, None]], axis=1)  # (V, 2, N)
    lo = np.where(front[:, None], uv, np.inf).min(axis=2)
    hi = np.where(front[:, None], uv, -np.inf).max(axis=2)
    boxes = []
    for v in range(len(cameras)):
        boxes.append(square_extent(lo[v], hi[v], margin, min_size) if front[v].any() else None)
    return boxes


def box_from_mask(skin: np.ndarray, margin: float = 0.1, min_size: float = 24.0):
    """Square box around the skin pixels of a map, or None when there are none."""
    ys, xs = np.nonzero(skin)
    if len(xs) == 0:
        return None
    return square_box(np.stack([xs, ys], 1), margin=margin, min_size=min_size)


def make_tiles(cameras: Sequence[Camera], observations: Sequence[Observation], boxes: Sequence, tile: int,
               dist_clamp: float) -> Tiles:
    """Crop and resample each view's cues into a ``tile x tile`` tile of its box."""
    V = len(cameras)
    skin = np.zeros((V, tile, tile), np.float32)
    dist = np.full((V, tile, tile), dist_clamp, np.float32)
    used, in_view = tile_boxes(cameras, boxes)
    zoomed = []
    for v, (cam, obs, box) in enumerate(zip(cameras, observations, used)):
        x0, y0, size = box
        A = Camera.zoom_affine(box, tile)
        s = cv2.warpAffine(obs.skin.astype(np.float32), A, (tile, tile), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        skin[v] = (s >= 0.5).astype(np.float32)
        if obs.dist is None:
            # Distances only around the box: any edge nearer than the clamp (in frame pixels,
            # plus the interpolation's reach) lies inside the crop, so the clamped tile is exact.
            H, W = obs.edges.shape
            cx0, cy0, cx1, cy1 = crop_rect(box, W, H, crop_margin(size, tile, dist_clamp))
            crop = obs.edges[cy0:cy1, cx0:cx1]
            src = None
            if crop.any():  # else every edge is farther than the clamp: the tile stays at the clamp
                src = distance_transform(crop)
                A = A.copy()
                A[:, 2] += A[:, 0] * cx0 + A[:, 1] * cy0
        else:
            src = obs.dist
        if src is not None:
            d = cv2.warpAffine(src, A, (tile, tile), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=1e6)
            dist[v] = np.minimum(d * (tile / size), dist_clamp)
        zoomed.append(cam.zoom(box, tile))
    return Tiles(skin, dist, zoomed, used, in_view)


def tile_boxes(cameras: Sequence[Camera], boxes: Sequence) -> tuple[list, np.ndarray]:
    """The boxes tiles are cut from (a view whose box is None, where the hand projects nowhere in
    front of the camera, takes its whole image) and whether each meets its image."""
    used, in_view = [], np.zeros(len(cameras), bool)
    for v, (cam, box) in enumerate(zip(cameras, boxes)):
        if box is None:
            box = (0.0, 0.0, float(max(cam.width, cam.height)))
        x0, y0, size = box
        in_view[v] = x0 < cam.width and y0 < cam.height and x0 + size > 0 and y0 + size > 0
        used.append(box)
    return used, in_view


def crop_margin(size: float, tile: int, dist_clamp: float) -> int:
    """Frame pixels around a ``size`` box whose edges can still lie within ``dist_clamp`` tile
    pixels of a tile sample, plus the bilinear reach and slack for the distance transform's
    1-Lipschitz bound (a sample's four source pixels differ by at most sqrt(2))."""
    return int(math.ceil(dist_clamp * size / tile)) + 3


def crop_rect(box, width: int, height: int, margin: int) -> tuple[int, int, int, int]:
    """The box (x0, y0, size) grown by ``margin`` and clipped to the image: (x0, y0, x1, y1),
    possibly empty."""
    x0, y0, size = box
    cx0 = min(max(int(math.floor(x0)) - margin, 0), width)
    cy0 = min(max(int(math.floor(y0)) - margin, 0), height)
    cx1 = max(min(int(math.ceil(x0 + size)) + margin, width), cx0)
    cy1 = max(min(int(math.ceil(y0 + size)) + margin, height), cy0)
    return cx0, cy0, cx1, cy1
