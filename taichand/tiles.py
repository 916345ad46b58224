"""Observation tiles on the device: the ROI step of Sec. 2.4 and the distance map o_d of Sec. 2.1.

Per view the host sends the full-frame skin and edge maps (uint8) and the ROI box; one launch then

1. computes the exact Euclidean distance transform of the edge map over the box's crop (the box
   plus the clamp's reach) in two separable passes (Felzenszwalb & Huttenlocher, "Distance
   Transforms of Sampled Functions", 2012): per column the distance to the nearest edge pixel
   below or above, per row the lower envelope of the parabolas ``g(x')^2 + (x - x')^2``;
2. samples skin and distance bilinearly at each tile pixel's centre (the zoomed camera's pixel
   grid, :meth:`taichand.camera.Camera.zoom`), thresholds skin at 0.5, scales distances to tile
   pixels and clamps them, writing the objective's observation tiles, the per-view sum o_s and
   the view weights.

It is what :func:`taichand.cues.make_tiles` followed by :meth:`Objective.set_observation` computes
with OpenCV on the host (up to OpenCV's 1/32-pixel quantization of bilinear weights), without the
host's per-view chain of image operations. Column distances are capped at the crop margin and
columns at the cap are left out of the row envelopes: every distance within the clamp is still
exact, and every larger one still reaches the clamp (the transform is 1-Lipschitz, so the four
pixels a bilinear sample reads are all beyond it together). Outside the crop and the image skin
is 0 and the distance 1e6 pixels (so clamped), as with OpenCV's constant border.
"""
import math
from typing import NamedTuple, Sequence

import numpy as np
import taichi as ti

from .buffers import (F32_1D, F32_2D, F32_3D, F32_4D, I32_1D, I32_3D, I32_4D, KIND_DEPTH, KIND_RGB, ObservationBuffers, U8_3D,
                      V_HAND_DEPTH, V_KIND, V_SKIN, V_WEIGHT)
from .backend import light_loops_serial
from .camera import Camera
from .cues import crop_margin, crop_rect
from .objective import Objective, hand_bins_loop, list_rest_views
from .render import view_intrinsics


#: Distance (frame pixels) read beyond the crop / image: far beyond any clamp.
OUTSIDE_DISTANCE = 1e6
_FAR = 1e12  # the envelope's bounds at +-infinity
_COLUMN_BLOCK = 32  # columns per task of the column pass
# per view: crop x0, y0, x1, y1, cap, pixel step, sample origin x, y, weight, tile/frame scale, the
# tile camera's render.view_intrinsics (columns 10-15), the view's kind (KIND_RGB / KIND_DEPTH) and
# whether its objective reads distances (1) or not (0: a depth view without the edge term, whose
# distance tiles are left at the clamp and whose edge map is not read)
_NUM_PARAMS = 18


def stack_maps(maps: Sequence[np.ndarray | None], shape: tuple[int, int]) -> np.ndarray:
    """V (H_v, W_v) maps (any non-zero value is set) -> one (V, H, W) uint8 0/1 array,
    zero-padded to ``shape`` = (H, W) (zero = no skin, no edge). A None entry leaves its view
    zero, for a caller that writes that view itself."""
    H, W = shape
    out = np.zeros((len(maps), H, W), np.uint8)
    for v, m in enumerate(maps):
        if m is None:
            continue
        m = np.asarray(m)
        if m.ndim != 2 or m.shape[0] > H or m.shape[1] > W:
            raise ValueError(f"map {v} has shape {m.shape}; expected a 2D map of at most {shape}")
        np.not_equal(m, 0, out=out[v, :m.shape[0], :m.shape[1]], casting="unsafe")
    return out


