"""Slow, obvious numpy reference of the shape -> model tables -> forward kinematics chain.

Written from the description in taichand/hand.py and docs/design.md ("Hand shape"), not from
either implementation: one hand frame, a palm of three primitives, per finger a base frame
T(base) Rz Ry Rx and two bone translations along +y, spheres at the joints and the tip, cones
along the bones (the thumb without its metacarpal's)."""
import numpy as np

from taichand.shape import DEFAULT_RADII, PALM_CAP_FRACTION, HandShape


def T(x, y, z):
    M = np.eye(4)
    M[:3, 3] = (x, y, z)
    return M


def R(axis, a):
    c, s = np.cos(a), np.sin(a)
    M = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    M[i, i], M[i, j], M[j, i], M[j, j] = c, -s, s, c
    return M


def S(sx, sy, sz, e=1.0):
    return np.array([[e * sx, 0, 0, 0], [0, e * sy, 0, 0], [0, 0, sz, 0], [0, 0, 1 - e, e]], float)


Z_TO_Y = R("x", -np.pi / 2)


def tables(shape: HandShape):
    """(joint_fixed (16, 4, 4), primitive C (36, 4, 4)) in HandModel's order."""
    s = shape.scale
    jf = [np.eye(4)]
    C = []
    w, L, t = (v * s for v in shape.palm)
    C.append(T(0, -L / 2, 0) @ Z_TO_Y @ S(w / 2, t / 2, L))
    C.append(T(0, -L / 2, 0) @ Z_TO_Y @ S(w / 2, t / 2, PALM_CAP_FRACTION * L))
    C.append(T(0, L / 2, 0) @ Z_TO_Y @ S(w / 2, t / 2, PALM_CAP_FRACTION * L))
    for f in range(5):
        b = np.array(shape.bases[f]) * s
        rz, ry, rx = shape.base_rotations[f]
        l0, l1, l2 = (v * s for v in shape.lengths[f])
        r = [v * shape.radius_scale[f] * s for v in DEFAULT_RADII[f]]
        jf += [T(*b) @ R("z", rz) @ R("y", ry) @ R("x", rx), T(0, l0, 0), T(0, l1, 0)]
        tip = l2 - r[3]
        spheres = [T(0, 0, 0) @ S(r[0], r[0], r[0]), S(r[1], r[1], r[1]), S(r[2], r[2], r[2]), T(0, tip, 0) @ S(r[3], r[3], r[3])]
        cones = [Z_TO_Y @ S(r[0], r[0], l0, r[1] / r[0]), Z_TO_Y @ S(r[1], r[1], l1, r[2] / r[1]),
                 Z_TO_Y @ S(r[2], r[2], tip, r[3] / r[2])]
        if f == 0:
            spheres, cones = spheres[1:], cones[1:]
        C += spheres + cones
    return np.array(jf), np.array(C)


def world_from_hand(pose):
    """(4, 4) the pose's root: rotation from its quaternion, translation from its position."""
    q = np.asarray(pose[3:7], float) / np.linalg.norm(pose[3:7])
    w, x, y, z = q
    M0 = np.eye(4)
    M0[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    M0[:3, 3] = pose[:3]
    return M0


def primitive_transforms(shape: HandShape, model, pose, side: str = "right"):
    """(36, 4, 4) unit primitive -> world for one pose: the joint chain of ``model``'s tree
    (parents, which parameters turn which joint) with this shape's fixed frames. A left hand
    is, by definition, the right hand built in the hand frame, mirrored there (x -> -x), then
    placed by the pose."""
    pose = np.asarray(pose, float)
    if side == "left":
        in_hand = primitive_transforms(shape, model, np.r_[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, pose[7:]])
        return world_from_hand(pose) @ np.diag([-1.0, 1.0, 1.0, 1.0]) @ in_hand
    jf, C = tables(shape)
    M = [world_from_hand(pose)]
    for j in range(1, 16):
        a = model.joint_abduction_param[j]
        fl = model.joint_flexion_param[j]
        local = jf[j] @ R("z", pose[a] if a >= 0 else 0.0) @ R("x", -pose[fl] if fl >= 0 else 0.0)
        M.append(M[model.joint_parent[j]] @ local)
    return np.array([M[model.primitive_joint[k]] @ C[k] for k in range(36)])


def shape_prior(shapes, centre, half_range, weight):
    """(S,) calibration's shape prior per shape: weight x sum over the dimensions whose
    half_range > 0 of ((x - centre) / half_range)^2 (the others add nothing)."""
    out = np.zeros(len(shapes))
    for s, x in enumerate(np.asarray(shapes, np.float64)):
        for d in range(len(centre)):
            if half_range[d] > 0:
                out[s] += ((x[d] - centre[d]) / half_range[d]) ** 2
    return weight * out
