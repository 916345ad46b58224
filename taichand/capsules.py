"""A second hand renderer, independent of the tracker's quadrics, for data the tracker's model did
not draw.

Every figure from :class:`taichand.synth.SceneRenderer` is a hand drawn by the very primitives the
tracker fits, so a perfect pose renders a perfect match. A real hand, or another renderer's hand,
never does. Here the hand is a union of capsules (spheres swept along segments) placed on the same
21 keypoints: one capsule per phalanx, of constant radius (the tracker's fingers are cones with
joint spheres), a palm made of capsules between the wrist and the knuckles, flatter and rounded at
its edges (the tracker's is an elliptic cylinder with ellipsoid caps), and a thenar bulge over the
thumb's metacarpal (which the tracker's model leaves empty). Each finger's flesh ends at its tip
keypoint, as the tracker's does, so the errors against those keypoints stay comparable.

Pure numpy, one frame at a time: each capsule is ray cast only over its projected bounding box.
:class:`CapsuleScene` has :class:`taichand.synth.SceneRenderer`'s interface (``observations``,
``last_z``, ``rgb``), so :class:`taichand.synth.SyntheticSequence` and ``apps.synth --renderer
capsules`` write its frames through the same sensor model, backgrounds and writer.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .camera import CameraRig, z_along_axis
from .cues import Observation, distance_transform
from .hand import HandModel
from .pose import is_whole

#: (thumb..little) radii of the three phalanges, mm: thumb metacarpal-proximal-distal skipped for
#: the thenar (below), so its rows are proximal, distal and unused. Rounded from finger breadths
#: at the proximal, middle and distal phalanges of adult hands (about 20 / 18 / 16 mm for the
#: middle finger; Greiner 1991, ANSUR hand dimensions).
CAPSULE_RADII = ((10.5, 9.0, 0.0), (9.8, 8.6, 7.6), (10.2, 9.0, 7.9), (9.6, 8.4, 7.4), (8.6, 7.6, 6.8))


@dataclass(frozen=True)
class CapsuleHand:
    """Geometry of the capsule hand (mm), placed on a :class:`HandModel`'s keypoints.

    palm_radius_mm: half the palm's thickness (the tracker's default palm is 30 mm thick).
    wrist_half_width_mm: half the width across the wrist end of the palm.
    thenar_radius_mm: the bulge over the thumb's metacarpal (thumb CMC -> MCP).
    radius_scale: multiplies every finger radius.
    palm_fan: capsules fanned across the palm (13: 4.8 mm apart at the knuckles).
    """

    palm_radius_mm: float = 12.5
    wrist_half_width_mm: float = 27.0
    thenar_radius_mm: float = 13.0
    radius_scale: float = 1.0
    palm_fan: int = 13

    def __post_init__(self):
        for name in ("palm_radius_mm", "wrist_half_width_mm", "thenar_radius_mm", "radius_scale"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"CapsuleHand.{name} must be a finite number > 0, got {v!r}")
        if not is_whole(self.palm_fan, 2):
            raise ValueError(f"CapsuleHand.palm_fan must be a whole number >= 2, got {self.palm_fan!r}")

    def capsules(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(21, 3) world keypoints (MediaPipe order) -> capsule starts (N, 3), ends (N, 3), radii (N,)."""
        kp = np.asarray(keypoints, np.float64)
        if kp.shape != (21, 3):
            raise ValueError(f"keypoints must be (21, 3), got {kp.shape}")
        a, b, r = [], [], []

        def add(p, q, rad):
            a.append(p)
            b.append(q)
            r.append(rad)

        wrist = kp[0]
        across = kp[17] - kp[5]  # index MCP -> little MCP
        across /= max(np.linalg.norm(across), 1e-9)
        pr, hw = self.palm_radius_mm, self.wrist_half_width_mm - self.palm_radius_mm
        # Palm: palm_fan capsules of one radius fanned from the wrist bar to the knuckle line
        # (through the four finger MCPs), so the slab is flat on both faces with a rounded rim, and
        # at the creases between neighbours (4.8 mm apart at the knuckles, closer towards the
        # wrist) the normal turns by about 11 degrees each side: too little for Canny to see seams.
        w_radial, w_ulnar = wrist - hw * across, wrist + hw * across
        knuckles = kp[[5, 9, 13, 17]]
        add(w_radial, w_ulnar, pr)
        for k in range(3):
            add(knuckles[k], knuckles[k + 1], pr)
        for u in np.linspace(0.0, 1.0, self.palm_fan):
            x = 3.0 * u
            k = min(int(x), 2)
            add(w_radial + u * (w_ulnar - w_radial), knuckles[k] + (x - k) * (knuckles[k + 1] - knuckles[k]), pr)
        add(kp[1], kp[2], self.thenar_radius_mm)  # thenar eminence over the thumb's metacarpal
        add(kp[1], w_radial, self.thenar_radius_mm)
        s = self.radius_scale
        for f in range(5):
            j = 1 + 4 * f  # thumb: CMC, MCP, IP, tip; the others: MCP, PIP, DIP, tip
            joints = kp[j + 1:j + 4] if f == 0 else kp[j:j + 4]
            radii = CAPSULE_RADII[f]
            for k in range(len(joints) - 1):
                p, q, rad = joints[k], joints[k + 1], radii[k] * s
                if k == len(joints) - 2:  # the flesh ends at the tip keypoint
                    d = q - p
                    n = np.linalg.norm(d)
                    q = p + d * max(n - rad, 1e-3) / max(n, 1e-9)
                add(p, q, rad)
        return np.array(a), np.array(b), np.array(r)


