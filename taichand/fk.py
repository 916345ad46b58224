"""Batched forward kinematics (Eq. 2) in Taichi: P poses -> P x 16 joint frames, in place.

Reads the same joint / primitive tables as the numpy reference in :mod:`taichand.hand`, uploaded
into :class:`taichand.buffers.ModelBuffers`; the kernels take the buffers as arguments, so a new
model, a new batch size or a new primitive table never recompiles anything.
"""

import numpy as np
import taichi as ti

from .buffers import (F32_2D, I32_2D, J_ABDUCTION, J_FLEXION, J_PARENT, K_JOINT, MAT4_1D, MAT4_2D,
                      ModelBuffers, PoseBuffers, mat4)
from .backend import light_loops_serial
from .hand import NUM_JOINTS, NUM_PRIMITIVES, HandModel
from .pose import NUM_PARAMS, check_poses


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
def joint_local(joint_table: ti.template(), joint_fixed: ti.template(), poses: ti.template(), p, j):
    """F_j . Rz(abduction) . Rx(-flexion) of joint j for pose p."""
    M = joint_fixed[j]
    ia = joint_table[j, J_ABDUCTION]
    if ia >= 0:
        a = poses[p, ia]
        c, s = ti.cos(a), ti.sin(a)
        M = M @ ti.Matrix([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]], ti.f32)
    iff = joint_table[j, J_FLEXION]
    if iff >= 0:
        b = -poses[p, iff]
        c, s = ti.cos(b), ti.sin(b)
        M = M @ ti.Matrix([[1.0, 0.0, 0.0, 0.0], [0.0, c, -s, 0.0], [0.0, s, c, 0.0], [0.0, 0.0, 0.0, 1.0]], ti.f32)
    return M


@ti.func
def joints_loop(joint_table: ti.template(), joint_fixed: ti.template(), poses: ti.template(), joints: ti.template()):
    """poses (P, 27) -> joint frames (P, 16): one top-level loop of the calling kernel."""
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for p in range(poses.shape[0]):
        R = quat_rotation(poses[p, 3], poses[p, 4], poses[p, 5], poses[p, 6])
        root = ti.Matrix.identity(ti.f32, 4)
        for a, b in ti.static(ti.ndrange(3, 3)):
            root[a, b] = R[a, b]
        for a in ti.static(range(3)):
            root[a, 3] = poses[p, a]
        joints[p, 0] = root
        # Parents precede children in the table, so one pass in order suffices.
        for j in range(1, NUM_JOINTS):
            joints[p, j] = joints[p, joint_table[j, J_PARENT]] @ joint_local(joint_table, joint_fixed, poses, p, j)


@ti.kernel
def forward_kinematics(joint_table: I32_2D,
                       joint_fixed: MAT4_1D,
                       poses: F32_2D, joints: MAT4_2D):
    """Stage kernel: ModelBuffers' joint tables + PoseBuffers.poses -> PoseBuffers.joints."""
    joints_loop(joint_table, joint_fixed, poses, joints)


@ti.kernel
def _primitive_transforms(prim_table: I32_2D,
                          prim_shape: MAT4_2D,
                          joints: MAT4_2D, out: MAT4_2D):
    for p, k in ti.ndrange(joints.shape[0], NUM_PRIMITIVES):
        out[p, k] = joints[p, prim_table[k, K_JOINT]] @ prim_shape[k, 0]


class BatchedKinematics:
    """Owns a model's tables and a pose batch on the device (host-side set-up only; the kernels
    are module-level and take the buffers).

    Attributes:
        model: the hand model the tables were built from.
        tables: :class:`ModelBuffers`.
        batch: :class:`PoseBuffers` (``batch.poses`` is written in place by the optimizer).
    """

    def __init__(self, model: HandModel, num_poses: int):
        if int(num_poses) < 1:
            raise ValueError(f"num_poses must be >= 1, got {num_poses}")
        self.num_poses = int(num_poses)
        self.tables = ModelBuffers.allocate()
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
