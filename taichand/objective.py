"""The objective E(h, M) of Eq. 3-5, for all P hypotheses at once, in Taichi.

Cue-map generation and reduction (paper Sec. 2.5) are one pass over the atlas: per (particle,
view, 8 x 8 bin) a thread walks the bin, derives the rendered edge r_e of each pixel from the
rendered silhouette, primitive ids, normals and depths of its 4-neighbourhood, and accumulates
sum r_s, sum (o_s XOR r_s), sum r_e and sum (o_d * r_e); one atomic add per bin and sum folds
the bins into the tile's sums. The per-view sum o_s is computed once per multiframe.

Eq. 4's second numerator is the chamfer term sum(o_d * r_e) (docs/design.md: the printed
o_d * r_s is a typo), with o_d in tile pixels and clamped to ``dist_clamp``.

The settings travel as data (:data:`taichand.buffers.O_EPS` ...), so changing them, like
changing any size, compiles nothing.
"""
import functools
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from .buffers import (BIN, F32_1D, F32_2D, F32_3D, F32_4D, I32_1D, I32_2D, I32_4D, I32_5D, IVEC4_3D, K_PART,
                      KIND_DEPTH, KIND_RGB, MAT4_1D, MAT4_2D, MAT4_3D, ModelBuffers, NUM_OBJECTIVE_PARAMS, NUM_PARTS,
                      NUM_RENDER_SUMS, NUM_SUMS, O_CLAMP, O_COS_EDGE, O_DEPTH_CLAMP, O_DEPTH_EDGE, O_DEPTH_VIEW_EDGES,
                      O_EPS, O_FOREARM_CUT, O_FOREARM_MARGIN, O_LAM, O_LAM_D, O_LAM_K, O_LAM_PRIOR, O_NEAR, O_OCCLUSION_MARGIN, O_PRIOR,
                      ObservationBuffers,
                      HB_DEPTH, HB_NO_DEPTH, HB_Z_MAX, HB_Z_MIN, PoseBuffers, RasterBuffers, S_CH, S_DBOTH, S_DSUM,
                      S_DVALID, S_OBS, S_OBS_DEPTH, S_RE, S_RS,
                      S_XOR, ScoreBuffers, U8_4D, V_HAND_DEPTH, V_KIND, V_SKIN, V_WEIGHT, VEC3_1D, VEC8_3D,
                      ViewBuffers, pixel)
from .backend import light_loops_serial, runs_on_cpu
from .fk import joints_loop
from .launch import PreparedLaunches
from .pose import index as pose_index
from .render import TileRenderer, cast_bin, render_loops, setup_loops, shade_bin
from .shape import WRIST_BELOW_PALM_FRACTION

#: The wrist keypoint's hand-frame y over the palm cylinder's wrist-end y (HandModel: the palm
#: runs from -L/2 to L/2, the wrist keypoint sits WRIST_BELOW_PALM_FRACTION L below it).
WRIST_OVER_PALM_END = 1.0 + 2.0 * WRIST_BELOW_PALM_FRACTION
#: How far (mm) a bin's bound on a . q must clear the wrist plane before the bin counts as a
#: whole: float32 rounding of the bound and of the per-pixel test differ by far less.
BOUND_SLACK_MM = 0.05

#: Pose indices of the base abduction of index, middle, ring, little (kc pairs are neighbours).
ABDUCTION_INDEX = tuple(pose_index(f"{f}_base_abduction") for f in ("index", "middle", "ring", "little"))
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


@ti.func
def view_distance(obs_skin_sum, rs, xor, re, ch, eps, lam, clamp):
    """Eq. 4 for one view from its sums: sum o_s, sum r_s, sum (o_s XOR r_s), sum r_e, sum o_d r_e.
    No rendered edge where skin is seen costs the clamp as chamfer mean (see ObjectiveSettings)."""
    return xor / (obs_skin_sum + rs + eps) + lam * chamfer_mean(obs_skin_sum, re, ch, eps, clamp)


@ti.func
def chamfer_mean(obs_skin_sum, re, ch, eps, clamp):
    chamfer = ch / (re + eps)
    if re < 0.5 and obs_skin_sum > 0.0:
        chamfer = clamp
    return chamfer


@ti.func
def depth_view_distance(obs_hand_sum, obs_hand_depth, rs, xor, re, ch, dsum, dboth, dvalid, eps, lam, clamp,
                        d_max, lam_d, edge_weight):
    """BMVC 2011's D for one depth view from its sums (docs/design.md, "Depth views"): the clamped
    depth difference averaged over the pixels with a measurement that are hand in either map,
    plus lam_d (1 - Dice) of the masks, plus ``edge_weight`` x Eq. 4's edge term.

    Observed hand with a measurement that no hypothesis pixel covers costs d_max each
    (obs_hand_depth - dboth of them); pixels without a measurement carry no depth and are left
    out of both the depth numerator and its denominator (they keep their vote in the masks)."""
    both = 0.5 * (obs_hand_sum + rs - xor)
    either = 0.5 * (obs_hand_sum + rs + xor)
    unmatched = ti.max(obs_hand_depth - dboth, 0.0)
    depth_term = (dsum + d_max * unmatched) / (dvalid + unmatched + eps)
    dice = 1.0 - 2.0 * both / (both + either + eps)
    e = depth_term + lam_d * dice
    if edge_weight > 0.0:
        e += edge_weight * lam * chamfer_mean(obs_hand_sum, re, ch, eps, clamp)
    return e


@ti.func
def view_score(obs: ti.template(), params: ti.template(), v, s):
    """The unweighted distance of view v from its sums ``s`` (a NUM_SUMS vector; S_XOR holds
    sum (o_s XOR r_s), S_OBS and S_OBS_DEPTH the observed sums): Eq. 4 for a colour view, BMVC
    2011's D for a depth view."""
    eps, lam, clamp = params[O_EPS], params[O_LAM], params[O_CLAMP]
    e = 0.0
    if obs.view_stats[v, V_KIND] == KIND_DEPTH:
        e = depth_view_distance(s[S_OBS], s[S_OBS_DEPTH], s[S_RS], s[S_XOR],
                                s[S_RE], s[S_CH], s[S_DSUM], s[S_DBOTH], s[S_DVALID], eps, lam, clamp,
                                params[O_DEPTH_CLAMP], params[O_LAM_D], params[O_DEPTH_VIEW_EDGES])
    else:
        e = view_distance(s[S_OBS], s[S_RS], s[S_XOR], s[S_RE], s[S_CH], eps, lam, clamp)
    return e


