"""Batched forward kinematics (Eq. 2) in Taichi: P poses -> P x 16 joint frames, in place.

Reads the same joint / primitive tables as the numpy reference in :mod:`taichand.hand`, uploaded
into :class:`taichand.buffers.ModelBuffers`; the kernels take the buffers as arguments, so a new
model, a new batch size or a new primitive table never recompiles anything.
"""

import numpy as np
import taichi as ti

from .buffers import (F32_2D, I32_2D, J_ABDUCTION, J_FLEXION, J_PARENT, K_JOINT, MAT4_2D, MAT4_3D,
                      ModelBuffers, PoseBuffers, mat4)
from .backend import light_loops_serial
from .hand import NUM_JOINTS, NUM_PRIMITIVES, R_CAP_KNUCKLES, R_CONE, R_PALM, R_SPHERE, HandModel
from .pose import NUM_PARAMS, check_poses
from .shape import DEFAULT_RADII, NUM_SHAPE, PALM_CAP_FRACTION, SH_BASES, SH_LENGTHS, SH_PALM, SH_RADIUS, SH_ROTATIONS, SH_SCALE


@ti.func
def quat_rotation(qw, qx, qy, qz):
    """3x3 rotation of a quaternion, normalized here; a zero quaternion gives the identity."""
    n2 = qw * qw + qx * qx + qy * qy + qz * qz
    w, x, y, z = 1.0, 0.0, 0.0, 0.0
    if n2 > 1e-12:
        inv = 1.0 / ti.sqrt(n2)
        w, x, y, z = qw * inv, qx * inv, qy * inv, qz * inv
    return ti.Matrix([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ], ti.f32)


@ti.func
def rigid_inverse(M):
    R = ti.Matrix([[M[0, 0], M[1, 0], M[2, 0]], [M[0, 1], M[1, 1], M[2, 1]], [M[0, 2], M[1, 2], M[2, 2]]], ti.f32)
    t = ti.Vector([M[0, 3], M[1, 3], M[2, 3]], ti.f32)
    u = -(R @ t)
    return ti.Matrix([
        [R[0, 0], R[0, 1], R[0, 2], u[0]],
        [R[1, 0], R[1, 1], R[1, 2], u[1]],
        [R[2, 0], R[2, 1], R[2, 2], u[2]],
        [0.0, 0.0, 0.0, 1.0],
    ], ti.f32)


@ti.func
def rigid_product(A, B, b_rigid: ti.template()):
    """``A @ B`` for a rigid ``A`` (last row 0 0 0 1) and a 4x4 ``B``, rigid too with
    ``b_rigid``: the products with the known zeros and ones are left out, and since the terms
    kept are summed in the same order the result is bit for bit the full product's (up to the
    sign of a zero: -0 + 0 is +0)."""
    out = ti.Matrix.zero(ti.f32, 4, 4)
    for i, j in ti.static(ti.ndrange(3, 4)):
        if ti.static(b_rigid):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
            if ti.static(j == 3):
                out[i, j] += A[i, 3]
        else:
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j] + A[i, 3] * B[3, j]
    for j in ti.static(range(4)):
        out[3, j] = B[3, j]
    return out


@ti.func
def times_rigid(A, R):
    """``A @ R`` for a 4x4 ``A`` and a rigid ``R`` (last row 0 0 0 1), bit for bit the full
    product's up to the sign of a zero."""
    out = ti.Matrix.zero(ti.f32, 4, 4)
    for i, j in ti.static(ti.ndrange(4, 4)):
        out[i, j] = A[i, 0] * R[0, j] + A[i, 1] * R[1, j] + A[i, 2] * R[2, j]
        if ti.static(j == 3):
            out[i, j] += A[i, 3]
    return out


@ti.func
def joint_local(joint_table: ti.template(), joint_fixed: ti.template(), poses: ti.template(), p, j, shape):
    """F_j . Rz(abduction) . Rx(-flexion) of joint j for pose p (fixed frames of shape ``shape``)."""
    M = joint_fixed[shape, j]
    ia = joint_table[j, J_ABDUCTION]
    if ia >= 0:
        a = poses[p, ia]
        M = turn_columns(M, 0, 1, ti.cos(a), ti.sin(a))  # M . Rz(a)
    iff = joint_table[j, J_FLEXION]
    if iff >= 0:
        b = -poses[p, iff]
        M = turn_columns(M, 1, 2, ti.cos(b), ti.sin(b))  # M . Rx(b)
    return M


