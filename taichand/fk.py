"""Batched forward kinematics in Taichi: P poses in a field -> P x 36 primitive transforms, in place.

Reads the same joint/primitive tables as the numpy reference in :mod:`taichand.hand`.
"""

import numpy as np
import taichi as ti

from .backend import serial_small_loop
from .hand import NUM_JOINTS, NUM_PRIMITIVES, HandModel
from .pose import NUM_PARAMS, check_poses

mat4 = ti.types.matrix(4, 4, ti.f32)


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


@ti.data_oriented
class BatchedKinematics:
    """Owns the pose batch and the per-pose joint frames and primitive transforms.

    Fields:
        poses: (P, 27) f32, written in place by the optimizer.
        joints: (P, 16) 4x4 joint -> world.
        transforms: (P, 36) 4x4 ``T = Tk . Ts`` (unit primitive -> world).
    """

    def __init__(self, model: HandModel, num_poses: int):
        if int(num_poses) < 1:
            raise ValueError(f"num_poses must be >= 1, got {num_poses}")
        self.model = model
        self.num_poses = P = int(num_poses)
        self.poses = ti.field(ti.f32, shape=(P, NUM_PARAMS))
        self.joints = ti.Matrix.field(4, 4, ti.f32, shape=(P, NUM_JOINTS))
        self.transforms = ti.Matrix.field(4, 4, ti.f32, shape=(P, NUM_PRIMITIVES))
        self.joint_parent = ti.field(ti.i32, shape=NUM_JOINTS)
        self.joint_fixed = ti.Matrix.field(4, 4, ti.f32, shape=NUM_JOINTS)
        self.joint_abd = ti.field(ti.i32, shape=NUM_JOINTS)
        self.joint_flex = ti.field(ti.i32, shape=NUM_JOINTS)
        self.prim_joint = ti.field(ti.i32, shape=NUM_PRIMITIVES)
        self.prim_shape = ti.Matrix.field(4, 4, ti.f32, shape=NUM_PRIMITIVES)
        self.prim_shape_inv = ti.Matrix.field(4, 4, ti.f32, shape=NUM_PRIMITIVES)
        self.prim_kind = ti.field(ti.i32, shape=NUM_PRIMITIVES)
        self.prim_capped = ti.field(ti.i32, shape=NUM_PRIMITIVES)
        self.set_model(model)
        self._serial = serial_small_loop(P * NUM_PRIMITIVES)

    def set_model(self, model: HandModel) -> None:
        """Upload a (re-sized) hand model's tables."""
        self.model = model
        self.joint_parent.from_numpy(model.joint_parent)
        self.joint_fixed.from_numpy(model.joint_fixed.astype(np.float32))
        self.joint_abd.from_numpy(model.joint_abduction_param)
        self.joint_flex.from_numpy(model.joint_flexion_param)
        self.prim_joint.from_numpy(model.primitive_joint)
        self.prim_shape.from_numpy(model.primitive_shape.astype(np.float32))
        self.prim_shape_inv.from_numpy(model.primitive_shape_inv.astype(np.float32))
        self.prim_kind.from_numpy(model.primitive_kind)
        self.prim_capped.from_numpy(model.primitive_capped)

    def set_primitives(self, kinds, shapes, joints=None, capped=None) -> None:
        """Replace the primitive table (36 kinds, 4x4 shape matrices C, joint indices, whether a
        cylinder's caps are closed; default closed): for analytic scenes and custom models."""
        kinds = np.asarray(kinds, dtype=np.int32)
        shapes = np.asarray(shapes, dtype=np.float64)
        if kinds.shape != (NUM_PRIMITIVES,) or shapes.shape != (NUM_PRIMITIVES, 4, 4):
            raise ValueError(f"need {NUM_PRIMITIVES} kinds and ({NUM_PRIMITIVES}, 4, 4) shapes")
        joints = np.zeros(NUM_PRIMITIVES, np.int32) if joints is None else np.asarray(joints, np.int32)
        capped = np.ones(NUM_PRIMITIVES, np.int32) if capped is None else np.asarray(capped, np.int32)
        self.prim_kind.from_numpy(kinds)
        self.prim_capped.from_numpy(capped)
        self.prim_shape.from_numpy(shapes.astype(np.float32))
        self.prim_shape_inv.from_numpy(np.linalg.inv(shapes).astype(np.float32))
        self.prim_joint.from_numpy(joints)

    def set_poses(self, poses) -> None:
        """Upload (P, 27) poses (validated; quaternions normalized)."""
        x = check_poses(poses)
        if x.shape != (self.num_poses, NUM_PARAMS):
            raise ValueError(f"poses must have shape ({self.num_poses}, {NUM_PARAMS}), got {x.shape}")
        self.poses.from_numpy(x.astype(np.float32))

    @ti.func
    def joint_local(self, p, j):
        """F_j . Rz(abduction) . Rx(-flexion) for pose p."""
        M = self.joint_fixed[j]
        ia = self.joint_abd[j]
        if ia >= 0:
            a = self.poses[p, ia]
            c, s = ti.cos(a), ti.sin(a)
            M = M @ ti.Matrix([[c, -s, 0.0, 0.0], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]], ti.f32)
        iff = self.joint_flex[j]
        if iff >= 0:
            b = -self.poses[p, iff]
            c, s = ti.cos(b), ti.sin(b)
            M = M @ ti.Matrix([[1.0, 0.0, 0.0, 0.0], [0.0, c, -s, 0.0], [0.0, s, c, 0.0], [0.0, 0.0, 0.0, 1.0]], ti.f32)
        return M

    @ti.kernel
    def run(self):
        """poses -> joints -> transforms, for every pose in parallel (serially for small CPU batches)."""
        self.joints_loop()
        self.transforms_loop()

    @ti.func
    def joints_loop(self):
        """poses -> joint frames (a top-level loop of whatever kernel calls it: the renderer's
        fused evaluation needs only these)."""
        ti.loop_config(serialize=self._serial)
        for p in range(self.num_poses):
            R = quat_rotation(self.poses[p, 3], self.poses[p, 4], self.poses[p, 5], self.poses[p, 6])
            root = ti.Matrix.identity(ti.f32, 4)
            for a, b in ti.static(ti.ndrange(3, 3)):
                root[a, b] = R[a, b]
            for a in ti.static(range(3)):
                root[a, 3] = self.poses[p, a]
            self.joints[p, 0] = root
            # Parents precede children in the table, so one pass in order suffices.
            for j in range(1, NUM_JOINTS):
                self.joints[p, j] = self.joints[p, self.joint_parent[j]] @ self.joint_local(p, j)

    @ti.func
    def transforms_loop(self):
        ti.loop_config(serialize=self._serial)
        for p, k in ti.ndrange(self.num_poses, NUM_PRIMITIVES):
            self.transforms[p, k] = self.joints[p, self.prim_joint[k]] @ self.prim_shape[k]