@ti.func
def kc_penalty(abd):
    """Eq. 5 from the base abductions (index, middle, ring, little): sum of -phi where phi < 0."""
    total = 0.0
    for a in ti.static(range(3)):
        phi = abd[a] - abd[a + 1]
        if phi < 0.0:
            total -= phi
    return total


@ti.func
def kc_of(poses: ti.template(), p):
    """Eq. 5 of pose p."""
    return kc_penalty(ti.Vector([poses[p, ABDUCTION_INDEX[a]] for a in ti.static(range(4))], ti.f32))


@dataclass(frozen=True)
class ObjectiveSettings:
    """lam: edge-term weight (Eq. 4). lam_k: kc weight (Eq. 3). eps: the denominators' epsilon.
    edge_angle_deg / edge_depth_mm: a rendered pixel is an edge where a 4-neighbour shows another
    primitive whose normal turns more than this angle or whose depth jumps more than this, or where
    the silhouette ends. dist_clamp: o_d clamp in tile pixels. part_sums: also split the sums by
    hand part (palm, each finger) by the primitive seen at each pixel (for finger recombination).
    forearm_cut: in a depth view, an observed hand pixel whose measured point lies more than
    forearm_margin_mm behind the hypothesis' own wrist plane (through its wrist keypoint, normal
    to its palm's long axis) is forearm, not hand, for that hypothesis: each hypothesis cuts the
    arm where it puts the wrist, so a pose that slides down the arm must explain the arm it
    uncovers (docs/design.md section 9). Pixels without a measurement stay hand.
    occlusion_margin_mm: in a depth view with the forearm cut, a rendered pixel whose observed
    point the hypothesis takes for forearm (observed hand behind its wrist plane) and which lies
    more than this nearer the camera than the rendered surface is hidden by the arm, which the
    model does not draw (a camera on the elbow's side): it counts as not rendered, neither a
    depth difference nor a miss of the masks. 0 = off (BMVC 2011's D, where such a pixel costs
    the clamp and a Dice miss). Other observed surfaces in front (a finger before the palm, a
    wall) still count. docs/design.md section 9, "Occluders", has the measurements.

    A hypothesis that renders no edge in a view that observes skin is charged the clamp as its
    chamfer mean: Eq. 4's ratio is 0/eps there, which made "render nothing" (E = 1 per view) beat
    every visible pose whose chamfer mean exceeds 0.1 px, and swarms escaped out of the tiles."""

    lam: float = 10.0
    lam_k: float = 10.0
    eps: float = 1e-6
    edge_angle_deg: float = 45.0
    edge_depth_mm: float = 10.0
    dist_clamp: float = 5.0
    part_sums: bool = False
    depth_clamp_mm: float = 40.0
    lam_d: float = 20.0
    depth_view_edges: float = 0.0
    forearm_cut: bool = False
    forearm_margin_mm: float = 0.0
    occlusion_margin_mm: float = 40.0

    def __post_init__(self):
        for name in ("lam", "lam_k", "eps", "edge_depth_mm", "dist_clamp", "depth_clamp_mm", "lam_d", "depth_view_edges",
                     "forearm_margin_mm", "occlusion_margin_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"ObjectiveSettings.{name} must be a finite number >= 0, got {v!r}")

    def params(self, near: float) -> np.ndarray:
        """The settings as the kernels read them (:data:`taichand.buffers.O_EPS` ...)."""
        out = np.zeros(NUM_OBJECTIVE_PARAMS, np.float32)
        out[[O_EPS, O_LAM, O_LAM_K, O_CLAMP, O_COS_EDGE, O_DEPTH_EDGE, O_NEAR, O_DEPTH_CLAMP, O_LAM_D,
             O_DEPTH_VIEW_EDGES, O_FOREARM_CUT, O_FOREARM_MARGIN, O_OCCLUSION_MARGIN]] = (
            self.eps, self.lam, self.lam_k, self.dist_clamp, math.cos(math.radians(self.edge_angle_deg)),
            self.edge_depth_mm, near, self.depth_clamp_mm, self.lam_d, self.depth_view_edges,
            1.0 if self.forearm_cut else 0.0, self.forearm_margin_mm, self.occlusion_margin_mm)
        return out


# ---------------------------------------------------------------------- rendered edges
@ti.func
def is_edge(r: ti.template(), H, W, q, i, j, cos_t, depth_t) -> ti.i32:
    """Whether atlas pixel (i, j) of a tile, at flat index q (:func:`taichand.buffers.pixel`), is a
    rendered edge r_e; H x W the tile size."""
    k = r.prim_id[q]
    e = 0
    if k >= 0:
        n = r.normal[q]
        d = r.depth[q]
        for t in ti.static(range(4)):
            ni = i + ti.static(_NEIGHBOURS[t][0])
            nj = j + ti.static(_NEIGHBOURS[t][1])
            if ni >= 0 and ni < H and nj >= 0 and nj < W:
                qn = q + ti.static(_NEIGHBOURS[t][0]) * W + ti.static(_NEIGHBOURS[t][1])
                kn = r.prim_id[qn]
                if kn < 0:
                    e = 1
                elif kn != k:
                    if n.dot(r.normal[qn]) < cos_t or ti.abs(d - r.depth[qn]) > depth_t:
                        e = 1
    return e


@ti.kernel
def _edge_map(dims: I32_1D, depth: F32_1D,
              normal: VEC3_1D, prim_id: I32_1D,
              out: U8_4D, cos_t: ti.f32, depth_t: ti.f32):
    r = ti.static(RasterBuffers(None, None, None, None, None, dims, depth, normal, prim_id))
    V, H, W = dims[1], dims[2], dims[3]
    for p, v, i, j in ti.ndrange(out.shape[0], out.shape[1], out.shape[2], out.shape[3]):
        out[p, v, i, j] = ti.u8(is_edge(r, H, W, pixel(V, H, W, p, v, i, j), i, j, cos_t, depth_t))


class EdgeDetector:
    """Rendered edges r_e from a renderer's atlas (for full-frame maps and overlays)."""

    def __init__(self, renderer: TileRenderer, settings: ObjectiveSettings):
        self.r = renderer
        self.cos_t = float(math.cos(math.radians(settings.edge_angle_deg)))
        self.depth_t = float(settings.edge_depth_mm)
        self._map = None

    def edge_map(self) -> np.ndarray:
        """(P, V, H, W) uint8 0/1 rendered edges of the current atlas."""
        r = self.r
        if self._map is None:
            self._map = ti.ndarray(ti.u8, (r.P, r.V, r.H, r.W))
        _edge_map(r.raster.dims, r.raster.depth, r.raster.normal, r.raster.prim_id, self._map, self.cos_t, self.depth_t)
        return self._map.to_numpy()


# ---------------------------------------------------------------------- observation upload (host path)
@ti.func
def hand_bins_loop(obs: ti.template(), H, W):
    """obs.hand_bins from the observation tiles (H x W each): per 8 x 8 bin its observed hand
    pixels without and with a measurement and their z range."""
    for v, by, bx in ti.ndrange(obs.hand_bins.shape[0], obs.hand_bins.shape[1], obs.hand_bins.shape[2]):
        n0, n1, z0, z1 = 0.0, 0.0, 1e30, 0.0
        for i in range(by * BIN, ti.min(by * BIN + BIN, H)):
            for j in range(bx * BIN, ti.min(bx * BIN + BIN, W)):
                o = (v * H + i) * W + j
                if obs.skin[o] > 0.0:
                    z = obs.depth[o]
                    if z > 0.0:
                        n1 += 1.0
                        z0 = ti.min(z0, z)
                        z1 = ti.max(z1, z)
                    else:
                        n0 += 1.0
        obs.hand_bins[v, by, bx, HB_NO_DEPTH] = n0
        obs.hand_bins[v, by, bx, HB_DEPTH] = n1
        obs.hand_bins[v, by, bx, HB_Z_MIN] = z0
        obs.hand_bins[v, by, bx, HB_Z_MAX] = z1


@ti.kernel
def _upload_observation(skin: F32_3D, dist: F32_3D, depth: F32_3D,
                        weight: F32_1D, kind: F32_1D,
                        obs_skin: F32_1D, obs_dist: F32_1D, obs_depth: F32_1D,
                        view_stats: F32_2D, rest_views: I32_1D, hand_bins: F32_4D, params: F32_1D, clamp: ti.f32):
    # One launch per multiframe: tiles thresholded and clamped, weights, per-view sum o_s, one
    # serial pass per view summing in a local (no atomics, no result that depends on their order).
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for v in range(skin.shape[0]):
        total, hand_depth = 0.0, 0.0
        for i in range(skin.shape[1]):
            for j in range(skin.shape[2]):
                s = 1.0 if skin[v, i, j] > 0.5 else 0.0
                z = ti.max(depth[v, i, j], 0.0)
                q = (v * skin.shape[1] + i) * skin.shape[2] + j
                obs_skin[q] = s
                obs_dist[q] = ti.min(dist[v, i, j], clamp)
                obs_depth[q] = z
                total += s
                if z > 0.0:
                    hand_depth += s
        view_stats[v, V_SKIN] = total
        view_stats[v, V_WEIGHT] = weight[v]
        view_stats[v, V_KIND] = kind[v]
        view_stats[v, V_HAND_DEPTH] = hand_depth
    obs = ti.static(ObservationBuffers(obs_skin, obs_dist, obs_depth, view_stats, rest_views, hand_bins))
    list_rest_views(obs, params)
    hand_bins_loop(obs, skin.shape[1], skin.shape[2])


# ---------------------------------------------------------------------- reduction and score
@ti.func
def cuts_forearm(obs: ti.template(), params: ti.template(), v) -> ti.i32:
    """Whether view v's observed hand is cut per hypothesis at its wrist (a depth view, with
    ObjectiveSettings.forearm_cut)."""
    return obs.view_stats[v, V_KIND] == KIND_DEPTH and params[O_FOREARM_CUT] > 0.0


@ti.func
def wrist_plane(model: ti.template(), pose: ti.template(), views: ti.template(), params: ti.template(), p, v):
    """Pose p's wrist plane in view v's camera frame, (a, c): a camera-frame point q is forearm
    when a . q < c (a the palm's long axis, wrist -> fingers, unit; c = a . wrist - margin). The
    wrist keypoint from the palm primitive's C (primitive 0, its wrist end at hand-frame y =
    C[1, 3]) of pose p's shape."""
    y = model.prim_shape[p % model.prim_shape.shape[0], 0, 0][1, 3] * WRIST_OVER_PALM_END
    M = views.view_from_world[v] @ pose.joints[p, 0]
    a = ti.Vector([M[0, 1], M[1, 1], M[2, 1]], ti.f32)
    w = ti.Vector([M[0, 3] + y * M[0, 1], M[1, 3] + y * M[1, 1], M[2, 3] + y * M[2, 1]], ti.f32)
    return a, a.dot(w) - params[O_FOREARM_MARGIN]


@ti.func
def clear_sums_loop(model: ti.template(), pose: ti.template(), views: ti.template(), obs: ti.template(),
                    r: ti.template(), scores: ti.template(), params: ti.template(), parts: ti.template(),
                    forearm: ti.template()):
    """The sums of the atlas' poses' tiles to their start: the observed sums each pose sees
    (S_OBS, S_OBS_DEPTH, and sum o_s in the XOR slot, see :func:`reduce_bin`), the rest 0. A view
    that :func:`cuts_forearm` starts its observed sums at 0 and each 8 x 8 bin adds the observed
    hand it holds in front of the pose's wrist plane (:func:`add_forearm_bin`): in a loop of its
    own with ``forearm``, else inside the cast (:func:`cast_reduce_bins_loop`). Any other view
    takes its view_stats. The clearing is too light to run in parallel on CPUs."""
    P = r.dims[0]
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for p, v in ti.ndrange(P, scores.sums.shape[1]):
        for k in ti.static(range(NUM_SUMS)):
            scores.sums[p, v, k] = 0.0
        if not cuts_forearm(obs, params, v):
            o_sum = obs.view_stats[v, V_SKIN]
            scores.sums[p, v, S_XOR] = o_sum
            scores.sums[p, v, S_OBS] = o_sum
            scores.sums[p, v, S_OBS_DEPTH] = obs.view_stats[v, V_HAND_DEPTH]
        if ti.static(parts):
            for g, k in ti.ndrange(NUM_PARTS, NUM_SUMS):
                scores.part_sums[p, v, g, k] = 0.0
    if ti.static(forearm):
        for p, v, by, bx in ti.ndrange(P, scores.sums.shape[1], obs.hand_bins.shape[1], obs.hand_bins.shape[2]):
            if cuts_forearm(obs, params, v):
                add_forearm_bin(model, pose, views, obs, r, scores, params, p, v, by, bx)


@ti.func
def add_forearm_bin(model: ti.template(), pose: ti.template(), views: ti.template(), obs: ti.template(),
                    r: ti.template(), scores: ti.template(), params: ti.template(), p, v, by, bx):
    """Adds to tile (p, v)'s observed sums (S_OBS, S_OBS_DEPTH, S_XOR) the observed hand of bin
    (by, bx) in front of pose p's wrist plane: pixels without a measurement count for every
    pose; a bin wholly in front of the plane or wholly behind it by its z range
    (ObservationBuffers.hand_bins) counts at once, only bins the plane crosses pixel by pixel.
    The counts are whole numbers, so their atomic sum is exact in any order."""
    H, W = r.dims[2], r.dims[3]
    o_sum = obs.hand_bins[v, by, bx, HB_NO_DEPTH]  # no measurement: hand for every pose
    o_depth = 0.0
    n = obs.hand_bins[v, by, bx, HB_DEPTH]
    if n > 0.0:
        a, c = wrist_plane(model, pose, views, params, p, v)
        cx, cy = views.intrinsics[v, 2], views.intrinsics[v, 3]
        ifx, ify = views.intrinsics[v, 4], views.intrinsics[v, 5]
        i0, j0 = by * BIN, bx * BIN
        i1, j1 = ti.min(i0 + BIN, H) - 1, ti.min(j0 + BIN, W) - 1
        # a . q = z (a0 dx + a1 dy + a2) over the bin: bilinear in z and the affine
        # L(dx, dy), so its range is at the corners of z's and L's ranges.
        dxa, dxb = a[0] * (ti.f32(j0) - cx) * ifx, a[0] * (ti.f32(j1) - cx) * ifx
        dya, dyb = a[1] * (ti.f32(i0) - cy) * ify, a[1] * (ti.f32(i1) - cy) * ify
        l0 = a[2] + ti.min(dxa, dxb) + ti.min(dya, dyb)
        l1 = a[2] + ti.max(dxa, dxb) + ti.max(dya, dyb)
        z0, z1 = obs.hand_bins[v, by, bx, HB_Z_MIN], obs.hand_bins[v, by, bx, HB_Z_MAX]
        lo = ti.min(ti.min(z0 * l0, z0 * l1), ti.min(z1 * l0, z1 * l1))
        hi = ti.max(ti.max(z0 * l0, z0 * l1), ti.max(z1 * l0, z1 * l1))
        if lo >= c + BOUND_SLACK_MM:  # the whole bin in front of the wrist
            o_sum += n
            o_depth += n
        elif hi >= c - BOUND_SLACK_MM:  # the plane crosses it: pixel by pixel
            for i in range(i0, i1 + 1):
                dy = (ti.f32(i) - cy) * ify
                for j in range(j0, j1 + 1):
                    o = (v * H + i) * W + j
                    z = obs.depth[o]
                    if obs.skin[o] > 0.0 and z > 0.0:
                        if not forearm_pixel(a, c, z, (ti.f32(j) - cx) * ifx, dy):
                            o_sum += 1.0
                            o_depth += 1.0
    if o_sum > 0.0:
        scores.sums[p, v, S_XOR] += o_sum
        scores.sums[p, v, S_OBS] += o_sum
        scores.sums[p, v, S_OBS_DEPTH] += o_depth


@ti.func
def forearm_pixel(a, c, z, dx, dy) -> ti.i32:
    """Whether a pixel with measured depth z (> 0) and normalized ray (dx, dy, 1) lies behind the
    wrist plane (a, c) of :func:`wrist_plane`."""
    return z * (a[0] * dx + a[1] * dy + a[2]) < c


@ti.func
def fused_view(obs: ti.template(), params: ti.template(), v) -> ti.i32:
    """Whether view v is reduced inside the bins cast (:func:`cast_reduce_bins_loop`): a depth
    view whose D leaves the edge term out reads no neighbour of a pixel and no normal."""
    return obs.view_stats[v, V_KIND] == KIND_DEPTH and params[O_DEPTH_VIEW_EDGES] <= 0.0


@ti.func
def list_rest_views(obs: ti.template(), params: ti.template()):
    """obs.rest_views from the view kinds just written to obs.view_stats: the views that
    :func:`fused_view` leaves to the reduction pass after the cast (one serial task)."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        n = 0
        for v in range(obs.view_stats.shape[0]):
            if not fused_view(obs, params, v):
                obs.rest_views[1 + n] = v
                n += 1
        obs.rest_views[0] = n


@ti.func
def reduce_bin(model: ti.template(), pose: ti.template(), views: ti.template(), obs: ti.template(), r: ti.template(),
               scores: ti.template(), params: ti.template(), parts: ti.template(), p, v, by, bx,
               from_hits: ti.template()):
    """Adds the sums of one 8 x 8 bin of tile (p, v) to the tile's (and, with ``parts``, its
    hand parts') sums: a colour view's four (:func:`reduce_colour_bin`), a depth view's seven
    (:func:`reduce_depth_bin`, which ``from_hits`` reads unshaded)."""
    if ti.static(from_hits):
        reduce_depth_bin(model, pose, views, obs, r, scores, params, parts, p, v, by, bx, True)
    else:
        if obs.view_stats[v, V_KIND] == KIND_DEPTH:
            reduce_depth_bin(model, pose, views, obs, r, scores, params, parts, p, v, by, bx, False)
        else:
            reduce_colour_bin(model, obs, r, scores, params, parts, p, v, by, bx)


assert (S_RS, S_XOR, S_RE, S_CH) == (0, 1, 2, 3)  # reduce_colour_bin's four sums


@ti.func
def reduce_colour_bin(model: ti.template(), obs: ti.template(), r: ti.template(), scores: ti.template(),
                      params: ti.template(), parts: ti.template(), p, v, by, bx):
    """:func:`reduce_depth_bin`'s sums for a colour view, which has only Eq. 4's four (S_RS,
    S_XOR, S_RE, S_CH; the depth sums stay as cleared): the same additions in the same pixel
    order, so the same bits, without the depth view's branches and zero terms (the colour
    reduction took 25 % longer with them than with four sums, measured at 128 x 4 x 64)."""
    V, H, W = r.dims[1], r.dims[2], r.dims[3]
    cos_t, depth_t = params[O_COS_EDGE], params[O_DEPTH_EDGE]
    rs, xor, re, ch = 0.0, 0.0, 0.0, 0.0
    part_acc = ti.Matrix.zero(ti.f32, NUM_PARTS, 4)
    y0, x0 = by * BIN, bx * BIN
    tile = pixel(V, H, W, p, v, 0, 0)
    for i in range(y0, ti.min(y0 + BIN, H)):
        # Not unrolled: the row's 8 columns as straight-line code made the reduction 5 % faster
        # (4.54-4.86 -> 4.30-4.33 ms at 128 x 4 x 64) but doubled the first start's compile
        # (tracker + first frame with an empty offline cache 15.7 -> 31.5 s; docs/design.md
        # section 7).
        for j in range(x0, ti.min(x0 + BIN, W)):
            q = tile + i * W + j
            k = r.prim_id[q]
            if k >= 0:
                o = (v * H + i) * W + j
                x_xor = 1.0 - 2.0 * obs.skin[o]
                x_re, x_ch = 0.0, 0.0
                if is_edge(r, H, W, q, i, j, cos_t, depth_t):
                    x_re, x_ch = 1.0, obs.dist[o]
                rs += 1.0
                xor += x_xor
                re += x_re
                ch += x_ch
                if ti.static(parts):
                    g = model.prim_table[k, K_PART]
                    part_acc[g, 0] += 1.0
                    part_acc[g, 1] += x_xor
                    part_acc[g, 2] += x_re
                    part_acc[g, 3] += x_ch
    if ti.static(parts):
        for g in ti.static(range(NUM_PARTS)):
            for m in ti.static(range(4)):
                if part_acc[g, m] != 0.0:
                    scores.part_sums[p, v, g, m] += part_acc[g, m]  # S_RS .. S_CH are 0 .. 3
    scores.sums[p, v, S_RS] += rs
    scores.sums[p, v, S_XOR] += xor
    scores.sums[p, v, S_RE] += re
    scores.sums[p, v, S_CH] += ch


@ti.func
def reduce_depth_bin(model: ti.template(), pose: ti.template(), views: ti.template(), obs: ti.template(),
                     r: ti.template(), scores: ti.template(), params: ti.template(), parts: ti.template(), p, v, by,
                     bx, from_hits: ti.template()):
    """Adds the sums of one shaded 8 x 8 bin of tile (p, v) to the tile's (and, with ``parts``,
    its hand parts') sums: one atomic add per sum. ``from_hits``: the bin is read as the cast
    leaves it, unshaded (hit = 3 k + surface, the ray parameter), for a view without the edge
    test; its depth is turned into z with the same operations as shading and then reducing would
    apply, so the sums are the same bits. In a view that :func:`cuts_forearm`, o_s is 0 at the
    observed pixels behind pose p's wrist plane (the test :func:`add_forearm_bin` counts with)."""
    V, H, W = r.dims[1], r.dims[2], r.dims[3]
    cos_t, depth_t, d_max = params[O_COS_EDGE], params[O_DEPTH_EDGE], params[O_DEPTH_CLAMP]
    occ_margin = params[O_OCCLUSION_MARGIN]
    with_depth = obs.view_stats[v, V_KIND] == KIND_DEPTH
    # A depth view's D leaves Eq. 4's edge term out by default: its edge sums would go
    # unread, and the edge test is most of a pixel's work here.
    with_edges = not with_depth or params[O_DEPTH_VIEW_EDGES] > 0.0
    cut = cuts_forearm(obs, params, v)
    a, c = ti.Vector.zero(ti.f32, 3), 0.0
    if cut:
        a, c = wrist_plane(model, pose, views, params, p, v)
    # The tile camera's centre and inverse focals in locals: per pixel only the ray's
    # norm is computed, from the row's and the column's offsets.
    cx, cy = views.intrinsics[v, 2], views.intrinsics[v, 3]
    ifx, ify = views.intrinsics[v, 4], views.intrinsics[v, 5]
    acc = ti.Vector.zero(ti.f32, NUM_RENDER_SUMS)
    part_acc = ti.Matrix.zero(ti.f32, NUM_PARTS, NUM_RENDER_SUMS)
    y0, x0 = by * BIN, bx * BIN
    tile = pixel(V, H, W, p, v, 0, 0)
    for i in range(y0, ti.min(y0 + BIN, H)):
        dy = (ti.f32(i) - cy) * ify
        for j in range(x0, ti.min(x0 + BIN, W)):
            q = tile + i * W + j
            k = r.prim_id[q]
            if ti.static(from_hits):
                k = k // 3 if k >= 0 else -1
            if k >= 0:
                o = (v * H + i) * W + j
                x = ti.Vector.zero(ti.f32, NUM_RENDER_SUMS)
                o_s = obs.skin[o]
                oz = 0.0
                dx = 0.0
                arm = 0  # observed hand that this hypothesis takes for forearm
                if with_depth:
                    oz = obs.depth[o]
                    dx = (ti.f32(j) - cx) * ifx
                    if cut and o_s > 0.0 and oz > 0.0:
                        if forearm_pixel(a, c, oz, dx, dy):
                            o_s = 0.0
                            arm = 1
                rz = 0.0
                if with_depth and oz > 0.0:
                    along = r.depth[q]
                    if ti.static(from_hits):  # shade_pixel's depth along the ray, from the ray parameter
                        along = along * ti.sqrt(dx * dx + dy * dy + 1.0)
                    rz = along * ti.rsqrt(1.0 + dx * dx + dy * dy)
                # Hidden behind the forearm, nearer than the margin: not rendered (occlusion_margin_mm).
                seen = 1
                if occ_margin > 0.0 and arm == 1:
                    if oz < rz - occ_margin:
                        seen = 0
                if seen:
                    x[S_RS] = 1.0
                    x[S_XOR] = 1.0 - 2.0 * o_s
                    if ti.static(not from_hits):
                        if with_edges and is_edge(r, H, W, q, i, j, cos_t, depth_t):
                            x[S_RE] = 1.0
                            x[S_CH] = obs.dist[o]
                    if with_depth and oz > 0.0:
                        x[S_DSUM] = ti.min(ti.abs(oz - rz), d_max)
                        x[S_DBOTH] = o_s
                        x[S_DVALID] = 1.0
                    acc += x
                    if ti.static(parts):
                        g = model.prim_table[k, K_PART]
                        for m in ti.static(range(NUM_RENDER_SUMS)):
                            part_acc[g, m] += x[m]
    if ti.static(parts):
        for g in ti.static(range(NUM_PARTS)):
            for m in ti.static(range(NUM_RENDER_SUMS)):
                if part_acc[g, m] != 0.0:
                    scores.part_sums[p, v, g, m] += part_acc[g, m]
    for m in ti.static(range(NUM_RENDER_SUMS)):
        scores.sums[p, v, m] += acc[m]