class SamplerScratch(NamedTuple):
    """The sampler's device scratch: capped column distances at frame resolution (padded to the
    largest view), column: (V, Hmax, Wmax) i32; per tile row, the envelopes and distances of the
    two frame rows its samples read, site: (V, S, 2, Wmax) i32, bound: (V, S, 2, Wmax + 1) f32,
    row_dist: (V, S, 2, Wmax) f32 (rows shared by neighbouring tile rows are recomputed: no
    second pass and barrier, and only the rows the samples touch)."""

    column: ti.Ndarray
    site: ti.Ndarray
    bound: ti.Ndarray
    row_dist: ti.Ndarray

    @classmethod
    def allocate(cls, num_views: int, tile: int, height: int, width: int) -> "SamplerScratch":
        V, S = num_views, tile
        return cls(ti.ndarray(ti.i32, (V, height, width)), ti.ndarray(ti.i32, (V, S, 2, width)),
                   ti.ndarray(ti.f32, (V, S, 2, width + 1)), ti.ndarray(ti.f32, (V, S, 2, width)))


@ti.func
def _rect(params: ti.template(), v):
    return (ti.cast(params[v, 0], ti.i32), ti.cast(params[v, 1], ti.i32), ti.cast(params[v, 2], ti.i32),
            ti.cast(params[v, 3], ti.i32))


