"""The device buffers the pipeline stages exchange (docs/design.md, "Device buffers").

Every stage is a module-level Taichi kernel over ``ti.ndarray`` arguments: sizes (particles P,
views V, tile H x W, generations) are runtime values of the arrays, so each kernel compiles once
per backend and Taichi's offline cache hits across processes whatever the order objects are made
in. A stage reads and writes only the buffers it is handed; these named tuples say what each holds (a kernel takes
their arrays in field order and regroups them with ``ti.static(Buffers(...))``).

Shapes below use P particles (= poses), V views, H x W tile pixels, BY x BX = ceil(H / 8) x
ceil(W / 8) culling bins, K = 36 primitives, J = 16 joints, D = 27 pose parameters, G the most
generations one run may take. Lengths are millimetres, angles radians, pixels tile pixels.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import taichi as ti

from .hand import NUM_JOINTS, NUM_PRIMITIVES, HandModel
from .pose import NUM_PARAMS

mat4 = ti.math.mat4
vec3 = ti.math.vec3
ivec4 = ti.math.ivec4
vec8 = ti.types.vector(8, ti.f32)

# Kernel argument annotations of the buffers (element type, dimensions), shared by every stage.
F32_1D, F32_2D, F32_3D, F32_4D = (ti.types.ndarray(dtype=ti.f32, ndim=n) for n in (1, 2, 3, 4))
I32_1D, I32_2D, I32_3D, I32_4D, I32_5D = (ti.types.ndarray(dtype=ti.i32, ndim=n) for n in (1, 2, 3, 4, 5))
U8_3D, U8_4D = (ti.types.ndarray(dtype=ti.u8, ndim=n) for n in (3, 4))
MAT4_1D, MAT4_2D, MAT4_3D = (ti.types.ndarray(dtype=mat4, ndim=n) for n in (1, 2, 3))
VEC3_1D = ti.types.ndarray(dtype=vec3, ndim=1)
VEC8_3D = ti.types.ndarray(dtype=vec8, ndim=3)
IVEC4_3D = ti.types.ndarray(dtype=ivec4, ndim=3)

@ti.func
def pixel(V, H, W, p, v, i, j):
    """Flat index of atlas pixel (p, v, i, j) in RasterBuffers' depth / normal / prim_id, from the
    atlas size (``RasterBuffers.dims``, read once into locals by the caller)."""
    return ((p * V + v) * H + i) * W + j


#: Culling bin edge (pixels). A constant of the kernels, not a setting: every bin loop unrolls on it.
BIN = 8
#: Sums per (particle, view): sum r_s, sum (o_s XOR r_s), sum r_e, sum o_d r_e (Eq. 4), then the
#: depth term's sums over rendered pixels with a depth measurement (docs/design.md, "Depth views"):
#: sum min(|o_z - r_z|, d_M), the number of them that are also observed hand, the number of them;
#: these NUM_RENDER_SUMS are what the reduction adds up over rendered pixels. Then the observed
#: side as this particle sees it: sum o_s, and sum (o_s AND o_z > 0) in a depth view. They are the
#: view's (ObservationBuffers.view_stats) unless the objective cuts the forearm per hypothesis
#: (ObjectiveSettings.forearm_cut): then only the observed pixels in front of the particle's own
#: wrist plane count.
NUM_SUMS = 9
NUM_RENDER_SUMS = 7
S_RS, S_XOR, S_RE, S_CH, S_DSUM, S_DBOTH, S_DVALID, S_OBS, S_OBS_DEPTH = range(NUM_SUMS)
#: Hand parts: the palm and the five fingers (HandModel.primitive_part).
NUM_PARTS = 6

# Columns of ModelBuffers.joint_table and .prim_table.
J_PARENT, J_ABDUCTION, J_FLEXION = 0, 1, 2
K_JOINT, K_KIND, K_CAPPED, K_PART = 0, 1, 2, 3

# Entries of ObjectiveBuffers.params (objective settings as data: no recompile when they change).
(O_EPS, O_LAM, O_LAM_K, O_CLAMP, O_COS_EDGE, O_DEPTH_EDGE, O_NEAR, O_DEPTH_CLAMP, O_LAM_D,
 O_DEPTH_VIEW_EDGES, O_FOREARM_CUT, O_FOREARM_MARGIN, O_LAM_PRIOR, O_OCCLUSION_MARGIN) = range(14)
#: The 20 finger angles (pose entries 7..26) the prior term pulls toward (Objective.set_prior).
O_PRIOR = 14
NUM_OBJECTIVE_PARAMS = O_PRIOR + 20

# Columns of ObservationBuffers.view_stats.
V_SKIN, V_WEIGHT, V_KIND, V_HAND_DEPTH = range(4)
# Columns of ObservationBuffers.hand_bins.
HB_NO_DEPTH, HB_DEPTH, HB_Z_MIN, HB_Z_MAX = range(4)
#: View kinds (ObservationBuffers.view_stats[:, V_KIND]): colour only (Eq. 4), colour + depth (BMVC 2011).
KIND_RGB, KIND_DEPTH = 0, 1


class ModelBuffers(NamedTuple):
    """The hand model's tables (written once per model; a new model is an upload, not a compile).

    joint_table: (J, 3) i32 parent joint, abduction parameter, flexion parameter (-1: none).
    joint_fixed: (S, J) mat4 fixed local frame F_j of each joint in its parent, per hand shape.
    prim_table: (K, 4) i32 joint, kind (0 sphere / ellipsoid, 1 cylinder / cone), caps closed,
        hand part (0 palm, 1 + finger index).
    prim_shape: (S, K, 2) mat4 the primitive's C = T_local . Ts (Eq. 1) in its joint frame, and C^-1,
        per hand shape.
    S shapes: pose p is rendered with shape p mod S. Tracking has S = 1; calibration's shape
    search has one shape per particle (:func:`taichand.fk.shape_tables_kernel` writes them).
    """

    joint_table: ti.Ndarray
    joint_fixed: ti.Ndarray
    prim_table: ti.Ndarray
    prim_shape: ti.Ndarray

    @classmethod
    def allocate(cls, num_shapes: int = 1) -> "ModelBuffers":
        S = int(num_shapes)
        return cls(ti.ndarray(ti.i32, (NUM_JOINTS, 3)), ti.ndarray(mat4, (S, NUM_JOINTS)),
                   ti.ndarray(ti.i32, (NUM_PRIMITIVES, 4)), ti.ndarray(mat4, (S, NUM_PRIMITIVES, 2)))

    @property
    def num_shapes(self) -> int:
        return self.joint_fixed.shape[0]

    def upload(self, model: HandModel) -> None:
        self.joint_table.from_numpy(np.stack([model.joint_parent, model.joint_abduction_param,
                                              model.joint_flexion_param], axis=1).astype(np.int32))
        S = self.num_shapes
        self.joint_fixed.from_numpy(np.ascontiguousarray(np.broadcast_to(np.asarray(model.joint_fixed, np.float32),
                                                                          (S, NUM_JOINTS, 4, 4))))
        self.set_primitives(model.primitive_kind, model.primitive_shape, model.primitive_joint, model.primitive_capped,
                            model.primitive_part)

    def set_primitives(self, kinds, shapes, joints, capped, parts) -> None:
        shapes = np.asarray(shapes, np.float64)
        self.prim_table.from_numpy(np.stack([joints, kinds, capped, parts], axis=1).astype(np.int32))
        both = np.stack([shapes, np.linalg.inv(shapes)], axis=1).astype(np.float32)
        self.prim_shape.from_numpy(np.ascontiguousarray(np.broadcast_to(both, (self.num_shapes,) + both.shape)))


class PoseBuffers(NamedTuple):
    """poses: (P, D) f32, the particles (the PSO writes them in place). joints: (P, J) mat4
    joint -> world frames of each pose (forward kinematics, Eq. 2)."""

    poses: ti.Ndarray
    joints: ti.Ndarray

    @classmethod
    def allocate(cls, num_poses: int) -> "PoseBuffers":
        return cls(ti.ndarray(ti.f32, (num_poses, NUM_PARAMS)), ti.ndarray(mat4, (num_poses, NUM_JOINTS)))


class ViewBuffers(NamedTuple):
    """view_from_world: (V,) mat4 camera_from_world of each tile camera. intrinsics: (V, 6) f32
    fx, fy, cx, cy (tile pixels) and 1/fx, 1/fy (:func:`taichand.render.view_intrinsics`)."""

    view_from_world: ti.Ndarray
    intrinsics: ti.Ndarray

    @classmethod
    def allocate(cls, num_views: int) -> "ViewBuffers":
        return cls(ti.ndarray(mat4, (num_views,)), ti.ndarray(ti.f32, (num_views, 6)))


class RasterBuffers(NamedTuple):
    """Per-generation render state and the atlas of P x V tiles.

    quadric: (P, V, K) mat4 each primitive's quadric in its view's camera frame.
    zw_rows: (P, V, K) vec8 the z and w rows of the camera -> unit-primitive transform (clipping).
    rect: (P, V, K) ivec4 the primitive's screen box i0, i1, j0, j1 (inclusive; empty if i0 > i1).
    bin_count: (P, V, BY, BX) i32 and bin_list: (P, V, BY, BX, K) i32 the primitives whose boxes
        meet each 8 x 8 bin, in ascending order.
    dims: (4,) i32 the atlas size P, V, H, W.
    depth: (P V H W,) f32 mm along the ray (1e30 where empty). normal: (P V H W,) vec3 unit world
        normal (unwritten where empty). prim_id: (P V H W,) i32 front primitive, -1 where empty.
        The atlas is stored flat, pixel (p, v, i, j) at ((p V + v) H + i) W + j (:func:`pixel`);
        with the strides in locals a 4-neighbour is one add away, where a 4-D ndarray recomputes
        the index from its runtime shape at every access (a stencil read 7.1-7.3 ms as 4-D ndarray,
        2.9-3.0 ms flat, 1.2-1.5 ms as a fixed-size field; 128 x 4 x 64 x 64, this machine).
    """

    quadric: ti.Ndarray
    zw_rows: ti.Ndarray
    rect: ti.Ndarray
    bin_count: ti.Ndarray
    bin_list: ti.Ndarray
    dims: ti.Ndarray
    depth: ti.Ndarray
    normal: ti.Ndarray
    prim_id: ti.Ndarray

    @classmethod
    def allocate(cls, num_poses: int, num_views: int, height: int, width: int) -> "RasterBuffers":
        P, V, H, W, K = num_poses, num_views, height, width, NUM_PRIMITIVES
        BY, BX = -(-H // BIN), -(-W // BIN)
        N = P * V * H * W
        dims = ti.ndarray(ti.i32, (4,))
        dims.from_numpy(np.array([P, V, H, W], np.int32))
        return cls(ti.ndarray(mat4, (P, V, K)), ti.ndarray(vec8, (P, V, K)), ti.ndarray(ivec4, (P, V, K)),
                   ti.ndarray(ti.i32, (P, V, BY, BX)), ti.ndarray(ti.i32, (P, V, BY, BX, K)), dims,
                   ti.ndarray(ti.f32, (N,)), ti.ndarray(vec3, (N,)), ti.ndarray(ti.i32, (N,)))


class ObservationBuffers(NamedTuple):
    """The observation tiles of one multiframe.

    skin: (V H W,) f32 o_s, 0 / 1 (in a depth view the hand mask o_m: skin within the depth band).
    dist: (V H W,) f32 o_d, distance to the nearest observed edge in tile pixels, clamped.
    depth: (V H W,) f32 observed depth o_z, mm of z along the view's optical axis, 0 = no
    measurement (all 0 in a colour-only view). All three flat like the atlas, tile pixel (v, i, j)
    at (v H + i) W + j.
    view_stats: (V, 4) f32 sum o_s, the view's weight in Eq. 3, its kind (KIND_RGB / KIND_DEPTH)
    and the number of hand pixels with a depth measurement, sum (o_m AND o_z > 0).
    rest_views: (V + 1,) i32 the number n of views whose tiles the reduction pass after the cast
    reads (on the CPU's bins schedule all but the depth views reduced inside the cast,
    :func:`taichand.objective.fused_view`), then those n view indices; written with view_stats.
    hand_bins: (V, BY, BX, 4) f32 per 8 x 8 bin of each tile, its observed hand pixels without
    and with a depth measurement and the least and greatest measured z (mm; 1e30 / 0 when none):
    what the per-hypothesis forearm cut counts whole bins with
    (:func:`taichand.objective.add_forearm_bin`). Written with the tiles.
    """

    skin: ti.Ndarray
    dist: ti.Ndarray
    depth: ti.Ndarray
    view_stats: ti.Ndarray
    rest_views: ti.Ndarray
    hand_bins: ti.Ndarray

    @classmethod
    def allocate(cls, num_views: int, height: int, width: int) -> "ObservationBuffers":
        n = num_views * height * width
        BY, BX = -(-height // BIN), -(-width // BIN)
        return cls(ti.ndarray(ti.f32, (n,)), ti.ndarray(ti.f32, (n,)), ti.ndarray(ti.f32, (n,)),
                   ti.ndarray(ti.f32, (num_views, 4)), ti.ndarray(ti.i32, (num_views + 1,)),
                   ti.ndarray(ti.f32, (num_views, BY, BX, 4)))


class ScoreBuffers(NamedTuple):
    """sums: (P, V, NUM_SUMS) f32 the Eq. 4 and depth sums, then the observed sums as each
    particle sees them (S_OBS, S_OBS_DEPTH). part_sums: (P, V, 6, NUM_SUMS) f32 the rendered sums
    split by the hand part seen at each pixel, with the XOR column as sum over r_s of (1 - 2 o_s)
    and the observed columns 0 (written when the objective's part-sums flag is on). E: (P,) f32
    the objective (Eq. 3)."""

    sums: ti.Ndarray
    part_sums: ti.Ndarray
    E: ti.Ndarray

    @classmethod
    def allocate(cls, num_poses: int, num_views: int) -> "ScoreBuffers":
        return cls(ti.ndarray(ti.f32, (num_poses, num_views, NUM_SUMS)),
                   ti.ndarray(ti.f32, (num_poses, num_views, NUM_PARTS, NUM_SUMS)), ti.ndarray(ti.f32, (num_poses,)))


class SwarmBuffers(NamedTuple):
    """PSO state (Sec. 2.4). x: (P, D) f32 positions (the pose batch when the swarm drives the
    objective). v: (P, D) velocities. pbest: (P, D) personal bests. pbest_score: (P,) their scores.
    box: (3, D) f32 the global best, lower and upper bounds. best: (1 + G,) f32 the global best's
    score, then the best score after each generation."""

    x: ti.Ndarray
    v: ti.Ndarray
    pbest: ti.Ndarray
    pbest_score: ti.Ndarray
    box: ti.Ndarray
    best: ti.Ndarray

    @classmethod
    def allocate(cls, num_particles: int, dim: int, max_generations: int, positions=None) -> "SwarmBuffers":
        P, D = num_particles, dim
        x = positions if positions is not None else ti.ndarray(ti.f32, (P, D))
        return cls(x, ti.ndarray(ti.f32, (P, D)), ti.ndarray(ti.f32, (P, D)), ti.ndarray(ti.f32, (P,)),
                   ti.ndarray(ti.f32, (3, D)), ti.ndarray(ti.f32, (1 + max_generations,)))


class RecombinationBuffers(NamedTuple):
    """Finger recombination's proposal. proposal: (D,) f32 the pose. choice: (8,) i32 the particle
    each part came from (0: palm = base particle, 1..5 fingers), then ``changed`` (1 when a finger
    comes from another particle) and whether recombination runs at all. predicted: (1,) f32 the
    approximate E of the proposal. total: (V, NUM_SUMS) f32 scratch (the running sums)."""

    proposal: ti.Ndarray
    choice: ti.Ndarray
    predicted: ti.Ndarray
    total: ti.Ndarray

    @classmethod
    def allocate(cls, num_views: int) -> "RecombinationBuffers":
        return cls(ti.ndarray(ti.f32, (NUM_PARAMS,)), ti.ndarray(ti.i32, (8,)), ti.ndarray(ti.f32, (1,)),
                   ti.ndarray(ti.f32, (num_views, NUM_SUMS)))


#: RecombinationBuffers.choice slots after the six parts.
C_CHANGED, C_ENABLED = 6, 7