@ti.func
def reduce_loops(model: ti.template(), pose: ti.template(), views: ti.template(), obs: ti.template(), r: ti.template(),
                 scores: ti.template(), params: ti.template(), parts: ti.template()):
    """The sums of every (pose, view) tile of the atlas (and per hand part with ``parts``: a
    compile-time switch, since the split costs the plain sums about a fifth of their time).

    Only silhouette pixels contribute once sum(o_s XOR r_s) is written as sum(o_s) +
    sum over r_s of (1 - 2 o_s), and only bins that some primitive's box meets can hold
    silhouette, so a thread takes one 8 x 8 bin, skips it when empty, and adds its partial
    sums atomically. The depth sums are the same kind of sum over the silhouette, taken in depth
    views only (the rendered depth along the ray turned into z along the optical axis); the edge
    sums are taken in depth views only when their D keeps the edge term (``depth_view_edges``)."""
    clear_sums_loop(model, pose, views, obs, r, scores, params, parts, True)
    reduce_rest_loop(model, pose, views, obs, r, scores, params, parts, False)


@ti.func
def reduce_rest_loop(model: ti.template(), pose: ti.template(), views: ti.template(), obs: ti.template(),
                     r: ti.template(), scores: ti.template(), params: ti.template(), parts: ti.template(),
                     skip_fused: ti.template()):
    """:func:`reduce_loops` after the sums are cleared (the bins of fused views skipped with
    ``skip_fused``)."""
    # Over the listed views only: a rig of fused views alone makes this an empty loop, which
    # costs a few microseconds where a loop over all the bins cost tens (docs/design.md section 7).
    n_views = obs.rest_views[0] if ti.static(skip_fused) else r.dims[1]
    for p, m, by, bx in ti.ndrange(r.dims[0], n_views, r.bin_count.shape[2], r.bin_count.shape[3]):
        v = obs.rest_views[1 + m] if ti.static(skip_fused) else m
        if r.bin_count[p, v, by, bx] > 0:
            reduce_bin(model, pose, views, obs, r, scores, params, parts, p, v, by, bx, False)