@ti.func
def _columns_loop(sc: ti.template(), edges: ti.template(), params: ti.template()):
    """Per crop column: distance to the nearest edge pixel in the column, capped; a task takes
    a block of columns and walks it row by row (contiguous reads, unlike one column each)."""
    V, Wmax = sc.column.shape[0], sc.column.shape[2]
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for v, b in ti.ndrange(V, (Wmax + _COLUMN_BLOCK - 1) // _COLUMN_BLOCK):
        cx0, cy0, cx1, cy1 = _rect(params, v)
        xa, xb = ti.max(cx0, b * _COLUMN_BLOCK), ti.min(cx1, (b + 1) * _COLUMN_BLOCK)
        if params[v, 17] == 0.0:
            xb = xa
        cap = ti.cast(params[v, 4], ti.i32)
        for y in range(cy0, cy1):  # nearest edge at or above
            for x in range(xa, xb):
                d = cap
                if edges[v, y, x] != 0:
                    d = 0
                elif y > cy0:
                    d = ti.min(sc.column[v, y - 1, x] + 1, cap)
                sc.column[v, y, x] = d
        for k in range(cy1 - cy0 - 1):  # or below
            y = cy1 - 2 - k
            for x in range(xa, xb):
                sc.column[v, y, x] = ti.min(sc.column[v, y, x], sc.column[v, y + 1, x] + 1)


@ti.func
def _f(sc: ti.template(), v, y, x):
    g = sc.column[v, y, x]
    return ti.cast(g * g, ti.f32)


@ti.func
def _intersection(sc: ti.template(), v, i, r, y, cx0, fq, q, k):
    """Where the parabola of column q (value fq = f(q) + q^2) overtakes the envelope's k-th."""
    p = sc.site[v, i, r, k]
    return (fq - _f(sc, v, y, cx0 + p) - ti.cast(p * p, ti.f32)) / ti.cast(2 * (q - p), ti.f32)


@ti.func
def _row(sc: ti.template(), v, i, r, y, cx0, cx1, cap):
    """Distances along frame row y of the crop (Felzenszwalb & Huttenlocher's lower envelope
    of the parabolas f(q') + (q - q')^2) into row_dist[v, i, r, q], q = x - cx0.

    Columns at the cap are left out of the envelope: they can only matter beyond the cap,
    where distances are clamped anyway, and leaving them out only makes distances larger
    (so what is clamped stays clamped, and what is exact stays exact)."""
    n = cx1 - cx0
    k = -1
    for q in range(n):
        g = sc.column[v, y, cx0 + q]
        if g < cap:
            fq = ti.cast(g * g + q * q, ti.f32)
            if k < 0:
                k = 0
                sc.site[v, i, r, 0] = q
                sc.bound[v, i, r, 0] = -_FAR
            else:
                s = _intersection(sc, v, i, r, y, cx0, fq, q, k)
                # Pop the parabolas the new one hides (bound 0 is -inf). A plain while: Taichi
                # 1.7's SPIR-V code for `while True: ... break` gave wrong envelopes on Vulkan.
                while s <= sc.bound[v, i, r, k]:
                    k -= 1
                    s = _intersection(sc, v, i, r, y, cx0, fq, q, k)
                k += 1
                sc.site[v, i, r, k] = q
                sc.bound[v, i, r, k] = s
            sc.bound[v, i, r, k + 1] = _FAR
    if k < 0:  # no edge within the cap of this row
        for q in range(n):
            sc.row_dist[v, i, r, q] = OUTSIDE_DISTANCE
    else:
        k = 0
        for q in range(n):
            while sc.bound[v, i, r, k + 1] < ti.cast(q, ti.f32):
                k += 1
            p = sc.site[v, i, r, k]
            sc.row_dist[v, i, r, q] = ti.sqrt(ti.cast((q - p) * (q - p), ti.f32) + _f(sc, v, y, cx0 + p))


@ti.func
def _skin_at(skin: ti.template(), v, x, y):
    value = 0.0
    if x >= 0 and x < skin.shape[2] and y >= 0 and y < skin.shape[1]:
        value = ti.cast(skin[v, y, x], ti.f32)
    return value


@ti.func
def _depth_at(depth: ti.template(), v, sx, sy):
    """Observed depth at the frame pixel nearest to (sx, sy): nearest, so that no sample mixes a
    measurement with a hole or the hand with the wall behind it."""
    x = ti.cast(ti.floor(sx + 0.5), ti.i32)
    y = ti.cast(ti.floor(sy + 0.5), ti.i32)
    value = 0.0
    if x >= 0 and x < depth.shape[2] and y >= 0 and y < depth.shape[1]:
        value = ti.max(depth[v, y, x], 0.0)
    return value


@ti.func
def _dist_at(sc: ti.template(), v, i, r, inside, x, cx0, cx1):
    value = OUTSIDE_DISTANCE
    if inside and x >= cx0 and x < cx1:
        value = sc.row_dist[v, i, r, x - cx0]
    return value


@ti.func
def _tiles_loop(sc: ti.template(), obs: ti.template(), skin: ti.template(), depth: ti.template(), params: ti.template(),
                clamp):
    """Per tile row: the two frame rows' distances, bilinear samples, threshold / scale and
    clamp, the nearest depth samples of a depth view, the row's skin and hand-with-depth sums."""
    V, S = sc.site.shape[0], sc.site.shape[1]
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for v, i in ti.ndrange(V, S):
        cx0, cy0, cx1, cy1 = _rect(params, v)
        step, scale = params[v, 5], params[v, 9]
        sy = step * ti.cast(i, ti.f32) + params[v, 7]
        y0 = ti.cast(ti.floor(sy), ti.i32)
        fy = sy - ti.cast(y0, ti.f32)
        need = params[v, 17] != 0.0
        in0 = need and y0 >= cy0 and y0 < cy1
        in1 = need and y0 + 1 >= cy0 and y0 + 1 < cy1
        cap = ti.cast(params[v, 4], ti.i32)
        if in0:
            _row(sc, v, i, 0, y0, cx0, cx1, cap)
        if in1:
            _row(sc, v, i, 1, y0 + 1, cx0, cx1, cap)
        with_depth = params[v, 16] == KIND_DEPTH
        total, hand_depth = 0.0, 0.0
        for j in range(S):
            sx = step * ti.cast(j, ti.f32) + params[v, 6]
            x0 = ti.cast(ti.floor(sx), ti.i32)
            fx = sx - ti.cast(x0, ti.f32)
            s = ((1.0 - fy) * ((1.0 - fx) * _skin_at(skin, v, x0, y0) + fx * _skin_at(skin, v, x0 + 1, y0))
                 + fy * ((1.0 - fx) * _skin_at(skin, v, x0, y0 + 1) + fx * _skin_at(skin, v, x0 + 1, y0 + 1)))
            d = ((1.0 - fy) * ((1.0 - fx) * _dist_at(sc, v, i, 0, in0, x0, cx0, cx1)
                               + fx * _dist_at(sc, v, i, 0, in0, x0 + 1, cx0, cx1))
                 + fy * ((1.0 - fx) * _dist_at(sc, v, i, 1, in1, x0, cx0, cx1)
                         + fx * _dist_at(sc, v, i, 1, in1, x0 + 1, cx0, cx1)))
            o = 1.0 if s >= 0.5 else 0.0
            q = (v * S + i) * S + j
            z = 0.0
            if with_depth:
                z = _depth_at(depth, v, sx, sy)
            obs.skin[q] = o
            obs.dist[q] = ti.min(d * scale, clamp)
            obs.depth[q] = z
            total += o
            if z > 0.0:
                hand_depth += o
        ti.atomic_add(obs.view_stats[v, V_SKIN], total)
        ti.atomic_add(obs.view_stats[v, V_HAND_DEPTH], hand_depth)


@ti.kernel
def sample_kernel(skin: U8_3D, edges: U8_3D, depth: F32_3D, params: F32_2D, column: I32_3D, site: I32_4D,
                  bound: F32_4D, row_dist: F32_4D, obs_skin: F32_1D, obs_dist: F32_1D, obs_depth: F32_1D,
                  view_stats: F32_2D, rest_views: I32_1D, hand_bins: F32_4D, intrinsics: F32_2D, obj_params: F32_1D,
                  clamp: ti.f32):
    """Stage kernel: full-frame maps + per-view parameters -> ObservationBuffers and the tile
    cameras' ViewBuffers.intrinsics (``obj_params``: the objective's settings array, which says
    which views its reduction pass reads)."""
    sc = ti.static(SamplerScratch(column, site, bound, row_dist))
    obs = ti.static(ObservationBuffers(obs_skin, obs_dist, obs_depth, view_stats, rest_views, hand_bins))
    ti.loop_config(serialize=True)
    for v in range(params.shape[0]):
        view_stats[v, V_SKIN] = 0.0
        view_stats[v, V_WEIGHT] = params[v, 8]
        view_stats[v, V_KIND] = params[v, 16]
        view_stats[v, V_HAND_DEPTH] = 0.0
        for c in ti.static(range(6)):
            intrinsics[v, c] = params[v, 10 + c]
    list_rest_views(obs, obj_params)
    _columns_loop(sc, edges, params)
    _tiles_loop(sc, obs, skin, depth, params, clamp)
    hand_bins_loop(obs, sc.site.shape[1], sc.site.shape[1])


class TileSampler:
    """Cuts the tiles of one multiframe in one launch: an objective's observation tiles from
    full-frame skin and edge maps, and its renderer's tile cameras (the boxes' zoomed cameras).

    Args:
        objective: whose :class:`ObservationBuffers` it fills (its renderer fixes V and the tile
            size S; its settings the clamp).
        cameras: the V ideal-pinhole cameras the maps belong to (the maps are undistorted first:
            :func:`taichand.cues.observe`); their extrinsics are uploaded to the renderer once,
            each multiframe only the tile intrinsics change.
    """

    def __init__(self, objective: Objective, cameras: Sequence[Camera]):
        r = objective.renderer
        if len(cameras) != r.V:
            raise ValueError(f"expected {r.V} cameras (one per view), got {len(cameras)}")
        for c in cameras:
            if c.has_distortion:
                raise ValueError(f"camera {c.name!r} has lens distortion; tiles are cut from undistorted maps, "
                                 "pass its ideal pinhole")
        if r.H != r.W:
            raise ValueError(f"tiles must be square, the renderer's are {r.W}x{r.H}")
        self.objective = objective
        self.cameras = list(cameras)
        self.V, self.S = r.V, r.W
        self.Wmax, self.Hmax = max(c.width for c in cameras), max(c.height for c in cameras)
        self.clamp = float(objective.settings.dist_clamp)
        self.scratch = SamplerScratch.allocate(self.V, self.S, self.Hmax, self.Wmax)
        self._no_depth = None  # a device zero depth map for multiframes without depth (made once)
        self._views = None  # the renderer's camera list as this sampler last set it
        # A depth view's D reads no distance unless it keeps the edge term: its distance pass is
        # skipped (measured on the one-RGB-D-view tracker, docs/design.md section 7).
        self.distances_in_depth_views = objective.settings.depth_view_edges > 0

    def params(self, boxes: Sequence, view_weight, with_depth=None) -> tuple[np.ndarray, list]:
        """(V, 18) float32 per-view launch parameters from the boxes (x0, y0, size), weights and
        (V,) bools ``with_depth`` (None: no view has depth), and the boxes' zoomed cameras."""
        if len(boxes) != self.V:
            raise ValueError(f"expected {self.V} boxes (one per view), got {len(boxes)}")
        w = np.asarray(view_weight, np.float64)
        if w.shape != (self.V,) or not np.all(np.isfinite(w)):
            raise ValueError(f"view_weight must be {self.V} finite numbers, got {view_weight!r}")
        kinds = np.zeros(self.V, bool) if with_depth is None else np.asarray(with_depth, bool)
        if kinds.shape != (self.V,):
            raise ValueError(f"with_depth must be {self.V} booleans (one per view), got {with_depth!r}")
        out = np.zeros((self.V, _NUM_PARAMS), np.float32)
        zoomed = []
        for v, (box, cam) in enumerate(zip(boxes, self.cameras)):
            x0, y0, size = (float(b) for b in box)
            if not (math.isfinite(x0) and math.isfinite(y0) and math.isfinite(size) and size > 0):
                raise ValueError(f"view {v}: box must be finite (x0, y0, size) with size > 0, got {box!r}")
            m = crop_margin(size, self.S, self.clamp)
            step = size / self.S  # frame pixels per tile pixel; tile pixel j's centre at step * j + origin
            z = cam.zoom(box, self.S)
            out[v] = (*crop_rect(box, cam.width, cam.height, m), m, step, x0 - 0.5 + 0.5 * step,
                      y0 - 0.5 + 0.5 * step, w[v], self.S / size, *view_intrinsics(z),
                      KIND_DEPTH if kinds[v] else KIND_RGB, float(not kinds[v] or self.distances_in_depth_views))
            zoomed.append(z)
        return out, zoomed

    def sample(self, skin: np.ndarray, edges: np.ndarray, boxes: Sequence, view_weight, depth: np.ndarray | None = None,
               with_depth=None) -> list:
        """Fill the objective's tiles from (V, H, W) uint8 0/1 skin and edge maps (H, W: the
        largest view, smaller ones zero-padded, see :func:`stack_maps`), the V boxes (x0, y0,
        size) in frame pixels and the (V,) view weights of Eq. 3, and set the renderer's views to
        the boxes' zoomed cameras, which it returns.

        depth: (V, H, W) float32 depth maps, mm of z along each camera's optical axis, 0 = no
        measurement, with ``with_depth`` (V,) bools naming the views that have one (the others'
        maps are ignored); None = colour only. In a depth view ``skin`` is the hand mask."""
        shape = (self.V, self.Hmax, self.Wmax)
        for name, a in (("skin", skin), ("edges", edges)):
            if not isinstance(a, np.ndarray) or a.shape != shape or a.dtype != np.uint8:
                got = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
                raise ValueError(f"{name} maps must be a uint8 array of shape {shape}, got {got}")
        if depth is None:
            if with_depth is not None and np.any(with_depth):
                raise ValueError("with_depth names depth views but no depth maps were given")
            if self._no_depth is None:
                self._no_depth = ti.ndarray(ti.f32, shape)
                self._no_depth.fill(0.0)
            depth_arg, with_depth = self._no_depth, None
        else:
            if not isinstance(depth, np.ndarray) or depth.shape != shape or depth.dtype != np.float32:
                got = f"{depth.dtype} {depth.shape}" if isinstance(depth, np.ndarray) else type(depth).__name__
                raise ValueError(f"depth maps must be a float32 array of shape {shape} (mm), got {got}")
            if with_depth is None:
                raise ValueError("depth maps given without with_depth (which views have depth)")
            depth_arg = np.ascontiguousarray(depth)
        params, zoomed = self.params(boxes, view_weight, with_depth)
        r = self.objective.renderer
        if r.cameras is not self._views:  # first call, or someone else set other views: extrinsics too
            r.set_views(zoomed)
        r.cameras = self._views = zoomed
        sample_kernel(np.ascontiguousarray(skin), np.ascontiguousarray(edges), depth_arg, params, *self.scratch,
                      *self.objective.obs, r.views.intrinsics, self.objective.params, self.clamp)
        return zoomed