def _cast_capsule(origin, dirs, a, b, r):
    """Ray-capsule intersection (the finite cylinder's closed form, as in I. Quilez's capsule
    intersector, and both end spheres): ``dirs``
    (M, 3) unit rays from ``origin`` -> (M,) distance along each ray to the first hit (inf: none)
    and (M, 3) unit outward normals there."""
    ba, oa = b - a, origin - a
    baba, baoa, oaoa = ba @ ba, ba @ oa, oa @ oa
    bard, rdoa = dirs @ ba, dirs @ oa
    A = baba - bard * bard
    B = baba * rdoa - baoa * bard
    C = baba * oaoa - baoa * baoa - r * r * baba
    h = B * B - A * C
    t = np.full(len(dirs), np.inf)
    with np.errstate(invalid="ignore", divide="ignore"):
        sq = np.sqrt(np.maximum(h, 0.0))
        tb = (-B - sq) / A
        y = baoa + tb * bard
        body = (h >= 0) & (A > 1e-12) & (y > 0) & (y < baba) & (tb > 0)
        t = np.where(body, tb, t)
        # The end spheres, nearest first hit of the union wins (a ray along the axis, A = 0, meets
        # only a sphere; the end discs lie inside the spheres, so no ray enters through them).
        for end in (a, b):
            oc = origin - end
            bc = dirs @ oc
            hc = bc * bc - (oc @ oc - r * r)
            tc = -bc - np.sqrt(np.maximum(hc, 0.0))
            cap = (hc >= 0) & (tc > 0) & (tc < t)
            t = np.where(cap, tc, t)
    hit = np.isfinite(t)
    p = origin + np.where(hit, t, 0.0)[:, None] * dirs
    u = np.clip(((p - a) @ ba) / max(baba, 1e-12), 0.0, 1.0)
    n = p - (a + u[:, None] * ba)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return t, n