@ti.func
def cast_reduce_bins_loop(model: ti.template(), pose: ti.template(), views: ti.template(), r: ti.template(),
                          obs: ti.template(), scores: ti.template(), params: ti.template(), parts: ti.template(), near):
    """The bins schedule's cast (:func:`taichand.render.cast_bins_loop`) with the reduction of
    :func:`fused_view` views folded in: such a bin is reduced from its unshaded hits while it is
    hot (no normals, no shading pass), and the later reduction pass skips it; its empty bins are
    not cleared either (no neighbour test reads them). Those tiles of the atlas are left as the
    cast writes them, not as an image. A view that :func:`cuts_forearm` counts each bin's
    observed hand here too (:func:`add_forearm_bin`): one parallel task less per evaluation.
    Measured on the one-RGB-D-view tracker: docs/design.md section 7."""
    for p, v, by, bx in ti.ndrange(r.dims[0], r.dims[1], r.bin_count.shape[2], r.bin_count.shape[3]):
        if cuts_forearm(obs, params, v):
            add_forearm_bin(model, pose, views, obs, r, scores, params, p, v, by, bx)
        fused = fused_view(obs, params, v)
        if cast_bin(model, views, r, near, p, v, by, bx, not fused) > 0:
            if fused:
                reduce_bin(model, pose, views, obs, r, scores, params, parts, p, v, by, bx, True)
            else:
                shade_bin(views, r, p, v, by, bx)