@ti.func
def turn_columns(M, u: ti.template(), w: ti.template(), c, s):
    """``M . R`` for the rotation R by (c, s) in the plane of axes u, w (u -> w): only columns u
    and w change, each as the full 4x4 product computes it (the same sums, less the terms
    multiplied by zero)."""
    out = M
    for i in ti.static(range(4)):
        out[i, u] = M[i, u] * c + M[i, w] * s
        out[i, w] = M[i, u] * (-s) + M[i, w] * c
    return out


@ti.func
def joints_loop(joint_table: ti.template(), joint_fixed: ti.template(), poses: ti.template(), joints: ti.template()):
    """poses (P, 27) -> joint frames (P, 16), pose p with shape p mod S: one top-level loop of
    the calling kernel."""
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for p in range(poses.shape[0]):
        shape = p % joint_fixed.shape[0]
        R = quat_rotation(poses[p, 3], poses[p, 4], poses[p, 5], poses[p, 6])
        root = ti.Matrix.identity(ti.f32, 4)
        for a, b in ti.static(ti.ndrange(3, 3)):
            root[a, b] = R[a, b]
        for a in ti.static(range(3)):
            root[a, 3] = poses[p, a]
        joints[p, 0] = root
        # Parents precede children in the table, so one pass in order suffices.
        for j in range(1, NUM_JOINTS):
            joints[p, j] = rigid_product(joints[p, joint_table[j, J_PARENT]],
                                         joint_local(joint_table, joint_fixed, poses, p, j, shape), True)


@ti.kernel
def forward_kinematics(joint_table: I32_2D,
                       joint_fixed: MAT4_2D,
                       poses: F32_2D, joints: MAT4_2D):
    """Stage kernel: ModelBuffers' joint tables + PoseBuffers.poses -> PoseBuffers.joints."""
    joints_loop(joint_table, joint_fixed, poses, joints)


@ti.kernel
def _primitive_transforms(prim_table: I32_2D,
                          prim_shape: MAT4_3D,
                          joints: MAT4_2D, out: MAT4_2D):
    for p, k in ti.ndrange(joints.shape[0], NUM_PRIMITIVES):
        out[p, k] = joints[p, prim_table[k, K_JOINT]] @ prim_shape[p % prim_shape.shape[0], k, 0]


@ti.func
def _translation(x, y, z):
    return ti.Matrix([[1.0, 0.0, 0.0, x], [0.0, 1.0, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]], ti.f32)


@ti.func
def _shape_matrix(sx, sy, sz, e):
    """Eq. 1 (as :func:`taichand.hand.shape_matrix`)."""
    return ti.Matrix([[e * sx, 0.0, 0.0, 0.0], [0.0, e * sy, 0.0, 0.0], [0.0, 0.0, sz, 0.0], [0.0, 0.0, 1.0 - e, e]], ti.f32)


@ti.func
def _z_to_y():
    return ti.Matrix([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]], ti.f32)


@ti.func
def _rotation_zyx(rz, ry, rx):
    """Rz(rz) . Ry(ry) . Rx(rx) as a 4x4."""
    cz, sz, cy, sy, cx, sx = ti.cos(rz), ti.sin(rz), ti.cos(ry), ti.sin(ry), ti.cos(rx), ti.sin(rx)
    Rz = ti.Matrix([[cz, -sz, 0.0, 0.0], [sz, cz, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]], ti.f32)
    Ry = ti.Matrix([[cy, 0.0, sy, 0.0], [0.0, 1.0, 0.0, 0.0], [-sy, 0.0, cy, 0.0], [0.0, 0.0, 0.0, 1.0]], ti.f32)
    Rx = ti.Matrix([[1.0, 0.0, 0.0, 0.0], [0.0, cx, -sx, 0.0], [0.0, sx, cx, 0.0], [0.0, 0.0, 0.0, 1.0]], ti.f32)
    return Rz @ Ry @ Rx