class CapsuleScene:
    """Full-frame renders of the capsule hand (and an optional :class:`taichand.synth.Forearm`)
    from every camera of a rig, with :class:`taichand.synth.SceneRenderer`'s interface.

    Args:
        model: gives the keypoints (its shape and side); its quadrics are not drawn.
        rig: the cameras (ideal pinholes; their distortion is not applied, as in SceneRenderer).
        hand: the capsule geometry.
        forearm: composited in, nearer surface wins.
        edge_depth_mm: an edge pixel is on the silhouette's outline, or beside a depth jump of
            more than this along the ray between two hand pixels (a finger over the palm).
    """

    def __init__(self, model: HandModel, rig: CameraRig, hand: CapsuleHand | None = None, forearm=None,
                 edge_depth_mm: float = 10.0):
        self.model, self.rig, self.hand, self.forearm = model, rig, hand or CapsuleHand(), forearm
        self.edge_depth_mm = float(edge_depth_mm)
        self._rays = []
        for cam in rig:
            H, W = cam.height, cam.width
            pix = np.stack(list(np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)))
                           + [np.ones((H, W))], -1)
            d = (pix @ np.linalg.inv(cam.K).T) @ cam.R  # camera -> world, row-wise R^T d
            self._rays.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
        self._last = None
        self.last_z: list[np.ndarray] = []

    def render(self, pose) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per camera: ((H, W) distance along each pixel's ray, mm, inf where empty; (H, W, 3)
        unit world normals, 0 where empty). The same pose twice in a row is rendered once."""
        pose = np.asarray(pose, np.float64).reshape(-1)
        if self._last is not None and np.array_equal(self._last[0], pose):
            return self._last[1]
        kp = self.model.keypoints(pose[None])[0]
        A, B, R = self.hand.capsules(kp)
        out = []
        for cam, rays in zip(self.rig, self._rays):
            H, W = cam.height, cam.width
            depth = np.full((H, W), np.inf)
            normal = np.zeros((H, W, 3))
            origin = cam.centre
            for a, b, r in zip(A, B, R):
                box = self._box(cam, a, b, r)
                if box is None:
                    continue
                x0, y0, x1, y1 = box
                d = rays[y0:y1, x0:x1].reshape(-1, 3)
                t, n = _cast_capsule(origin, d, a, b, r)
                cur = depth[y0:y1, x0:x1].reshape(-1)
                win = t < cur
                if win.any():
                    cur[win] = t[win]
                    nn = normal[y0:y1, x0:x1].reshape(-1, 3)
                    nn[win] = n[win]
                    depth[y0:y1, x0:x1] = cur.reshape(y1 - y0, x1 - x0)
                    normal[y0:y1, x0:x1] = nn.reshape(y1 - y0, x1 - x0, 3)
            if self.forearm is not None:
                da, na = self.forearm.cast(cam, kp)
                arm = da < depth
                depth[arm], normal[arm] = da[arm], na[arm]
            out.append((depth, normal))
        self._last = (pose, out)
        return out

    @staticmethod
    def _box(cam, a, b, r):
        """Pixel box (x0, y0, x1, y1) holding the capsule's image, or None when it is not in view."""
        lo, hi = np.minimum(a, b) - r, np.maximum(a, b) + r
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        pc = cam.points_in_camera(corners)
        if np.any(pc[:, 2] <= 1.0):  # reaching behind the camera: the whole image
            return 0, 0, cam.width, cam.height
        uv = (pc @ cam.K.T)[:, :2] / pc[:, 2:3]
        x0, y0 = np.floor(uv.min(0)).astype(int) - 1
        x1, y1 = np.ceil(uv.max(0)).astype(int) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, cam.width), min(y1, cam.height)
        return None if x0 >= x1 or y0 >= y1 else (x0, y0, x1, y1)

    def _edges(self, depth: np.ndarray) -> np.ndarray:
        hand = np.isfinite(depth)
        e = np.zeros(depth.shape, bool)
        for axis in (0, 1):
            for s in (1, -1):
                nb = np.roll(depth, s, axis=axis)
                nb_hand = np.roll(hand, s, axis=axis)
                # beyond the image counts as more of the same
                if axis == 0:
                    edge_row = 0 if s == 1 else -1
                    nb[edge_row], nb_hand[edge_row] = depth[edge_row], hand[edge_row]
                else:
                    edge_col = 0 if s == 1 else -1
                    nb[:, edge_col], nb_hand[:, edge_col] = depth[:, edge_col], hand[:, edge_col]
                e |= hand & ~nb_hand
                with np.errstate(invalid="ignore"):
                    e |= hand & nb_hand & (nb < depth - self.edge_depth_mm)
        return e

    def observations(self, pose) -> list[Observation]:
        """Skin = the silhouette (hand and arm), edges = its outline and depth jumps, their distance
        transform; ``last_z`` becomes each camera's z along its axis (inf where empty)."""
        frames = self.render(pose)
        out, self.last_z = [], []
        for cam, (depth, _) in zip(self.rig, frames):
            edges = self._edges(depth).astype(np.uint8)
            out.append(Observation(np.isfinite(depth).astype(np.uint8), edges, distance_transform(edges)))
            self.last_z.append(z_along_axis(depth, cam))
        return out

    def rgb(self, pose, background: Sequence[np.ndarray] | None = None, colour=None) -> list[np.ndarray]:
        """Shaded hand of ``colour`` ((3,) RGB 0-255; default the synthetic skin) over
        ``background`` images: diffuse light from above the camera (not the headlight of
        SceneRenderer), so the shading differs from the tracker's renderer too."""
        from .synth import SKIN_RGB, backgrounds

        colour = np.asarray(SKIN_RGB if colour is None else colour, np.float64)
        frames = self.render(pose)
        bgs = background if background is not None else backgrounds(self.rig)
        out = []
        for cam, (depth, normal), bg in zip(self.rig, frames, bgs):
            light = cam.R.T @ np.array([0.0, -0.5, -1.0])  # towards the camera, from above it
            light /= np.linalg.norm(light)
            shade = np.clip(0.4 + 0.6 * np.clip(normal @ light, 0, 1), 0, 1)[..., None]
            img = np.where(np.isfinite(depth)[..., None], colour * shade, bg)
            out.append(np.clip(img, 0, 255).astype(np.uint8))
        return out