@ti.func
def sums_of(sums: ti.template(), p, v):
    """The NUM_SUMS vector of tile (p, v)."""
    return ti.Vector([sums[p, v, m] for m in ti.static(range(NUM_SUMS))], ti.f32)


@ti.func
def score_loop(poses: ti.template(), obs: ti.template(), scores: ti.template(), params: ti.template(), P):
    """E[p] (Eq. 3) of the first ``P`` poses from the sums and the poses' abductions (Eq. 5),
    plus the finger prior when its weight is set (:meth:`Objective.set_prior`)."""
    lam_k, lam_p = params[O_LAM_K], params[O_LAM_PRIOR]
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for p in range(P):
        e = 0.0
        for v in range(scores.sums.shape[1]):
            e += obs.view_stats[v, V_WEIGHT] * view_score(obs, params, v, sums_of(scores.sums, p, v))
        prior = 0.0
        if lam_p > 0.0:
            for i in range(20):
                d = poses[p, 7 + i] - params[O_PRIOR + i]
                prior += d * d
        scores.E[p] = e + lam_k * kc_of(poses, p) + lam_p * prior


@ti.func
def evaluation_loops(model: ti.template(), pose: ti.template(), views: ti.template(), r: ti.template(),
                     obs: ti.template(), scores: ti.template(), params: ti.template(), cull: ti.template(),
                     bins: ti.template(), parts: ti.template()):
    """The whole evaluation as top-level loops of the calling kernel: joint frames, set-up,
    cast, reduce, E. One launch instead of a dozen: on CPUs a launch costs tens of microseconds
    of Python, as much as a small batch's pixels."""
    near = params[O_NEAR]
    joints_loop(model.joint_table, model.joint_fixed, pose.poses, pose.joints)
    setup_loops(model, pose.joints, views, r, near)
    # Fused on the CPU backend only: Taichi 1.7.4's SPIR-V path (Vulkan) rejects the kernel with
    # reduce_bin inlined twice and part sums on ("IR broken: MatrixPtrStmt cannot have operand
    # ConstStmt"); GPUs take the pixel schedule by default anyway.
    if ti.static(cull and bins and runs_on_cpu()):
        clear_sums_loop(model, pose, views, obs, r, scores, params, parts, False)
        cast_reduce_bins_loop(model, pose, views, r, obs, scores, params, parts, near)
        reduce_rest_loop(model, pose, views, obs, r, scores, params, parts, True)
    else:
        render_loops(model, views, r, near, cull, bins)
        reduce_loops(model, pose, views, obs, r, scores, params, parts)
    score_loop(pose.poses, obs, scores, params, r.dims[0])