@ti.kernel
def shape_tables_kernel(shapes: F32_2D, recipe: I32_2D, radii: F32_2D, joint_fixed: MAT4_2D, prim_shape: MAT4_3D,
                        mirror: ti.f32):
    """Stage kernel: (S, NUM_SHAPE) shape vectors (:meth:`taichand.shape.HandShape.to_vector`) ->
    ModelBuffers' joint_fixed (S, J) and prim_shape (S, K, 2), the same tables
    :class:`taichand.hand.HandModel` builds on the host. ``recipe``: (K, 3) the model's
    ``primitive_recipe``; ``radii``: (5, 4) the fingers' radii before their radius factors (mm);
    ``mirror``: :attr:`HandModel.mirror` (-1: a left hand, the finger bases' frames and the
    palm's primitives mirrored in x)."""
    for s, f in ti.ndrange(shapes.shape[0], 5):
        sc = shapes[s, SH_SCALE]
        if f == 0:
            joint_fixed[s, 0] = ti.Matrix.identity(ti.f32, 4)
        b, r, L = SH_BASES + 3 * f, SH_ROTATIONS + 3 * f, SH_LENGTHS + 3 * f
        j0 = 1 + 3 * f
        F = _translation(shapes[s, b] * sc, shapes[s, b + 1] * sc, shapes[s, b + 2] * sc) @ \
            _rotation_zyx(shapes[s, r], shapes[s, r + 1], shapes[s, r + 2])
        for c in ti.static(range(4)):
            F[0, c] = F[0, c] * mirror
        joint_fixed[s, j0] = F
        joint_fixed[s, j0 + 1] = _translation(0.0, shapes[s, L] * sc, 0.0)
        joint_fixed[s, j0 + 2] = _translation(0.0, shapes[s, L + 1] * sc, 0.0)
    for s, k in ti.ndrange(shapes.shape[0], NUM_PRIMITIVES):
        sc = shapes[s, SH_SCALE]
        role, f, idx = recipe[k, 0], recipe[k, 1], recipe[k, 2]
        C = ti.Matrix.identity(ti.f32, 4)
        if role <= R_CAP_KNUCKLES:
            hw, length, ht = 0.5 * shapes[s, SH_PALM] * sc, shapes[s, SH_PALM + 1] * sc, 0.5 * shapes[s, SH_PALM + 2] * sc
            y = 0.5 * length if role == R_CAP_KNUCKLES else -0.5 * length
            sz = length if role == R_PALM else PALM_CAP_FRACTION * length
            C = _translation(0.0, y, 0.0) @ _z_to_y() @ _shape_matrix(hw, ht, sz, 1.0)
            for c in ti.static(range(4)):
                C[0, c] = C[0, c] * mirror
        else:
            rs = shapes[s, SH_RADIUS + f] * sc
            L = SH_LENGTHS + 3 * f
            tip_len = ti.max(shapes[s, L + 2] * sc - radii[f, 3] * rs, 1e-3)
            if role == R_SPHERE:
                rad = radii[f, idx] * rs
                off = tip_len if idx == 3 else 0.0
                C = _translation(0.0, off, 0.0) @ _shape_matrix(rad, rad, rad, 1.0)
            elif role == R_CONE:
                ra, rb = radii[f, idx] * rs, radii[f, idx + 1] * rs
                blen = tip_len if idx == 2 else shapes[s, L + idx] * sc
                C = _z_to_y() @ _shape_matrix(ra, ra, blen, rb / ra)
        prim_shape[s, k, 0] = C
        prim_shape[s, k, 1] = C.inverse()


