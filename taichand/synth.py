"""The paper's synthetic world (Sec. 3.1): a 360-pose motion of the model observed by 8 cameras
surrounding it, with observations synthesized by rendering and optional segmentation noise.

``SceneRenderer`` renders full frames (one large tile per camera, the same ray caster) and turns
them into skin / edge / distance observations, or shaded RGB frames for the skin-detection path.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from . import pose as P
from .camera import Camera, CameraRig, z_along_axis
from .cues import Observation, distance_transform, noisy_observation, shift_map
from .hand import HandModel

#: Views in the order the paper would add them (large baselines, complementary directions first):
#: for the default 8-camera ring, 2 views = opposite sides at different heights, 4 = every other.
VIEW_ORDER_8 = (0, 5, 2, 7, 4, 1, 6, 3)

#: Other hand colours for synthetic RGB frames (:func:`skin_colour`): the ten swatches of the Monk
#: Skin Tone Scale (E. Monk, 2019; published by Google as skintone.google, "monk1" lightest to
#: "monk10" darkest), and a grey hand (a renderer's untextured "clay" material, or a glove).
SKIN_TONES = {"default": "deaa8a", "monk1": "f6ede4", "monk2": "f3e7db", "monk3": "f7ead0", "monk4": "eadaba",
              "monk5": "d7bd96", "monk6": "a07e56", "monk7": "825c43", "monk8": "604134", "monk9": "3a312a",
              "monk10": "292420", "grey": "a0a0a0"}


def skin_colour(name: str) -> np.ndarray:
    """(3,) float RGB 0-255 of a hand colour: a name of :data:`SKIN_TONES`, or "R,G,B" (0-255 each)."""
    if name in SKIN_TONES:
        h = SKIN_TONES[name]
        return np.array([int(h[k:k + 2], 16) for k in (0, 2, 4)], np.float64)
    parts = name.split(",")
    try:
        rgb = np.array([float(x) for x in parts], np.float64)
    except ValueError:
        rgb = None
    if rgb is None or rgb.shape != (3,) or not np.all((rgb >= 0) & (rgb <= 255)):
        raise ValueError(f"hand colour must be one of {', '.join(SKIN_TONES)} or R,G,B with each in 0..255, "
                         f"got {name!r}")
    return rgb


#: Skin colour for synthetic RGB frames (RGB; 222, 170, 138), inside the default YCrCb skin box when shaded.
SKIN_RGB = skin_colour("default")


def view_subset(n_views: int, total: int = 8) -> list[int]:
    """Indices of ``n_views`` cameras of a ``total``-camera ring, chosen as complementary as possible."""
    if not 1 <= n_views <= total:
        raise ValueError(f"n_views must be in [1, {total}], got {n_views}")
    if total == 8:
        return sorted(VIEW_ORDER_8[:n_views])
    return sorted(np.linspace(0, total, n_views, endpoint=False).astype(int).tolist())


class SceneRenderer:
    """Full-frame renders of one pose from every camera of a rig (all cameras one size).

    Needs Taichi initialized (:func:`taichand.init`)."""

    def __init__(self, model: HandModel, rig: CameraRig, settings=None, forearm: "Forearm | None" = None):
        from .objective import EdgeDetector, ObjectiveSettings
        from .render import TileRenderer

        sizes = {(c.width, c.height) for c in rig}
        if len(sizes) != 1:
            raise ValueError(f"SceneRenderer needs cameras of one size, got {sorted(sizes)}")
        (W, H), = sizes
        self.model, self.rig, self.forearm = model, rig, forearm
        self.renderer = TileRenderer(model, 1, len(rig), H, W)
        self.renderer.set_views(list(rig))
        self.edges = EdgeDetector(self.renderer, settings or ObjectiveSettings())
        self._last = None  # (pose (1, 27), the atlas of its last render)

    def render(self, pose):
        """The hand's atlas (one pose, every camera), with the forearm, when there is one,
        composited in (nearer surface wins; its pixels get primitive id -2). The same pose twice in
        a row (a frame's observations, then its RGB) is rendered once."""
        pose = np.asarray(pose, np.float64).reshape(1, -1)
        if self._last is not None and np.array_equal(self._last[0], pose):
            return self._last[1]
        self.renderer.set_poses(pose)
        self.renderer.render()
        buf = self._composite(pose[0], self.renderer.to_numpy())
        self._last = (pose, buf)
        return buf

    def _composite(self, pose, buf):
        if self.forearm is None:
            return buf
        kp = self.model.keypoints(np.asarray(pose, np.float64)[None])[0]
        depth, normal, prim = buf.depth.copy(), buf.normal.copy(), buf.primitive.copy()
        for v, cam in enumerate(self.rig):
            d, n = self.forearm.cast(cam, kp)
            arm = d < depth[0, v]
            depth[0, v][arm], normal[0, v][arm], prim[0, v][arm] = d[arm], n[arm], -2
        return buf._replace(depth=depth, normal=normal, primitive=prim, silhouette=prim != -1)

    def observations(self, pose) -> list[Observation]:
        """Skin = rendered silhouette, edges = rendered edges, their distance transform. With a
        forearm: the hand's edges where the arm does not cover them, plus the arm's outline."""
        buf = self.render(pose)
        edges = self.edges.edge_map()[0]
        if self.forearm is not None:
            import cv2

            cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
            for v in range(len(self.rig)):
                arm = (buf.primitive[0, v] == -2).astype(np.uint8)
                # the arm's outline: arm pixels with a 4-neighbour that is not arm (beyond the image counts as arm)
                outline = arm & (cv2.erode(arm, cross, borderType=cv2.BORDER_CONSTANT, borderValue=1) == 0)
                edges[v] = np.where(arm > 0, outline, edges[v])
        self.last_z = [z_along_axis(buf.depth[0, v], cam) for v, cam in enumerate(self.rig)]
        return [Observation(buf.silhouette[0, v].astype(np.uint8), edges[v], distance_transform(edges[v]))
                for v in range(len(self.rig))]

    def rgb(self, pose, background: Sequence[np.ndarray] | None = None, colour=SKIN_RGB) -> list[np.ndarray]:
        """Shaded hand of ``colour`` ((3,) RGB 0-255; :data:`SKIN_TONES` has others) over
        ``background`` images (default: :func:`backgrounds`)."""
        colour = np.asarray(colour, np.float64)
        buf = self.render(pose)
        bgs = background if background is not None else backgrounds(self.rig)
        out = []
        for v, cam in enumerate(self.rig):
            n_cam = buf.normal[0, v] @ cam.R.T  # world -> camera
            shade = np.clip(0.35 + 0.65 * np.clip(-n_cam[..., 2], 0, 1), 0, 1)[..., None]
            img = np.where(buf.silhouette[0, v][..., None], colour * shade, bgs[v])
            out.append(np.clip(img, 0, 255).astype(np.uint8))
        return out


@dataclass(frozen=True)
class Forearm:
    """A skin-coloured forearm for synthetic frames (the tracker's model has none, as in the
    paper): an elliptic cylinder ``width_mm`` across the palm's width and ``thickness_mm`` along
    its normal, ``length_mm`` long, starting ``overlap_mm`` inside the palm past the wrist
    (keypoint 0) and running away from the fingers along the palm's long axis (middle finger base
    -> wrist), rigid with the palm. Its wrist end is a flat cap; the far end lies outside any
    tile. Real data has an arm; ``apps.synth --forearm`` gives one to the tests. A real wrist
    bends, the palm's axis then no longer the arm's: ``flexion_deg`` bends the wrist about the
    palm's width axis (positive: the hand flexed towards its palm, so the arm leaves towards the
    back of the hand), ``deviation_deg`` about the palm's normal (positive: ulnar, the hand bent
    towards the little finger, the arm leaving towards the thumb's side); both 0 keep it in line."""

    length_mm: float = 250.0
    width_mm: float = 56.0
    thickness_mm: float = 36.0
    overlap_mm: float = 10.0
    flexion_deg: float = 0.0
    deviation_deg: float = 0.0

    def __post_init__(self):
        for name in ("length_mm", "width_mm", "thickness_mm", "overlap_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0) or (name != "overlap_mm" and v == 0):
                raise ValueError(f"Forearm.{name} must be a finite number > 0 (overlap >= 0), got {v!r}")
        for name in ("flexion_deg", "deviation_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and abs(v) <= 80):
                raise ValueError(f"Forearm.{name} must be a finite angle within +-80 degrees, got {v!r}")

    def frame(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(start (3,), axes (3, 3): rows across, along, thickness; world, unit) from the hand's
        (21, 3) world keypoints."""
        wrist, middle, index, little = keypoints[0], keypoints[9], keypoints[5], keypoints[17]
        along = wrist - middle
        along /= np.linalg.norm(along)
        across = little - index
        across -= along * (across @ along)
        across /= np.linalg.norm(across)
        back = np.cross(along, across)  # out of the back of the hand (a right hand)
        f, d = np.radians(self.flexion_deg), np.radians(self.deviation_deg)
        # Flexion turns (along, back) about the width axis, deviation (along, across) about the normal.
        along, back = np.cos(f) * along + np.sin(f) * back, np.cos(f) * back - np.sin(f) * along
        along, across = np.cos(d) * along - np.sin(d) * across, np.cos(d) * across + np.sin(d) * along
        return wrist - self.overlap_mm * along, np.stack([across, along, back])

    def cast(self, camera, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The forearm seen by ``camera``: ((H, W) distance along each pixel's ray, mm, inf where
        it is not; (H, W, 3) unit world normals facing the camera, 0 where it is not)."""
        H, W = camera.height, camera.width
        K_inv = np.linalg.inv(camera.K)
        pix = np.stack(list(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))) + [np.ones((H, W))], -1)
        d = (pix @ K_inv.T) @ camera.R  # camera -> world: R^T d, row-wise
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        start, axes = self.frame(keypoints)
        o = axes @ (camera.centre - start)  # camera centre in the forearm's frame
        dl = d @ axes.T
        a2, b2 = (0.5 * self.width_mm) ** 2, (0.5 * self.thickness_mm) ** 2
        A = dl[..., 0] ** 2 / a2 + dl[..., 2] ** 2 / b2
        B = 2.0 * (o[0] * dl[..., 0] / a2 + o[2] * dl[..., 2] / b2)
        C = o[0] ** 2 / a2 + o[2] ** 2 / b2 - 1.0
        disc = B * B - 4.0 * A * C
        best = np.full((H, W), np.inf)
        with np.errstate(invalid="ignore", divide="ignore"):
            sq = np.sqrt(np.maximum(disc, 0.0))
            for sign in (-1.0, 1.0):
                t = (-B + sign * sq) / (2.0 * A)
                u = o[1] + t * dl[..., 1]
                ok = (disc >= 0) & (A > 0) & (t > 0) & (u >= 0) & (u <= self.length_mm) & (t < best)
                best = np.where(ok, t, best)
            t = -o[1] / dl[..., 1]  # the wrist cap, u = 0
            x, z = o[0] + t * dl[..., 0], o[2] + t * dl[..., 2]
            cap = np.isfinite(t) & (t > 0) & (x * x / a2 + z * z / b2 <= 1.0) & (t < best)
        best = np.where(cap, t, best)
        hit = np.isfinite(best)
        p = o + np.where(hit, best, 0.0)[..., None] * dl  # hit points, forearm frame
        n_local = np.stack([p[..., 0] / a2, np.zeros((H, W)), p[..., 2] / b2], -1)
        n_local[cap] = (0.0, -1.0, 0.0)
        n = n_local @ axes
        n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-30)
        n = np.where(((n * d).sum(-1) > 0)[..., None], -n, n)
        n[~hit] = 0.0
        return best.astype(np.float32), n.astype(np.float32)


@dataclass(frozen=True)
class DepthSensor:
    """The synthetic depth camera (docs/design.md, "Synthetic depth"), registered to the colour
    camera it belongs to (same K, same pixels).

    Scene: the hand in front of a plane ``wall_mm`` behind the hand's median depth, tilted so its
    depth grows by ``wall_slope`` mm per image row (a wall leaning back, or a table top).
    Noise: Gaussian with sigma = noise_k z^2 (z in mm), the structured-light / stereo law
    (Khoshelham & Elberink 2012 measured about 1.4e-6 / mm for the Kinect; 1.5 mm at 1 m);
    ``noise_scale`` multiplies it (0 = noise-free). Quantization: ``quantum_mm`` (1 mm, the unit
    of the 16-bit PNGs). Dropouts: pixels within ``border_px`` of a depth jump above
    ``border_jump_mm`` (the hand's silhouette, fingers over the palm) vanish with probability
    ``border_dropout``; elsewhere small holes cover ``random_dropout`` of the image. Beyond
    ``max_range_mm`` nothing is measured. Dropouts follow ``noise_scale`` (off when it is 0).

    Artefacts of real sensors, all off by default (so the datasets of docs/results.md stay as they
    were), each on whatever ``noise_scale`` is: ``fattening_px``: the nearer side of every depth
    jump grows outwards by that many pixels (a stereo matcher's window straddling the jump, as a
    RealSense's depth does); ``flying``: the probability that a pixel beside a jump, not dropped,
    measures a depth between the two sides instead (uniform between the 3 x 3 neighbourhood's
    nearest and farthest: a time-of-flight pixel that sees both); ``shift_px`` (dx, dy): the depth
    map lies that many whole pixels right / down of the colour image it should be registered to
    (an extrinsic calibration off by a little), the uncovered border unmeasured.
    """

    wall_mm: float = 250.0
    wall_slope: float = 0.5
    noise_k: float = 1.5e-6
    noise_scale: float = 1.0
    quantum_mm: float = 1.0
    border_px: int = 1
    border_jump_mm: float = 30.0
    border_dropout: float = 0.6
    random_dropout: float = 0.01
    max_range_mm: float = 4000.0
    fattening_px: int = 0
    flying: float = 0.0
    shift_px: tuple = (0, 0)

    def __post_init__(self):
        for name in ("wall_mm", "noise_k", "noise_scale", "quantum_mm", "border_jump_mm", "max_range_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"DepthSensor.{name} must be a finite number >= 0, got {v!r}")
        if not P.is_whole(self.fattening_px):
            raise ValueError(f"DepthSensor.fattening_px must be a whole number >= 0, got {self.fattening_px!r}")
        if len(self.shift_px) != 2 or not all(P.is_whole(d, None) for d in self.shift_px):
            raise ValueError(f"DepthSensor.shift_px must be two whole numbers (dx, dy), got {self.shift_px!r}")
        for name in ("border_dropout", "random_dropout", "flying"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"DepthSensor.{name} must be in [0, 1], got {getattr(self, name)!r}")

    def measure(self, hand_z: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W) z of the hand (mm, inf where the hand is not) -> the sensor's (H, W) uint16 mm,
        0 = no measurement."""
        import cv2

        hand = np.isfinite(hand_z)
        H, W = hand_z.shape
        base = float(np.median(hand_z[hand])) if hand.any() else 600.0
        wall = base + self.wall_mm + self.wall_slope * (np.arange(H)[:, None] - H / 2.0)
        z = np.where(hand, hand_z, np.broadcast_to(wall, (H, W))).astype(np.float64)
        if self.fattening_px > 0:  # the nearer side of a jump spreads over the farther
            k = 2 * int(self.fattening_px) + 1
            near = cv2.erode(z.astype(np.float32), np.ones((k, k), np.uint8)).astype(np.float64)
            z = np.where(near < z - self.border_jump_mm, near, z)
        if self.noise_scale > 0:
            z = z + rng.normal(size=z.shape) * (self.noise_scale * self.noise_k) * z * z
        q = max(self.quantum_mm, 1e-6)
        out = np.round(z / q) * q
        jump = np.zeros((H, W), bool)
        if self.noise_scale > 0 or self.flying > 0:
            for axis in (0, 1):
                d = np.abs(np.diff(z, axis=axis)) > self.border_jump_mm
                if axis == 0:
                    jump[1:] |= d
                    jump[:-1] |= d
                else:
                    jump[:, 1:] |= d
                    jump[:, :-1] |= d
            if self.border_px > 1:
                jump = cv2.dilate(jump.astype(np.uint8), np.ones((2 * self.border_px - 1,) * 2, np.uint8)) > 0
        if self.flying > 0:  # between the two sides; drawn before the dropouts, which win
            zf = z.astype(np.float32)
            lo = cv2.erode(zf, np.ones((3, 3), np.uint8)).astype(np.float64)
            hi = cv2.dilate(zf, np.ones((3, 3), np.uint8)).astype(np.float64)
            fly = jump & (rng.uniform(size=(H, W)) < self.flying)
            out[fly] = np.round((lo + rng.uniform(size=(H, W)) * (hi - lo))[fly] / q) * q
        out[(out <= 0) | (out > self.max_range_mm)] = 0
        if self.noise_scale > 0:
            out[jump & (rng.uniform(size=(H, W)) < self.border_dropout)] = 0
            if self.random_dropout > 0:  # holes of a few pixels, not salt: seeds dilated by 3 x 3
                seeds = rng.uniform(size=(H, W)) < self.random_dropout / 9.0
                out[cv2.dilate(seeds.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0] = 0
        dx, dy = (int(d) for d in self.shift_px)
        if dx or dy:  # misregistered: the map moves, the uncovered border has no measurement
            out = shift_map(out, dx, dy)
        return np.clip(out, 0, 65535).astype(np.uint16)


class LensDistortion:
    """What a camera with lens distortion records of frames rendered through an ideal pinhole
    (same K, R, t; ``camera.dist`` = k1, k2, p1, p2, k3, OpenCV's model): each distorted pixel
    takes the ideal frame at the ideal pixel it shows, found by inverting the distortion (a
    fixed-point iteration, to 0.01 px). The ideal frame is ``source``'s: by default the camera
    itself without distortion, or one grown by :meth:`padding` (same focal lengths), so that a
    barrel lens's wider view is rendered too. Pixels whose ideal point lies outside the ideal
    frame, or that no ideal point distorts onto (a polynomial folding back beyond its calibrated
    field), get 0 (for a depth map: no measurement); coefficients that fold more than 5 % of the
    image raise ValueError. ``apps.synth --lens-distortion`` writes such frames with the
    coefficients in calibration.json, which the tracker then undistorts
    (:class:`taichand.cues.Undistorter`)."""

    def __init__(self, camera: Camera, iterations: int = 30, source: Camera | None = None):
        import cv2

        self.camera = camera
        self.source = source or camera  # the ideal frames' camera: same focal lengths, maybe a wider image
        H, W = camera.height, camera.width
        K = camera.K
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        xd, yd = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
        k1, k2, p1, p2, k3 = (float(c) for c in camera.dist)
        x, y = xd.copy(), yd.copy()
        for _ in range(int(iterations)):  # x_u = (x_d - tangential(x_u)) / radial(x_u)
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = (xd - dx) / radial, (yd - dy) / radial
        r2 = x * x + y * y  # how far distorting the found points lands from the pixels, px
        radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
        ex = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) - xd
        ey = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y - yd
        with np.errstate(invalid="ignore", over="ignore"):
            # Pixels no ideal point distorts onto: a polynomial fitted inside the calibrated field
            # folds back beyond it (often in the corners); they record nothing.
            folded = ~(np.hypot(ex * K[0, 0], ey * K[1, 1]) <= 0.01)
        self.folded = folded  # (H, W) bool
        self.folded_share = float(folded.mean())
        if self.folded_share > 0.05:
            raise ValueError(f"camera {camera.name!r}: the lens distortion {np.round(camera.dist, 4).tolist()} maps no "
                             f"ideal point onto {100 * self.folded_share:.0f} % of its {W} x {H} image (at most 5 % "
                             "allowed): its coefficients fold the image")
        Ks = self.source.K
        self.map_x = np.where(folded, -1.0, Ks[0, 0] * x + Ks[0, 2]).astype(np.float32)
        self.map_y = np.where(folded, -1.0, Ks[1, 1] * y + Ks[1, 2]).astype(np.float32)
        self._cv2 = cv2

    def padding(self) -> tuple[int, int]:
        """(px, py): how many pixels the ideal image must grow by on each side for every recorded
        pixel to show it (a barrel lens sees beyond the ideal pinhole's frame)."""
        ok = ~self.folded
        W, H = self.source.width, self.source.height
        px = max(0.0, -float(self.map_x[ok].min()), float(self.map_x[ok].max()) - (W - 1))
        py = max(0.0, -float(self.map_y[ok].min()), float(self.map_y[ok].max()) - (H - 1))
        return tuple(int(np.ceil(p)) + 2 if p > 0 else 0 for p in (px, py))  # 2 px to spare when it grows

    def __call__(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """An (H, W[, C]) ideal frame (the source camera's size) -> the distorted one (linear interpolation, or nearest for
        masks, edge maps and depth, so that no value mixes a measurement with a hole)."""
        cv2 = self._cv2
        return cv2.remap(image, self.map_x, self.map_y, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def degrade_rgb(image: np.ndarray, rng: np.random.Generator, noise_sigma: float = 0.0,
                jpeg_quality: int | None = None) -> np.ndarray:
    """A colour camera's artefacts on an (H, W, 3) uint8 RGB frame: Gaussian noise of
    ``noise_sigma`` grey levels per pixel and channel, then JPEG compression at ``jpeg_quality``
    (1-100; None: none), as a webcam's stream would have. Returns a new uint8 frame."""
    import cv2

    if not (np.isfinite(noise_sigma) and noise_sigma >= 0):
        raise ValueError(f"RGB noise sigma must be a finite number >= 0, got {noise_sigma!r}")
    if jpeg_quality is not None and not 1 <= int(jpeg_quality) <= 100:
        raise ValueError(f"JPEG quality must be in 1..100, got {jpeg_quality!r}")
    out = np.asarray(image, np.float64)
    if noise_sigma > 0:
        out = out + rng.normal(scale=noise_sigma, size=out.shape)
    out = np.clip(np.round(out), 0, 255).astype(np.uint8)
    if jpeg_quality is not None:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


def backgrounds(rig: CameraRig, seed: int = 0) -> list[np.ndarray]:
    """Textured, non-skin backgrounds (smooth blue-grey noise), one per camera."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for cam in rig:
        noise = rng.uniform(0, 1, (max(cam.height // 16, 2), max(cam.width // 16, 2), 3))
        noise = cv2.resize(noise, (cam.width, cam.height), interpolation=cv2.INTER_CUBIC)
        base = np.array([70.0, 95.0, 120.0])
        out.append(np.clip(base + 40.0 * (noise - 0.5), 0, 255))
    return out


# ----------------------------------------------------------------------------- motion
def _smooth(t: float) -> float:
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(t, 0.0, 1.0))


def _slerp(q0: np.ndarray, q1: np.ndarray, t: float) -> np.ndarray:
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + t * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - t) * th) * q0 + np.sin(t * th) * q1) / np.sin(th)


def _fingers(thumb=(0.0, 0.0, 0.0, 0.0), index=(0.0, 0.0, 0.0, 0.0), middle=(0.0, 0.0, 0.0, 0.0),
             ring=(0.0, 0.0, 0.0, 0.0), little=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    return np.array(list(thumb) + list(index) + list(middle) + list(ring) + list(little), float)


def _key(frame, t=(0, 0, 0), rot=((1, 0, 0), 0.0), fingers=None):
    q = P.quat_from_axis_angle(rot[0], rot[1])
    return frame, np.asarray(t, float), q, (fingers if fingers is not None else _fingers())


_RELAXED = _fingers((0.1, 0.1, 0.15, 0.1), (0.15, 0.05, 0.2, 0.1), (0.15, 0.0, 0.2, 0.1),
                    (0.2, -0.05, 0.25, 0.15), (0.25, -0.1, 0.3, 0.15))
_SPREAD = _fingers((-0.2, 0.6, 0.0, 0.0), (0.0, 0.3, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0),
                   (0.0, -0.25, 0.0, 0.0), (0.0, -0.32, 0.0, 0.0))
_POINT = _fingers((0.6, 0.2, 0.6, 0.6), (0.05, 0.0, 0.1, 0.05), (1.3, 0.0, 1.5, 0.9),
                  (1.3, 0.0, 1.5, 0.9), (1.3, 0.0, 1.5, 0.9))
_WAVE_F = _fingers((0.3, 0.3, 0.4, 0.3), (0.9, 0.1, 1.0, 0.6), (0.2, 0.0, 0.3, 0.2),
                   (0.9, 0.0, 1.0, 0.6), (0.2, -0.1, 0.3, 0.2))
_GRASP = _fingers((0.5, 0.5, 0.5, 0.5), (0.9, 0.05, 1.0, 0.6), (0.95, 0.0, 1.05, 0.65),
                  (1.0, -0.05, 1.1, 0.7), (1.05, -0.1, 1.15, 0.7))
_FIST = _fingers((0.7, 0.3, 0.8, 0.9), (1.5, 0.0, 1.7, 1.1), (1.5, 0.0, 1.7, 1.1),
                 (1.5, 0.0, 1.7, 1.1), (1.5, 0.0, 1.7, 1.1))

#: Keyframes of the 360-frame motion: waving (simple) -> counting / spreading -> turning the
#: palm -> closing into a cylindrical grasp and a fist (complex).
_KEYFRAMES = [
    _key(0, (0, 0, 0), ((0, 1, 0), 0.0), _RELAXED),
    _key(30, (10, 0, 0), ((0, 1, 0), 0.55), _RELAXED),
    _key(60, (-10, 0, 5), ((0, 1, 0), -0.55), _RELAXED),
    _key(90, (0, 5, 0), ((1, 0, 0), 0.3), _SPREAD),
    _key(120, (0, 0, 0), ((0, 0, 1), 0.4), _POINT),
    _key(150, (5, -5, 5), ((0, 0, 1), -0.3), _WAVE_F),
    _key(180, (0, 0, 0), ((1, 0, 0), -0.3), _SPREAD),
    _key(210, (10, 10, 0), ((0, 1, 0), 1.1), _RELAXED),
    _key(240, (0, 0, 10), ((0, 1, 0), 2.0), _GRASP),
    _key(270, (-10, 0, 0), ((1, 1, 0), 0.8), _GRASP),
    _key(300, (0, 10, 0), ((0, 1, 0), 0.4), _FIST),
    _key(330, (5, 0, -5), ((1, 0, 0), 0.5), _GRASP),
    _key(359, (0, 0, 0), ((0, 0, 1), 0.3), _RELAXED),
]


MOTION_FRAMES = 360


def motion(num_frames: int = MOTION_FRAMES, seed: int = 0, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(num_frames, 27) ground-truth poses: the first ``num_frames`` frames of the 360-frame
    keyframed motion (played back and forth beyond 360), with small seeded variations of the
    keyframes (seed 0 = the canonical sequence)."""
    if int(num_frames) < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    rng = np.random.default_rng(seed)
    keys = []
    for f, t, q, fing in _KEYFRAMES:
        if seed:
            t = t + rng.normal(0, 5, 3)
            q = P.quat_multiply(P.quat_from_axis_angle(rng.normal(size=3), rng.normal(0, 0.1)), q)
            fing = fing + rng.normal(0, 0.05, 20)
        keys.append((f / 359.0, t, q, fing))
    out = np.zeros((int(num_frames), P.NUM_PARAMS))
    for n in range(int(num_frames)):
        m = n % (2 * (MOTION_FRAMES - 1))
        u = (m if m < MOTION_FRAMES else 2 * (MOTION_FRAMES - 1) - m) / (MOTION_FRAMES - 1)
        k = min(np.searchsorted([k[0] for k in keys], u, side="right") - 1, len(keys) - 2)
        (u0, t0, q0, f0), (u1, t1, q1, f1) = keys[k], keys[k + 1]
        s = _smooth((u - u0) / (u1 - u0))
        out[n, :3] = np.asarray(centre) + t0 + s * (t1 - t0)
        out[n, 3:7] = _slerp(q0, q1, s)
        out[n, 7:] = f0 + s * (f1 - f0)
    out[:, 7:] = np.clip(out[:, 7:], P.LOWER[7:], P.UPPER[7:])
    return out


#: The hand renderers of :class:`SyntheticSequence` (``apps.synth --renderer``).
RENDERERS = ("quadrics", "capsules")


class SyntheticFrame(NamedTuple):
    index: int
    pose: np.ndarray
    observations: list


@dataclass
class SyntheticSequence:
    """Ground truth + rendered observations, produced frame by frame (as they would arrive live).

    Args:
        rig: the cameras (default: the paper's 8-camera ring, 320x240).
        num_frames: length (360 in the paper).
        noise: fraction of skin-map pixels flipped (edges: a third of it); 0 = clean.
        seed: motion variation and noise seed.
        depth: the depth sensor of the cameras that have one (None: colour only).
        depth_views: which cameras (indices into the rig) have depth; None = all, when ``depth``.
        forearm: a :class:`Forearm` in every frame (None: the hand alone, as in the paper).
        speed: every speed-th pose of the motion (2: the same motion in half the frames, each
            frame's change twice as large; a faster hand or a slower camera).
        sweep: (amplitude mm, period frames) or None: the hand also travels, along world x by
            amplitude x sin(2 pi n / period) and along world z by half of it at twice the
            frequency (a figure of eight, so every camera sees it move across and in depth; the
            keyframed motion itself moves the palm at most 1.1 mm per frame, a real hand 10-30).
        renderer: "quadrics" (the tracker's own model draws the hand) or "capsules" (another
            hand's geometry on the same keypoints: :mod:`taichand.capsules`).
        capsule_hand: the capsule geometry (default :class:`taichand.capsules.CapsuleHand`).
    """

    model: HandModel
    rig: CameraRig
    num_frames: int = 360
    noise: float = 0.0
    seed: int = 0
    depth: DepthSensor | None = None
    depth_views: tuple | None = None
    forearm: Forearm | None = None
    speed: int = 1
    sweep: tuple | None = None
    renderer: str = "quadrics"
    capsule_hand: "object | None" = None

    def __post_init__(self):
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {', '.join(RENDERERS)}, got {self.renderer!r}")
        if not P.is_whole(self.speed, 1):
            raise ValueError(f"speed must be a whole number >= 1, got {self.speed!r}")
        if not P.is_whole(self.seed, 0):
            raise ValueError(f"seed must be a whole number >= 0, got {self.seed!r}")
        self.poses = motion(self.num_frames * int(self.speed), self.seed)[::int(self.speed)]
        if self.sweep is not None:
            amplitude, period = (float(x) for x in self.sweep)
            if not (math.isfinite(amplitude) and amplitude >= 0 and math.isfinite(period) and period >= 2):
                raise ValueError(f"sweep must be (amplitude mm >= 0, period frames >= 2), got {self.sweep!r}")
            w = 2.0 * math.pi * np.arange(self.num_frames) / period
            self.poses[:, 0] += amplitude * np.sin(w)
            self.poses[:, 2] += 0.5 * amplitude * np.sin(2.0 * w)
        self._scene = None

    @property
    def scene(self) -> SceneRenderer:
        if self._scene is None and self.renderer == "capsules":
            from .capsules import CapsuleScene

            self._scene = CapsuleScene(self.model, self.rig, self.capsule_hand, forearm=self.forearm)
        elif self._scene is None:
            self._scene = SceneRenderer(self.model, self.rig, forearm=self.forearm)
        return self._scene

    def __len__(self) -> int:
        return self.num_frames

    def frame(self, n: int) -> SyntheticFrame:
        obs = self.scene.observations(self.poses[n])
        if self.noise > 0:
            rng = np.random.default_rng([self.seed, n])
            obs = [noisy_observation(o, self.noise, rng) for o in obs]
        if self.depth is not None:
            views = range(len(self.rig)) if self.depth_views is None else self.depth_views
            rng = np.random.default_rng([self.seed, n, 7])
            obs = [o._replace(depth=self.depth.measure(self.scene.last_z[v], rng).astype(np.float32)) if v in views else o
                   for v, o in enumerate(obs)]
        return SyntheticFrame(n, self.poses[n], obs)

    def __iter__(self):
        for n in range(self.num_frames):
            yield self.frame(n)


def default_rig(n_views: int = 8, width: int = 320, height: int = 240) -> CameraRig:
    """The paper-like rig: an 8-camera ring at 650 mm, subset to ``n_views`` complementary views."""
    return CameraRig.ring(8, radius=650.0, width=width, height=height).subset(view_subset(n_views))


def stereo_pair_rig(baseline_mm: float = 120.0, distance_mm: float = 600.0, width: int = 320, height: int = 240,
                    fov_deg: float = 40.0) -> CameraRig:
    """Two cameras ``baseline_mm`` apart, ``distance_mm`` above the hand's rest position, both
    facing the back of the hand (+z in the model frame) with parallel optical axes: the
    short-baseline pair a desk rig gives, where most of the hand is seen from one side."""
    if not (baseline_mm > 0 and distance_mm > 0):
        raise ValueError(f"a stereo pair needs baseline_mm > 0 and distance_mm > 0, got {baseline_mm}, {distance_mm}")
    target = np.array([0.0, 40.0, 0.0])  # the palm's middle at rest
    cams = []
    for i, side in enumerate((-0.5, 0.5)):
        pos = target + np.array([side * baseline_mm, 0.0, distance_mm])
        cams.append(Camera.look_at(f"cam{i}", pos, pos - [0.0, 0.0, distance_mm], width, height, fov_deg,
                                   up=(0.0, 1.0, 0.0)))
    return CameraRig(cams)


def kinect_rig(distance_mm: float = 650.0, azimuth_deg: float = 0.0, elevation_deg: float = 25.0) -> CameraRig:
    """One 640 x 480 camera with a Kinect v1's colour intrinsics (fx = fy = 525 px, about 62
    degrees across) ``distance_mm`` from the hand, placed like the ring's camera 0 by default."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    pos = distance_mm * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    cam = Camera.look_at("cam0", pos, (0.0, 0.0, 0.0), 640, 480)
    K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
    return CameraRig([Camera(cam.name, 640, 480, K, cam.R, cam.t)])


#: The rigs ``apps.synth --rig`` names (besides a calibration.json file).
RIG_PRESETS = ("ring", "pair", "kinect")