def evaluation_args(model, pose, views, raster, obs, scores, params) -> tuple:
    """The kernel arguments of an evaluation, in order: ModelBuffers, PoseBuffers, ViewBuffers,
    RasterBuffers, ObservationBuffers, ScoreBuffers, the settings array."""
    return (*model, *pose, *views, *raster, *obs, *scores, params)


def _evaluation_body(cull: bool, bins: bool, parts: bool):
    """The evaluation kernel for one (cull, bins, parts) choice, closed over instead of passed as
    template arguments, so that :class:`taichand.launch.PreparedKernel` can launch it."""

    @ti.kernel
    def evaluate_kernel(joint_table: I32_2D, joint_fixed: MAT4_2D,
                        prim_table: I32_2D, prim_shape: MAT4_3D,
                        poses: F32_2D, joints: MAT4_2D,
                        view_from_world: MAT4_1D, intrinsics: F32_2D,
                        quadric: MAT4_3D, zw_rows: VEC8_3D,
                        rect: IVEC4_3D, bin_count: I32_4D,
                        bin_list: I32_5D, dims: I32_1D,
                        depth: F32_1D, normal: VEC3_1D,
                        prim_id: I32_1D,
                        skin: F32_1D, dist: F32_1D, obs_depth: F32_1D,
                        view_stats: F32_2D, rest_views: I32_1D, hand_bins: F32_4D, sums: F32_3D,
                        part_sums: F32_4D, E: F32_1D,
                        params: F32_1D):
        """Stage kernel: the objective of every pose (arguments as :func:`evaluation_args`)."""
        evaluation_loops(ti.static(ModelBuffers(joint_table, joint_fixed, prim_table, prim_shape)),
                         ti.static(PoseBuffers(poses, joints)), ti.static(ViewBuffers(view_from_world, intrinsics)),
                         ti.static(RasterBuffers(quadric, zw_rows, rect, bin_count, bin_list, dims, depth, normal,
                                                 prim_id)),
                         ti.static(ObservationBuffers(skin, dist, obs_depth, view_stats, rest_views, hand_bins)),
                         ti.static(ScoreBuffers(sums, part_sums, E)), params, ti.static(cull), ti.static(bins),
                         ti.static(parts))

    return evaluate_kernel


