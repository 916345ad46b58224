"""The paper's quadric hand model (Sec. 2.2) and its forward kinematics.

Two base primitives exist: the unit sphere (x^2 + y^2 + z^2 <= 1) and the unit truncated cylinder
(x^2 + y^2 <= 1, 0 <= z <= 1, both caps closed). Every part is ``T = Tk . Ts`` (Eq. 2) with Ts of
Eq. 1, whose ``e`` turns the cylinder into a cone of radius ratio e.

Hand frame: origin at the palm centre, +y from the wrist toward the middle finger, +z out of the
back of the hand, x = y cross z (a right hand's thumb lies toward -x). Rest pose = flat open hand.
Flexion turns a finger about its local -x (toward the palm, -z); abduction about its local +z
(toward the thumb).

The kinematics is a table: 16 joints (root + 3 per finger), each ``M_j = M_parent . F_j .
Rz(abduction) . Rx(-flexion)``; each primitive is ``T = M_joint . C`` with a constant ``C =
T_local . Ts``. The numpy functions here and the Taichi kernel in :mod:`taichand.fk` read the same
tables.

Dimensions: an average adult right hand (hand length wrist-crease to middle tip about 190 mm,
palm breadth about 84 mm), phalanx lengths rounded from the proportions reported in anthropometric
studies of the hand (e.g. Buryanov & Kotiuk 2010; ANSUR-style hand length / breadth averages). They
are model settings, not pose parameters: a :class:`taichand.shape.HandShape` (``HandModel(shape=...)``,
``hand.json``), fitted to a user's hand by :mod:`taichand.calibrate`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from . import pose as P
from .shape import DEFAULT_RADII, PALM_CAP_FRACTION, WRIST_BELOW_PALM_FRACTION, HandShape

SPHERE, CYLINDER = 0, 1
NUM_PRIMITIVES = 36
NUM_JOINTS = 16
NUM_KEYPOINTS = 21

KEYPOINT_NAMES = (
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "little_mcp", "little_pip", "little_dip", "little_tip",
)
#: The paper's error points: five fingertips (thumb..little) and the palm centre.
REFERENCE_POINT_NAMES = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "little_tip", "palm_centre")


# ----------------------------------------------------------------------------- small transforms
def translation(t) -> np.ndarray:
    M = np.eye(4)
    M[:3, 3] = t
    return M


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    M = np.eye(4)
    M[1, 1], M[1, 2], M[2, 1], M[2, 2] = c, -s, s, c
    return M


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    M = np.eye(4)
    M[0, 0], M[0, 2], M[2, 0], M[2, 2] = c, s, -s, c
    return M


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    M = np.eye(4)
    M[0, 0], M[0, 1], M[1, 0], M[1, 1] = c, -s, s, c
    return M


def shape_matrix(sx: float, sy: float, sz: float, e: float = 1.0) -> np.ndarray:
    """Eq. 1: scales a unit primitive; e < 1 makes the unit cylinder a cone (radius e * s at z=1)."""
    return np.array([
        [e * sx, 0.0, 0.0, 0.0],
        [0.0, e * sy, 0.0, 0.0],
        [0.0, 0.0, sz, 0.0],
        [0.0, 0.0, 1.0 - e, e],
    ])


# Rotates the primitive's axis (local +z) onto the bone direction (+y); local y goes to -z.
_Z_TO_Y = rot_x(-np.pi / 2)


# ----------------------------------------------------------------------------- model geometry
#: Roles of a primitive in the shape recipe (``HandModel.primitive_recipe`` column 0): how the
#: device table builder (:func:`taichand.fk.shape_tables_kernel`) makes its C from a shape.
R_PALM, R_CAP_WRIST, R_CAP_KNUCKLES, R_SPHERE, R_CONE = range(5)

#: The hands a model can be (HandModel.side).
SIDES = ("right", "left")


class Primitive(NamedTuple):
    """One primitive of a posed hand: kind (SPHERE or CYLINDER) and T (4x4, unit primitive -> world)."""
    name: str
    kind: int
    transform: np.ndarray


@dataclass
class HandModel:
    """The 36-primitive hand of the paper, with its dimensions as data.

    Args:
        shape: the hand's dimensions (:class:`taichand.shape.HandShape`; default the average
            adult right hand); ``HandShape.load("hand.json")`` reads a calibrated one.
        scale: a further global size factor (1 = the shape as given).
        finger_lengths: per-finger length factors (thumb..little), multiplying bone lengths.
        side: "right" (default) or "left". A left hand is the right hand's mirror image in the
            hand frame (x -> -x): the shape's numbers stay those of the right hand's frame, the
            joint angles keep their anatomical meaning (abduction toward the thumb), and the
            pose places it the same way, p_world = t + R(q) S p_right with S = diag(-1, 1, 1).
            Built into the tables (the finger bases' fixed frames and the palm's primitives
            are S times the right hand's), so the kernels are the same.
    The thumb's base joint is the CMC; its first bone (metacarpal) carries no primitive (the
    paper's thumb: 2 cones + 3 spheres); the other fingers' base joint is the MCP.
    """

    scale: float = 1.0
    finger_lengths: tuple[float, float, float, float, float] = (1.0, 1.0, 1.0, 1.0, 1.0)
    shape: HandShape = field(default_factory=HandShape)
    side: str = "right"

    def __post_init__(self):
        if self.side not in SIDES:
            raise ValueError(f"HandModel.side must be one of {SIDES}, got {self.side!r}")
        s = float(self.scale)
        if not np.isfinite(s) or s <= 0:
            raise ValueError(f"HandModel.scale must be a positive finite number, got {self.scale!r}")
        fl = np.asarray(self.finger_lengths, dtype=np.float64)
        if fl.shape != (5,) or not np.all(np.isfinite(fl)) or np.any(fl <= 0):
            raise ValueError(f"HandModel.finger_lengths must be 5 positive numbers, got {self.finger_lengths!r}")
        if not isinstance(self.shape, HandShape):
            raise ValueError(f"HandModel.shape must be a HandShape, got {type(self.shape).__name__}")
        #: The dimensions the tables are built from: ``shape`` with ``scale`` and ``finger_lengths`` folded in.
        self.effective_shape = self.shape.scaled(s, fl) if (s != 1.0 or np.any(fl != 1.0)) else self.shape
        self._build_tables()

    @property
    def mirror(self) -> float:
        """-1.0 for a left hand (its tables are mirrored in x), 1.0 for a right one."""
        return -1.0 if self.side == "left" else 1.0

    @property
    def size(self) -> float:
        """The hand's overall size relative to the average hand (its global scale)."""
        return self.effective_shape.scale

    # ------------------------------------------------------------------ tables
    def _build_tables(self):
        sh = self.effective_shape
        s = sh.scale
        joint_parent, joint_fixed, joint_abd, joint_flex = [-1], [np.eye(4)], [-1], [-1]
        prim_names, prim_kind, prim_joint, prim_C, recipe = [], [], [], [], []
        width, length, thickness = sh.palm
        kp_joint, kp_local = [0], [np.array([0.0, -length * (0.5 + WRIST_BELOW_PALM_FRACTION) * s, 0.0])]

        Sx = np.diag([self.mirror, 1.0, 1.0, 1.0])  # the left hand's mirror, applied below the root

        def add_prim(name, kind, joint, C, role, finger=-1, index=0):
            if joint == 0:
                C = Sx @ C
            prim_names.append(name)
            prim_kind.append(kind)
            prim_joint.append(joint)
            prim_C.append(C)
            recipe.append((role, finger, index))

        # Palm on the root joint: an elliptic cylinder along y with ellipsoid caps.
        y0, y1 = -0.5 * length * s, 0.5 * length * s
        hw, ht, cap = 0.5 * width * s, 0.5 * thickness * s, PALM_CAP_FRACTION * length * s
        add_prim("palm", CYLINDER, 0, translation([0, y0, 0]) @ _Z_TO_Y @ shape_matrix(hw, ht, y1 - y0), R_PALM)
        add_prim("palm_cap_wrist", SPHERE, 0, translation([0, y0, 0]) @ _Z_TO_Y @ shape_matrix(hw, ht, cap), R_CAP_WRIST)
        add_prim("palm_cap_knuckles", SPHERE, 0, translation([0, y1, 0]) @ _Z_TO_Y @ shape_matrix(hw, ht, cap),
                 R_CAP_KNUCKLES)

        for fi, fname in enumerate(P.FINGERS):
            L = np.asarray(sh.lengths[fi]) * s
            r = np.asarray(DEFAULT_RADII[fi]) * sh.radius_scale[fi] * s
            params = P.finger_slice(fname).start  # base flexion, base abduction, middle, distal
            rz, ry, rx = sh.base_rotations[fi]
            base_fixed = Sx @ translation(np.asarray(sh.bases[fi]) * s) @ rot_z(rz) @ rot_y(ry) @ rot_x(rx)
            j0 = len(joint_parent)
            joint_parent += [0, j0, j0 + 1]
            joint_fixed += [base_fixed, translation([0, L[0], 0]), translation([0, L[1], 0])]
            joint_abd += [params + 1, -1, -1]
            joint_flex += [params, params + 2, params + 3]
            kp_joint += [j0, j0 + 1, j0 + 2, j0 + 2]  # thumb: CMC, MCP, IP, tip; others: MCP, PIP, DIP, tip
            kp_local += [np.zeros(3), np.zeros(3), np.zeros(3), np.array([0.0, L[2], 0.0])]

            # Bones: (joint, length, radius at start, radius at end); the tip sphere sits one tip
            # radius short of the bone end so the finger ends at the tip keypoint.
            tip_len = max(L[2] - r[3], 1e-3)
            bones = [(0, j0, L[0], r[0], r[1]), (1, j0 + 1, L[1], r[1], r[2]), (2, j0 + 2, tip_len, r[2], r[3])]
            sphere_at = [(0, j0, 0.0, r[0]), (1, j0 + 1, 0.0, r[1]), (2, j0 + 2, 0.0, r[2]), (3, j0 + 2, tip_len, r[3])]
            if fname == "thumb":  # its metacarpal lies inside the palm
                bones = bones[1:]
                sphere_at = sphere_at[1:]
            for k, (idx, sj, off, rad) in enumerate(sphere_at):
                add_prim(f"{fname}_sphere{k}", SPHERE, sj, translation([0, off, 0]) @ shape_matrix(rad, rad, rad),
                         R_SPHERE, fi, idx)
            for k, (idx, bj, blen, ra, rb) in enumerate(bones):
                add_prim(f"{fname}_cone{k}", CYLINDER, bj, _Z_TO_Y @ shape_matrix(ra, ra, blen, rb / ra), R_CONE, fi, idx)

        assert len(joint_parent) == NUM_JOINTS and len(prim_C) == NUM_PRIMITIVES
        self.joint_parent = np.array(joint_parent, dtype=np.int32)
        self.joint_fixed = np.array(joint_fixed)
        self.joint_abduction_param = np.array(joint_abd, dtype=np.int32)
        self.joint_flexion_param = np.array(joint_flex, dtype=np.int32)
        self.primitive_names = tuple(prim_names)
        self.primitive_kind = np.array(prim_kind, dtype=np.int32)
        self.primitive_joint = np.array(prim_joint, dtype=np.int32)
        #: (K, 3) i32 role (R_*), finger (-1 palm) and radius / bone index: how C follows from a shape.
        self.primitive_recipe = np.array(recipe, dtype=np.int32)
        # Part of each primitive: 0 = palm, 1 + i = finger i (thumb..little), 3 joints per finger.
        self.primitive_part = np.where(self.primitive_joint == 0, 0, (self.primitive_joint - 1) // 3 + 1).astype(np.int32)
        self.primitive_shape = np.array(prim_C)  # C = T_local . Ts, (36, 4, 4)
        self.primitive_shape_inv = np.linalg.inv(self.primitive_shape)
        # Every cylinder end of this model lies inside a primitive: a finger cone's end disc is a
        # great disc of the joint sphere of the same radius, the palm's end ellipses are the
        # central sections of its ellipsoid caps. A ray through an open end meets that primitive
        # first, so the caps never win the z-test and the ray caster may skip them.
        self.primitive_capped = np.zeros(NUM_PRIMITIVES, dtype=np.int32)
        depth = [0] * NUM_JOINTS
        for j in range(1, NUM_JOINTS):
            depth[j] = depth[joint_parent[j]] + 1
        self._joint_levels = [np.flatnonzero(np.array(depth) == d) for d in range(1, max(depth) + 1)]
        self.keypoint_joint = np.array(kp_joint, dtype=np.int32)
        self.keypoint_local = np.array(kp_local)
        self._bounding_spheres()

    def _bounding_spheres(self):
        self.primitive_bound_centre, self.primitive_bound_radius = bounding_spheres_local(
            self.primitive_kind, self.primitive_shape)

    # ------------------------------------------------------------------ numpy kinematics (reference)
    def joint_transforms(self, poses) -> np.ndarray:
        """(..., 27) poses -> (..., 16, 4, 4) joint frames (joint -> world)."""
        x = P.check_poses(poses)
        batch = x.shape[:-1]
        M = np.empty(batch + (NUM_JOINTS, 4, 4))
        M[..., 0, :, :] = np.eye(4)
        M[..., 0, :3, :3] = P.quat_to_matrix(x[..., 3:7])
        M[..., 0, :3, 3] = x[..., :3]
        # All joints' local frames at once (a joint without abduction gets Rz(0) = I), then one
        # product per depth of the tree: this runs on the host once or twice per multiframe.
        padded = np.concatenate([x, np.zeros(batch + (1,))], axis=-1)  # index -1 reads angle 0
        local = self.joint_fixed[1:] @ _batched_rot(padded[..., self.joint_abduction_param[1:]], "z") \
            @ _batched_rot(-padded[..., self.joint_flexion_param[1:]], "x")
        for joints in self._joint_levels:
            M[..., joints, :, :] = M[..., self.joint_parent[joints], :, :] @ local[..., joints - 1, :, :]
        return M

    def primitive_transforms(self, poses) -> np.ndarray:
        """(..., 27) -> (..., 36, 4, 4): T = Tk . Ts of every primitive (unit primitive -> world)."""
        M = self.joint_transforms(poses)
        return M[..., self.primitive_joint, :, :] @ self.primitive_shape

    def primitives(self, pose) -> list[Primitive]:
        """Each primitive's name, kind and 4x4 transform for one pose."""
        x = P.check_poses(pose, "pose")
        if x.ndim != 1:
            raise ValueError(f"pose must have shape (27,), got {x.shape}")
        T = self.primitive_transforms(x)
        return [Primitive(n, int(k), T[i]) for i, (n, k) in enumerate(zip(self.primitive_names, self.primitive_kind))]

    def keypoints(self, poses, joints=None) -> np.ndarray:
        """(..., 27) -> (..., 21, 3) keypoints in MediaPipe Hands order, mm, world. ``joints``:
        these poses' :meth:`joint_transforms`, when already computed."""
        M = self.joint_transforms(poses) if joints is None else joints
        Mk = M[..., self.keypoint_joint, :, :]
        return np.einsum("...kij,kj->...ki", Mk[..., :3, :3], self.keypoint_local) + Mk[..., :3, 3]

    def reference_points(self, poses, keypoints=None) -> np.ndarray:
        """(..., 27) -> (..., 6, 3): five fingertips (thumb..little) and the palm centre (mm);
        ``keypoints``: this pose's :meth:`keypoints`, when already computed."""
        kp = self.keypoints(poses) if keypoints is None else keypoints
        tips = kp[..., [4, 8, 12, 16, 20], :]
        palm = np.asarray(poses, dtype=np.float64)[..., None, :3]
        return np.concatenate([tips, palm], axis=-2)

    def outline_area_mm2(self) -> float:
        """The hand's outline at rest, mm^2: wrist to middle fingertip x index to little finger
        base (+ a finger's width); about 14,600 for the default hand. What a camera's hand-sized
        blob covers, to tell a hand from a wall or a speck (and depth in the wrong unit)."""
        from .pose import rest_pose

        kp = self.keypoints(rest_pose())
        return float(np.linalg.norm(kp[12] - kp[0])) * (float(np.linalg.norm(kp[5] - kp[17])) + 20.0)

    def bounding_spheres(self, poses, joints=None) -> tuple[np.ndarray, np.ndarray]:
        """World centres (..., 36, 3) and radii (36,) of spheres enclosing each primitive
        (``joints`` as in :meth:`keypoints`)."""
        M = (self.joint_transforms(poses) if joints is None else joints)[..., self.primitive_joint, :, :]
        c = np.einsum("...kij,kj->...ki", M[..., :3, :3], self.primitive_bound_centre) + M[..., :3, 3]
        return c, self.primitive_bound_radius

    def surface_points(self, poses, joints=None) -> np.ndarray:
        """Points bounding the hand (sphere centres +- radii along axes) for ROI boxes: (..., 36*7, 3)
        (``joints`` as in :meth:`keypoints`)."""
        c, r = self.bounding_spheres(poses, joints)
        offs = np.concatenate([np.zeros((1, 3)), np.eye(3), -np.eye(3)])
        pts = c[..., :, None, :] + r[:, None, None] * offs[None, :, :]
        return pts.reshape(pts.shape[:-3] + (-1, 3))


def bounding_spheres_local(kinds, shapes) -> tuple[np.ndarray, np.ndarray]:
    """Spheres enclosing each primitive ``C . unit`` in its joint frame: centres (K, 3), radii (K,).

    Used for conservative culling, so radii err on the large side."""
    centres, radii = [], []
    for kind, C in zip(kinds, shapes):
        if kind == SPHERE:
            c = C @ np.array([0, 0, 0, 1.0])
            c = c[:3] / c[3]
            radius = np.linalg.svd(C[:3, :3], compute_uv=False).max()
        else:
            pts = []
            for z in (0.0, 1.0):
                for a in np.linspace(0, 2 * np.pi, 16, endpoint=False):
                    h = C @ np.array([np.cos(a), np.sin(a), z, 1.0])
                    pts.append(h[:3] / h[3])
            pts = np.array(pts)
            c0, c1 = C @ np.array([0, 0, 0, 1.0]), C @ np.array([0, 0, 1, 1.0])
            c = 0.5 * (c0[:3] / c0[3] + c1[:3] / c1[3])
            # 16 rim samples miss the true rim by at most a factor 1/cos(pi/16); pad for it.
            radius = np.linalg.norm(pts - c, axis=1).max() / np.cos(np.pi / 16)
        centres.append(c)
        radii.append(radius * 1.0001 + 1e-3)
    return np.array(centres), np.array(radii)


def _batched_rot(angle: np.ndarray, axis: str) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    M = np.broadcast_to(np.eye(4), angle.shape + (4, 4)).copy()
    if axis == "x":
        M[..., 1, 1], M[..., 1, 2], M[..., 2, 1], M[..., 2, 2] = c, -s, s, c
    else:
        M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1] = c, -s, s, c
    return M


def transform_normals(T: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Normals of a primitive under T: (T^-T)_3x3 . n (the paper, after Turkowski), renormalized."""
    A = np.linalg.inv(T).T[..., :3, :3]
    n = np.einsum("...ij,...j->...i", A, normals)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)