class BatchedKinematics:
    """Owns a model's tables and a pose batch on the device (host-side set-up only; the kernels
    are module-level and take the buffers).

    Attributes:
        model: the hand model the tables were built from.
        tables: :class:`ModelBuffers`.
        batch: :class:`PoseBuffers` (``batch.poses`` is written in place by the optimizer).
    """

    def __init__(self, model: HandModel, num_poses: int, num_shapes: int = 1):
        if int(num_poses) < 1 or not 1 <= int(num_shapes) <= int(num_poses):
            raise ValueError(f"need num_poses >= 1 and 1 <= num_shapes <= num_poses, got {num_poses}, {num_shapes}")
        self.num_poses = int(num_poses)
        self.tables = ModelBuffers.allocate(num_shapes)
        self._recipe = ti.ndarray(ti.i32, (NUM_PRIMITIVES, 3))
        self._radii = ti.ndarray(ti.f32, (5, 4))
        self.batch = PoseBuffers.allocate(self.num_poses)
        self.set_model(model)

    @property
    def poses(self):
        return self.batch.poses

    @property
    def joints(self):
        return self.batch.joints

    def set_model(self, model: HandModel) -> None:
        """Upload a (re-sized) hand model's tables: data only, no kernel is compiled again."""
        self.model = model
        self.tables.upload(model)
        self._recipe.from_numpy(model.primitive_recipe)
        self._radii.from_numpy(np.asarray(DEFAULT_RADII, np.float32))

    def set_shapes(self, shapes) -> "ti.Ndarray":
        """Build every shape's tables on the device from ``shapes``: a (S, NUM_SHAPE) f32 ndarray
        already there (a swarm's positions, say) or a host array; pose p gets shape p mod S.
        Returns the device array the tables were built from (``shapes`` itself, or its upload)."""
        S = self.tables.num_shapes
        if isinstance(shapes, ti.Ndarray):
            if tuple(shapes.shape) != (S, NUM_SHAPE):
                raise ValueError(f"shapes must be ({S}, {NUM_SHAPE}), got {tuple(shapes.shape)}")
            dev = shapes
        else:
            x = np.asarray(shapes, np.float32)
            if x.shape != (S, NUM_SHAPE) or not np.isfinite(x).all():
                raise ValueError(f"shapes must be finite ({S}, {NUM_SHAPE}), got {x.shape}")
            dev = ti.ndarray(ti.f32, (S, NUM_SHAPE))
            dev.from_numpy(x)
        shape_tables_kernel(dev, self._recipe, self._radii, self.tables.joint_fixed, self.tables.prim_shape,
                            self.model.mirror)
        return dev

    def set_primitives(self, kinds, shapes, joints=None, capped=None) -> None:
        """Replace the primitive table (36 kinds, 4x4 shape matrices C, joint indices, whether a
        cylinder's caps are closed; default closed): for analytic scenes and custom models."""
        kinds = np.asarray(kinds, dtype=np.int32)
        shapes = np.asarray(shapes, dtype=np.float64)
        if kinds.shape != (NUM_PRIMITIVES,) or shapes.shape != (NUM_PRIMITIVES, 4, 4):
            raise ValueError(f"need {NUM_PRIMITIVES} kinds and ({NUM_PRIMITIVES}, 4, 4) shapes")
        joints = np.zeros(NUM_PRIMITIVES, np.int32) if joints is None else np.asarray(joints, np.int32)
        capped = np.ones(NUM_PRIMITIVES, np.int32) if capped is None else np.asarray(capped, np.int32)
        parts = np.where(joints == 0, 0, (joints - 1) // 3 + 1).astype(np.int32)
        self.tables.set_primitives(kinds, shapes, joints, capped, parts)

    def set_poses(self, poses) -> None:
        """Upload (P, 27) poses (validated; quaternions normalized)."""
        x = check_poses(poses)
        if x.shape != (self.num_poses, NUM_PARAMS):
            raise ValueError(f"poses must have shape ({self.num_poses}, {NUM_PARAMS}), got {x.shape}")
        self.batch.poses.from_numpy(x.astype(np.float32))

    def run(self) -> None:
        """poses -> joint frames, for every pose."""
        forward_kinematics(self.tables.joint_table, self.tables.joint_fixed, self.batch.poses, self.batch.joints)

    def primitive_transforms(self) -> np.ndarray:
        """(P, 36, 4, 4) T = Tk . Ts of the current joint frames (for tests and inspection)."""
        out = ti.ndarray(mat4, (self.num_poses, NUM_PRIMITIVES))
        _primitive_transforms(self.tables.prim_table, self.tables.prim_shape, self.batch.joints, out)
        return out.to_numpy()