@functools.cache
def evaluation_kernel(cull: bool, bins: bool, parts: bool):
    """The stage kernel of one evaluation (FK, set-up, cast, reduction, E; arguments as
    :func:`evaluation_args`) for a (cull, bins, parts) choice, made once per process."""
    return _evaluation_body(bool(cull), bool(bins), bool(parts))


@ti.kernel
def reduce_kernel(prim_table: I32_2D, prim_shape: MAT4_3D, view_from_world: MAT4_1D, intrinsics: F32_2D,
                  bin_count: I32_4D, dims: I32_1D, depth: F32_1D,
                  normal: VEC3_1D, prim_id: I32_1D, skin: F32_1D,
                  dist: F32_1D, obs_depth: F32_1D, view_stats: F32_2D,
                  rest_views: I32_1D, hand_bins: F32_4D, sums: F32_3D, part_sums: F32_4D,
                  E: F32_1D, poses: F32_2D, joints: MAT4_2D,
                  params: F32_1D, parts: ti.template()):
    """Stage kernel: sums and E from a rendered atlas, its poses' joint frames and the
    observation tiles."""
    model = ti.static(ModelBuffers(None, None, prim_table, prim_shape))
    pose = ti.static(PoseBuffers(poses, joints))
    views = ti.static(ViewBuffers(view_from_world, intrinsics))
    r = ti.static(RasterBuffers(None, None, None, bin_count, None, dims, depth, normal, prim_id))
    obs = ti.static(ObservationBuffers(skin, dist, obs_depth, view_stats, rest_views, hand_bins))
    scores = ti.static(ScoreBuffers(sums, part_sums, E))
    reduce_loops(model, pose, views, obs, r, scores, params, parts)
    score_loop(poses, obs, scores, params, r.dims[0])


class Objective:
    """E[P] for the poses in ``renderer.kin.poses`` against V observation tiles.

    Owns the :class:`ObservationBuffers`, :class:`ScoreBuffers` and the settings array of one
    batch. Call :meth:`set_observation` (or a :class:`taichand.tiles.TileSampler`) once per
    multiframe, then :meth:`evaluate` per generation; the scores stay on the device in
    ``result.E`` (and the sums per tile in ``result.sums``).
    """

    def __init__(self, renderer: TileRenderer, settings: ObjectiveSettings = ObjectiveSettings()):
        self.renderer = r = renderer
        self.settings = settings
        self.obs = ObservationBuffers.allocate(r.V, r.H, r.W)
        self.result = ScoreBuffers.allocate(r.P, r.V)
        self.params = ti.ndarray(ti.f32, (NUM_OBJECTIVE_PARAMS,))
        # Taichi's per-call path costs about as much as a small batch's pixels (docs/design.md section 7).
        self._launches = PreparedLaunches(evaluation_kernel)  # by (cull, bins, parts)
        self._params = settings.params(r.settings.near)
        self.params.from_numpy(self._params)
        self._cull, self._bins = r.resolve(None, None)

    def set_prior(self, finger_angles=None, weight: float = 0.0) -> None:
        """The prior term ``weight * sum((theta - finger_angles)^2)`` over the 20 finger angles
        (rad; E units per rad^2) added to every pose's E, or none (``finger_angles`` None or
        ``weight`` 0, the default)."""
        if not (math.isfinite(weight) and weight >= 0):
            raise ValueError(f"set_prior needs a finite weight >= 0, got {weight!r}")
        p = self._params.copy()
        if finger_angles is None or weight == 0:
            p[O_LAM_PRIOR] = 0.0
        else:
            a = np.asarray(finger_angles, np.float32).reshape(-1)
            if a.shape != (20,) or not np.isfinite(a).all():
                raise ValueError(f"set_prior needs 20 finite finger angles, got shape {a.shape}")
            p[O_LAM_PRIOR], p[O_PRIOR:O_PRIOR + 20] = weight, a
        if not np.array_equal(p, self._params):
            self._params = p
            self.params.from_numpy(p)

    @property
    def E(self):
        return self.result.E

    def set_observation(self, skin: np.ndarray, dist: np.ndarray, view_weight=None, depth=None) -> None:
        """Upload (V, H, W) skin 0/1 and distance (tile pixels) tiles; ``view_weight`` (V,) lets
        views that cannot see the hand drop out of Eq. 3 (default: all 1). ``depth``: (V, H, W)
        observed depth tiles, mm of z along each view's optical axis, 0 = no measurement, NaN =
        a view without depth (Eq. 4); None = no view has depth. In a depth view ``skin`` is the
        hand mask o_m."""
        r = self.renderer
        skin = np.asarray(skin, np.float32)
        dist = np.asarray(dist, np.float32)
        if skin.shape != (r.V, r.H, r.W) or dist.shape != (r.V, r.H, r.W):
            raise ValueError(f"observation tiles must be {(r.V, r.H, r.W)}, got skin {skin.shape}, dist {dist.shape}")
        if not (np.isfinite(skin).all() and np.isfinite(dist).all()):
            raise ValueError("observation tiles contain NaN or infinite values")
        w = np.ones(r.V, np.float32) if view_weight is None else np.asarray(view_weight, np.float32)
        if w.shape != (r.V,):
            raise ValueError(f"view_weight must have shape ({r.V},), got {w.shape}")
        if depth is None:
            depth = np.full((r.V, r.H, r.W), np.nan, np.float32)
        depth = np.asarray(depth, np.float32)
        if depth.shape != (r.V, r.H, r.W):
            raise ValueError(f"depth tiles must be {(r.V, r.H, r.W)}, got {depth.shape}")
        kind = np.where(np.isnan(depth).all(axis=(1, 2)), KIND_RGB, KIND_DEPTH).astype(np.float32)
        depth = np.nan_to_num(depth, nan=0.0)
        if np.isinf(depth).any() or (depth < 0).any():
            raise ValueError("depth tiles must be finite and >= 0 (0 = no measurement)")
        _upload_observation(np.ascontiguousarray(skin), np.ascontiguousarray(dist), np.ascontiguousarray(depth), w, kind,
                            *self.obs, self.params, float(self.settings.dist_clamp))

    def observation_tiles(self) -> tuple[np.ndarray, np.ndarray]:
        """The observation tiles on the device, read back: skin and distance, (V, H, W) each."""
        r = self.renderer
        return (self.obs.skin.to_numpy().reshape(r.V, r.H, r.W), self.obs.dist.to_numpy().reshape(r.V, r.H, r.W))

    def observed_depth_tiles(self) -> np.ndarray:
        """The observed depth tiles on the device, read back: (V, H, W) mm, 0 = no measurement."""
        r = self.renderer
        return self.obs.depth.to_numpy().reshape(r.V, r.H, r.W)

    def view_kinds(self) -> np.ndarray:
        """(V,) int KIND_RGB / KIND_DEPTH of the current observation."""
        return self.obs.view_stats.to_numpy()[:, V_KIND].astype(int)

    def args(self) -> tuple:
        """This objective's :func:`evaluation_args`."""
        r = self.renderer
        return evaluation_args(r.kin.tables, r.kin.batch, r.views, r.raster, self.obs, self.result, self.params)

    def evaluate(self, cull: bool | None = None, schedule: str | None = None) -> None:
        """Render and score every pose in ``renderer.kin.poses``; results in ``result.E`` (device).
        ``schedule``: as :meth:`TileRenderer.render` ("bins" for CPUs, "pixels" for GPUs). On the
        CPU's bins schedule the atlas tiles of depth views without the edge term are left as the
        cast writes them (hits, not shaded; empty bins not cleared): their reduction reads them
        so. :meth:`TileRenderer.render` writes full tiles."""
        self._launches((*self.renderer.resolve(cull, schedule), bool(self.settings.part_sums)), *self.args())

    def evaluate_steps(self, cull: bool | None = None, schedule: str | None = None) -> None:
        """:meth:`evaluate` as two launches (FK + set-up + render, then reduce + score), for
        profiling the stages and for checking the fused launch against them."""
        r = self.renderer
        r.render(cull, schedule)
        reduce_kernel(r.kin.tables.prim_table, r.kin.tables.prim_shape, r.views.view_from_world, r.views.intrinsics,
                      r.raster.bin_count, r.raster.dims, r.raster.depth, r.raster.normal, r.raster.prim_id,
                      *self.obs, *self.result, r.kin.poses, r.kin.batch.joints, self.params,
                      bool(self.settings.part_sums))

    def scores(self) -> np.ndarray:
        """E (P,) read back to the host."""
        return self.result.E.to_numpy()
