"""The tiled batch ray caster (paper Sec. 2.5, "geometry rendering").

P hand hypotheses x V views are rendered in one launch into an atlas of P x V tiles of H x W
pixels. Each pixel casts the ray of its tile camera and intersects it with every primitive that
can cover it, as a quadric: with ``Tinv`` the inverse of ``camera_from_world . T`` (T = Tk . Ts,
Eq. 2), the surface is ``X^T Q X = 0`` with ``Q = Tinv^T Q0 Tinv`` (Q0 = diag(1,1,1,-1) for the
unit sphere, diag(1,1,0,-1) for the unit cylinder's side). Rays start at the camera centre, so in
camera coordinates ``X = (s d, 1)`` and ``X^T Q X = a s^2 + 2 b s + c`` with c per primitive.
Cylinders are clipped to ``0 <= z/w <= 1`` in their unit frame (the projective Ts of Eq. 1 keeps
this exact, so a cone renders as a cone). Caps are closed per primitive (``prim_table`` column
``K_CAPPED``): the hand model leaves them all open because every end disc lies inside a joint
sphere or a palm ellipsoid (see ``HandModel.primitive_capped``), which a test checks against an
all-closed render.

Culling: per (pose, view, primitive) the primitive's exact screen box (from the dual quadric of an
ellipsoid, or of a frustum's two end discs, plus a pixel) is computed once per generation, then per
8 x 8 pixel bin the list of primitives whose box meets it. A pixel tests only its bin's list,
in primitive order, with the same arithmetic as the unculled path: the images are bit-identical.

Every stage is a ``ti.func`` over the buffers of :mod:`taichand.buffers` (sizes read from the
arrays), wrapped in module-level kernels: one compile per backend serves every batch, view count
and tile size. Multi-viewport clipping is implicit: each tile is its own slice of the atlas.
"""

import functools
from contextlib import contextmanager
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import taichi as ti

from .buffers import (BIN, F32_1D, F32_2D, I32_1D, I32_2D, I32_4D, I32_5D, IVEC4_3D, K_CAPPED, K_JOINT,
                      K_KIND, MAT4_1D, MAT4_2D, MAT4_3D, ModelBuffers, RasterBuffers, VEC3_1D, VEC8_3D,
                      ViewBuffers, pixel)
from .backend import runs_on_cpu
from .camera import Camera
from .fk import BatchedKinematics, joints_loop, rigid_inverse, rigid_product, times_rigid
from .hand import CYLINDER, NUM_PRIMITIVES, HandModel
from .launch import PreparedKernel, PreparedLaunches

K_PRIM = NUM_PRIMITIVES
INF = 1e30


@dataclass(frozen=True)
class RenderSettings:
    """Renderer settings. ``near``: nearest hit (mm). ``cull``: use the screen boxes and bin lists
    (bit-identical images, far fewer ray tests)."""

    near: float = 1.0
    cull: bool = True


class RenderOutput(NamedTuple):
    """Host copies of an atlas (for tests, overlays and logging only).

    depth: (P, V, H, W) mm along the ray, +inf where empty. normal: (P, V, H, W, 3) unit world
    normals (zero where empty). primitive: (P, V, H, W) int32 front primitive id, -1 where empty.
    silhouette: (P, V, H, W) bool.
    """

    depth: np.ndarray
    normal: np.ndarray
    primitive: np.ndarray
    silhouette: np.ndarray


def view_intrinsics(camera: Camera) -> tuple[float, float, float, float, float, float]:
    """fx, fy, cx, cy and the inverse focals of a tile camera, as :class:`ViewBuffers` holds them
    (the inverses in float64 on the host)."""
    K = camera.K
    return (K[0, 0], K[1, 1], K[0, 2], K[1, 2], 1.0 / K[0, 0], 1.0 / K[1, 1])


# ---------------------------------------------------------------------- per-primitive set-up
@ti.func
def quadric_form(M, q2):
    """``M^T diag(1, 1, q2, -1) M`` written out (a diagonal middle factor: far less code for
    Taichi to compile than two general 4x4 products)."""
    out = ti.Matrix.zero(ti.f32, 4, 4)
    for a, b in ti.static(ti.ndrange(4, 4)):
        if ti.static(a <= b):
            out[a, b] = M[0, a] * M[0, b] + M[1, a] * M[1, b] + q2 * (M[2, a] * M[2, b]) - M[3, a] * M[3, b]
        else:
            out[a, b] = out[b, a]
    return out


@ti.func
def dual_box(views: ti.template(), M, v, near):
    """Pixel box (u0, u1, w0, w1) of the ellipsoid ``M . unit sphere`` (camera frame) and its
    state: 0 wholly in front of the near plane, 1 crossing it, 2 wholly behind."""
    Qd = quadric_form(M.transpose(), 1.0)  # the dual quadric M diag(1, 1, 1, -1) M^T
    w = Qd[3, 3]
    state = 1
    box = ti.Vector([0.0, 0.0, 0.0, 0.0], ti.f32)
    if w < 0.0:
        cz = Qd[2, 3] / w
        apart = (Qd[2, 2] - 2.0 * near * Qd[2, 3] + near * near * w) / w  # > 0: the plane misses it
        if apart > 0.0:
            state = 0 if cz > near else 2
    if state == 0:
        fx, fy, cx, cy = views.intrinsics[v, 0], views.intrinsics[v, 1], views.intrinsics[v, 2], views.intrinsics[v, 3]
        c33 = Qd[2, 2]
        du = ti.sqrt(ti.max(Qd[0, 2] * Qd[0, 2] - Qd[0, 0] * c33, 0.0))
        dv = ti.sqrt(ti.max(Qd[1, 2] * Qd[1, 2] - Qd[1, 1] * c33, 0.0))
        ua, ub = (Qd[0, 2] - du) / c33, (Qd[0, 2] + du) / c33
        va, vb = (Qd[1, 2] - dv) / c33, (Qd[1, 2] + dv) / c33
        box = ti.Vector([fx * ti.min(ua, ub) + cx, fx * ti.max(ua, ub) + cx, fy * ti.min(va, vb) + cy, fy * ti.max(va, vb) + cy])
    return box, state


@ti.func
def setup_loops(model: ti.template(), joints: ti.template(), views: ti.template(), r: ti.template(), near):
    """Per (pose, view, primitive) quadrics and screen boxes, then the bin lists (two top-level
    loops of the calling kernel). Reads ``joints`` (P, 16); writes ``r``'s set-up buffers."""
    P, V, H, W = r.dims[0], r.dims[1], r.dims[2], r.dims[3]
    for p, v, k in ti.ndrange(P, V, K_PRIM):
        s = p % model.prim_shape.shape[0]
        # G and its inverse are rigid: products that skip the known zeros and ones (the set-up
        # is a fifth of a generation on the CPU), the full ones' values bit for bit.
        G = rigid_product(views.view_from_world[v], joints[p, model.prim_table[k, K_JOINT]], True)
        Tinv = times_rigid(model.prim_shape[s, k, 1], rigid_inverse(G))
        cylinder = model.prim_table[k, K_KIND] == CYLINDER
        r.quadric[p, v, k] = quadric_form(Tinv, 0.0 if cylinder else 1.0)
        r.zw_rows[p, v, k] = ti.Vector([Tinv[2, 0], Tinv[2, 1], Tinv[2, 2], Tinv[2, 3],
                                        Tinv[3, 0], Tinv[3, 1], Tinv[3, 2], Tinv[3, 3]], ti.f32)
        # Screen box: exact for an ellipsoid, from its dual quadric; a frustum is the convex hull
        # of its two end discs (flat ellipsoids: the unit frame's z column zeroed, moved to z = end),
        # so its box is the union of theirs. One loop, so the box code is compiled once.
        Tcam = rigid_product(G, model.prim_shape[s, k, 0], False)
        box = ti.Vector([INF, -INF, INF, -INF], ti.f32)
        n_ends = 2 if cylinder else 1
        n_front, n_behind = 0, 0
        for end in range(n_ends):
            M = Tcam
            if cylinder:
                for a in ti.static(range(4)):
                    M[a, 3] = Tcam[a, 3] + ti.cast(end, ti.f32) * Tcam[a, 2]
                    M[a, 2] = 0.0
            b, st = dual_box(views, M, v, near)
            box = ti.Vector([ti.min(box[0], b[0]), ti.max(box[1], b[1]), ti.min(box[2], b[2]), ti.max(box[3], b[3])])
            if st == 0:
                n_front += 1
            elif st == 2:
                n_behind += 1
        # 0: in front, 1: crosses the near plane (whole tile), 2: wholly behind
        state = 0 if n_front == n_ends else (2 if n_behind == n_ends else 1)
        i0, i1, j0, j1 = 0, H - 1, 0, W - 1
        if state == 2:
            i0, i1, j0, j1 = 1, 0, 1, 0
        elif state == 0:
            u0, u1, w0, w1 = box[0], box[1], box[2], box[3]
            if u1 < -2.0 or u0 > W + 1.0 or w1 < -2.0 or w0 > H + 1.0:
                i0, i1, j0, j1 = 1, 0, 1, 0
            else:
                # Clamp before the integer cast so far-off boxes cannot overflow it.
                j0 = ti.max(ti.i32(ti.floor(ti.max(u0, -4.0))) - 1, 0)
                j1 = ti.min(ti.i32(ti.ceil(ti.min(u1, W + 4.0))) + 1, W - 1)
                i0 = ti.max(ti.i32(ti.floor(ti.max(w0, -4.0))) - 1, 0)
                i1 = ti.min(ti.i32(ti.ceil(ti.min(w1, H + 4.0))) + 1, H - 1)
        r.rect[p, v, k] = ti.Vector([i0, i1, j0, j1])
    # Bin lists, one bin row per task: each primitive (in ascending order, so lists are
    # deterministic) is appended to the bins its box spans.
    for p, v, by in ti.ndrange(P, V, r.bin_count.shape[2]):
        for bx in range(r.bin_count.shape[3]):
            r.bin_count[p, v, by, bx] = 0
        y0, y1 = by * BIN, by * BIN + BIN - 1
        for k in range(K_PRIM):
            rc = r.rect[p, v, k]
            if rc[0] <= y1 and rc[1] >= y0 and rc[0] <= rc[1] and rc[2] <= rc[3]:
                for bx in range(rc[2] // BIN, rc[3] // BIN + 1):
                    n = r.bin_count[p, v, by, bx]
                    r.bin_list[p, v, by, bx, n] = k
                    r.bin_count[p, v, by, bx] = n + 1


# ---------------------------------------------------------------------- ray tests
@ti.func
def row_coeffs(r: ti.template(), p, v, k, dy):
    """The ray test of primitive k along a pixel row (fixed dy) as polynomials in dx:
    a = (A2 dx + A1) dx + A0, b = B1 dx + B0, c; the unit-frame z and w of the ray point
    are zc + s (Z1 dx + Z0) and wc + s (W1 dx + W0). Hoisted out of a row by the bin
    schedule, evaluated per pixel by the pixel schedule: the same arithmetic either way."""
    Q = r.quadric[p, v, k]
    zw = r.zw_rows[p, v, k]
    return ti.Vector([Q[0, 0], 2.0 * (Q[0, 1] * dy + Q[0, 2]), (Q[1, 1] * dy + 2.0 * Q[1, 2]) * dy + Q[2, 2],
                      Q[0, 3], Q[1, 3] * dy + Q[2, 3], Q[3, 3],
                      zw[0], zw[1] * dy + zw[2], zw[4], zw[5] * dy + zw[6], zw[3], zw[7]], ti.f32)


@ti.func
def hit_at(kind, capped, R, dx, near):
    """Nearest hit along ray (dx, dy, 1) given the row coefficients R of a primitive:
    (s, surface) with s = INF for a miss; surface 0 = quadric, 1 = cap z=0, 2 = cap z=1."""
    a = (R[0] * dx + R[1]) * dx + R[2]
    b = R[3] * dx + R[4]
    c = R[5]
    best, surf = INF, 0
    disc = b * b - a * c
    if kind != CYLINDER:
        if disc >= 0.0 and a > 0.0:
            sq = ti.sqrt(disc)
            inv_a = 1.0 / a
            s0 = (-b - sq) * inv_a
            if s0 > near:
                best = s0
            else:
                s1 = (-b + sq) * inv_a
                if s1 > near:
                    best = s1
    else:
        zd = R[6] * dx + R[7]
        wd = R[8] * dx + R[9]
        zc, wc = R[10], R[11]
        if disc >= 0.0 and ti.abs(a) > 1e-20:
            sq = ti.sqrt(disc)
            inv_a = 1.0 / a
            for rr in ti.static(range(2)):
                s = (-b + (2 * rr - 1) * sq) * inv_a
                lz, lw = zc + s * zd, wc + s * wd
                if s > near and s < best and lz * lw >= 0.0 and (lz - lw) * lw <= 0.0:
                    best, surf = s, 0
        if capped:
            if ti.abs(zd) > 1e-20:
                s = -zc / zd
                if s > near and s < best and (a * s + 2.0 * b) * s + c <= 0.0:
                    best, surf = s, 1
            if ti.abs(zd - wd) > 1e-20:
                s = -(zc - wc) / (zd - wd)
                if s > near and s < best and (a * s + 2.0 * b) * s + c <= 0.0:
                    best, surf = s, 2
    return best, surf


@ti.func
def surface_normal(r: ti.template(), p, v, k, surf, dx, dy, s):
    """Unit normal (camera frame) at the hit, facing the camera."""
    n = ti.Vector([0.0, 0.0, 0.0], ti.f32)
    if surf == 0:
        Q = r.quadric[p, v, k]
        X = ti.Vector([s * dx, s * dy, s, 1.0], ti.f32)
        g = Q @ X
        n = ti.Vector([g[0], g[1], g[2]], ti.f32)
    else:
        zw = r.zw_rows[p, v, k]
        n = ti.Vector([zw[0], zw[1], zw[2]], ti.f32)
        if surf == 2:
            n -= ti.Vector([zw[4], zw[5], zw[6]], ti.f32)
    d = ti.Vector([dx, dy, 1.0], ti.f32)
    if n.dot(d) > 0.0:
        n = -n
    return n.normalized(1e-30)


@ti.func
def ray_x(views: ti.template(), v, j):
    return (ti.f32(j) - views.intrinsics[v, 2]) * views.intrinsics[v, 4]


@ti.func
def ray_y(views: ti.template(), v, i):
    return (ti.f32(i) - views.intrinsics[v, 3]) * views.intrinsics[v, 5]


# ---------------------------------------------------------------------- the two cast schedules
@ti.func
def cast_loop(model: ti.template(), views: ti.template(), r: ti.template(), near, cull: ti.template()):
    """GPU schedule: one thread per pixel; writes ``hit = 3 k + surface`` (or -1) into prim_id and
    the ray parameter s into depth (then :func:`shade_loop`)."""
    P, V, H, W = r.dims[0], r.dims[1], r.dims[2], r.dims[3]
    for p, v, i, j in ti.ndrange(P, V, H, W):
        dx, dy = ray_x(views, v, j), ray_y(views, v, i)
        best, best_hit = INF, -1
        if ti.static(cull):
            by, bx = i // BIN, j // BIN
            for m in range(r.bin_count[p, v, by, bx]):
                k = r.bin_list[p, v, by, bx, m]
                rc = r.rect[p, v, k]
                if i >= rc[0] and i <= rc[1] and j >= rc[2] and j <= rc[3]:
                    s, surf = hit_at(model.prim_table[k, K_KIND], model.prim_table[k, K_CAPPED],
                                     row_coeffs(r, p, v, k, dy), dx, near)
                    if s < best:
                        best, best_hit = s, 3 * k + surf
        else:
            for k in range(K_PRIM):
                s, surf = hit_at(model.prim_table[k, K_KIND], model.prim_table[k, K_CAPPED],
                                 row_coeffs(r, p, v, k, dy), dx, near)
                if s < best:
                    best, best_hit = s, 3 * k + surf
        q = pixel(V, H, W, p, v, i, j)
        r.prim_id[q] = best_hit
        r.depth[q] = best


@ti.func
def bin_bounds(r: ti.template(), by, bx):
    """(y0, y1, x0, x1): the inclusive pixel rows and columns of 8x8 bin (by, bx) of a tile."""
    y0, x0 = by * BIN, bx * BIN
    return y0, ti.min(y0 + BIN, r.dims[2]) - 1, x0, ti.min(x0 + BIN, r.dims[3]) - 1


@ti.func
def cast_bin(model: ti.template(), views: ti.template(), r: ti.template(), near, p, v, by, bx, clear_empty):
    """The bins schedule's cast of one 8x8 bin: cleared, then each listed primitive swept over
    its box within the bin, row coefficients hoisted; leaves ``hit = 3 k + surface`` in prim_id
    and the ray parameter in depth, like ``cast_loop``. Returns the bin's list length. A bin no
    primitive's box meets is cleared only with ``clear_empty`` (for tiles whose only reader skips
    empty bins, it is left as it was)."""
    V, H, W = r.dims[1], r.dims[2], r.dims[3]
    y0, y1, x0, x1 = bin_bounds(r, by, bx)
    cx, cy = views.intrinsics[v, 2], views.intrinsics[v, 3]
    ifx, ify = views.intrinsics[v, 4], views.intrinsics[v, 5]
    tile = pixel(V, H, W, p, v, 0, 0)
    n = r.bin_count[p, v, by, bx]
    if n > 0 or clear_empty:
        for i in range(y0, y1 + 1):
            for j in range(x0, x1 + 1):
                r.prim_id[tile + i * W + j] = -1
                r.depth[tile + i * W + j] = INF
    for m in range(n):
        k = r.bin_list[p, v, by, bx, m]
        rc = r.rect[p, v, k]
        kind, capped = model.prim_table[k, K_KIND], model.prim_table[k, K_CAPPED]
        for i in range(ti.max(rc[0], y0), ti.min(rc[1], y1) + 1):
            R = row_coeffs(r, p, v, k, (ti.f32(i) - cy) * ify)  # = ray_y, hoisted
            row = tile + i * W
            for j in range(ti.max(rc[2], x0), ti.min(rc[3], x1) + 1):
                s, surf = hit_at(kind, capped, R, (ti.f32(j) - cx) * ifx, near)  # = ray_x
                if s < r.depth[row + j]:
                    r.depth[row + j] = s
                    r.prim_id[row + j] = 3 * k + surf
    return n


@ti.func
def shade_bin(views: ti.template(), r: ti.template(), p, v, by, bx):
    """:func:`shade_pixel` over one bin."""
    V, H, W = r.dims[1], r.dims[2], r.dims[3]
    y0, y1, x0, x1 = bin_bounds(r, by, bx)
    tile = pixel(V, H, W, p, v, 0, 0)
    for i in range(y0, y1 + 1):
        for j in range(x0, x1 + 1):
            shade_pixel(views, r, p, v, i, j, tile + i * W + j)


@ti.func
def cast_bins_loop(model: ti.template(), views: ti.template(), r: ti.template(), near):
    """CPU schedule of the culled cast: one task per 8x8 bin, cast (:func:`cast_bin`) then
    shaded while hot. Per pixel the primitives are still met in ascending order with the same
    arithmetic, so the result is bit-identical to ``cast_loop`` + ``shade_loop``."""
    for p, v, by, bx in ti.ndrange(r.dims[0], r.dims[1], r.bin_count.shape[2], r.bin_count.shape[3]):
        if cast_bin(model, views, r, near, p, v, by, bx, True) > 0:
            shade_bin(views, r, p, v, by, bx)


@ti.func
def shade_pixel(views: ti.template(), r: ti.template(), p, v, i, j, q):
    """Hit -> primitive id, world normal and depth along the ray of atlas pixel (p, v, i, j) at
    flat index q (one code path for either cast)."""
    hit = r.prim_id[q]
    if hit >= 0:
        k, surf = hit // 3, hit % 3
        dx, dy = ray_x(views, v, j), ray_y(views, v, i)
        s = r.depth[q]
        n_cam = surface_normal(r, p, v, k, surf, dx, dy, s)
        M = views.view_from_world[v]
        r.normal[q] = ti.Vector([
            M[0, 0] * n_cam[0] + M[1, 0] * n_cam[1] + M[2, 0] * n_cam[2],
            M[0, 1] * n_cam[0] + M[1, 1] * n_cam[1] + M[2, 1] * n_cam[2],
            M[0, 2] * n_cam[0] + M[1, 2] * n_cam[1] + M[2, 2] * n_cam[2]], ti.f32)
        r.depth[q] = s * ti.sqrt(dx * dx + dy * dy + 1.0)
        r.prim_id[q] = k


@ti.func
def shade_loop(views: ti.template(), r: ti.template()):
    """Shading after the pixel-schedule cast. Only bins that some primitive's box meets can
    hold a hit (the boxes are conservative), so empty bins are skipped; background normals
    are left unwritten (never read; :meth:`TileRenderer.to_numpy` zeroes them)."""
    P, V, H, W = r.dims[0], r.dims[1], r.dims[2], r.dims[3]
    for p, v, by, bx in ti.ndrange(P, V, r.bin_count.shape[2], r.bin_count.shape[3]):
        if r.bin_count[p, v, by, bx] > 0:
            y0, x0 = by * BIN, bx * BIN
            for i in range(y0, ti.min(y0 + BIN, H)):
                for j in range(x0, ti.min(x0 + BIN, W)):
                    shade_pixel(views, r, p, v, i, j, pixel(V, H, W, p, v, i, j))


@ti.func
def render_loops(model: ti.template(), views: ti.template(), r: ti.template(), near, cull: ti.template(),
                 bins: ti.template()):
    """Cast and shade every (pose, view) tile after :func:`setup_loops`, as top-level loops of
    the calling kernel; ``bins``: the bin schedule (needs ``cull``)."""
    if ti.static(cull and bins):
        cast_bins_loop(model, views, r, near)
    else:
        cast_loop(model, views, r, near, cull)
        shade_loop(views, r)


def _render_body(cull: bool, bins: bool):
    """The render kernel for one (cull, bins) choice, closed over instead of passed as template
    arguments, so that :class:`taichand.launch.PreparedKernel` can launch it."""

    @ti.kernel
    def render_kernel(joint_table: I32_2D, joint_fixed: MAT4_2D,
                      prim_table: I32_2D, prim_shape: MAT4_3D,
                      poses: F32_2D, joints: MAT4_2D,
                      view_from_world: MAT4_1D, intrinsics: F32_2D,
                      quadric: MAT4_3D, zw_rows: VEC8_3D,
                      rect: IVEC4_3D, bin_count: I32_4D,
                      bin_list: I32_5D, dims: I32_1D,
                      depth: F32_1D, normal: VEC3_1D,
                      prim_id: I32_1D, near: ti.f32):
        """Stage kernel: poses -> joint frames -> set-up -> the atlas (ModelBuffers, PoseBuffers,
        ViewBuffers, RasterBuffers in their field order)."""
        model = ti.static(ModelBuffers(joint_table, joint_fixed, prim_table, prim_shape))
        views = ti.static(ViewBuffers(view_from_world, intrinsics))
        r = ti.static(RasterBuffers(quadric, zw_rows, rect, bin_count, bin_list, dims, depth, normal, prim_id))
        joints_loop(joint_table, joint_fixed, poses, joints)
        setup_loops(model, joints, views, r, near)
        render_loops(model, views, r, near, ti.static(cull), ti.static(bins))

    return render_kernel


@functools.cache
def render_kernel(cull: bool, bins: bool):
    """The render stage kernel for a (cull, bins) choice, made once per process."""
    return _render_body(bool(cull), bool(bins))


@ti.kernel
def _set_live_poses(dims: I32_1D, n: ti.i32):
    """RasterBuffers.dims[0] (the live P) := n, in stream order (TileRenderer.live_poses)."""
    dims[0] = n


_SET_LIVE_POSES = PreparedKernel(_set_live_poses)  # twice per hold: Taichi's per-call path costs more than the kernel


@ti.kernel
def front_pixels_kernel(dims: I32_1D, prim_id: I32_1D, counts: I32_2D):
    """counts (V, K): how many pixels of pose 0's tiles show primitive k in front, per view
    (pose 0's V tiles open the atlas: :func:`pixel`)."""
    V, H, W = dims[1], dims[2], dims[3]
    for v, k in ti.ndrange(counts.shape[0], counts.shape[1]):
        counts[v, k] = 0
    for q in range(V * H * W):
        k = prim_id[q]
        if k >= 0:
            ti.atomic_add(counts[q // (H * W), k], 1)


def default_schedule() -> str:
    """The default schedule: "bins" on the CPU backend, "pixels" on GPUs (Taichi must be
    initialized). Read from Taichi's own configuration, so a program that calls ``ti.init``
    itself instead of :func:`taichand.init` gets the CPU schedule too (measured: a tracker at 64
    particles, one view, tile 32 spent 3.8 ms per generation in the pixel schedule's cast on the
    CPU, 1.6 ms in the bins schedule's)."""
    return "bins" if runs_on_cpu() else "pixels"


def resolve_schedule(settings: RenderSettings, cull: bool | None, schedule: str | None) -> tuple[bool, bool]:
    """(cull, bins) from the render options, defaults filled in and checked."""
    cull = settings.cull if cull is None else bool(cull)
    schedule = schedule or default_schedule()
    if schedule not in ("bins", "pixels"):
        raise ValueError(f"schedule must be 'bins' or 'pixels', got {schedule!r}")
    return cull, cull and schedule == "bins"


class TileRenderer:
    """Renders P poses (``kin.poses``, filled in place) from V cameras into P x V tiles.

    Owns the :class:`ViewBuffers` and :class:`RasterBuffers` of one batch; the kernels are
    module-level, so a renderer of another size reuses the same compiled code.

    Args:
        model: the hand model.
        num_poses: P.
        num_views: V.
        height, width: tile size in pixels (a full-frame render is a single large tile).
        kinematics: an existing pose batch to render (default: a new one of ``num_poses``).
    """

    def __init__(self, model: HandModel, num_poses: int, num_views: int, height: int, width: int | None = None,
                 settings: RenderSettings = RenderSettings(), kinematics: BatchedKinematics | None = None):
        width = height if width is None else width
        if int(num_views) < 1 or int(height) < 1 or int(width) < 1:
            raise ValueError(f"need num_views, height, width >= 1, got {num_views}, {height}, {width}")
        self.settings = settings
        self.kin = kinematics if kinematics is not None else BatchedKinematics(model, num_poses)
        if self.kin.num_poses != int(num_poses):
            raise ValueError("kinematics batch size does not match num_poses")
        self.P, self.V, self.H, self.W = int(num_poses), int(num_views), int(height), int(width)
        self.views = ViewBuffers.allocate(self.V)
        self.raster = RasterBuffers.allocate(self.P, self.V, self.H, self.W)
        self.cameras: list[Camera] = []
        self._launches = PreparedLaunches(render_kernel)  # by (cull, bins)
        self._front = ti.ndarray(ti.i32, (self.V, NUM_PRIMITIVES))  # front_pixels' counts

    # ------------------------------------------------------------------ host-side set-up
    def set_views(self, cameras: Sequence[Camera]) -> None:
        """Upload V ideal-pinhole cameras whose image size is the tile size."""
        if len(cameras) != self.V:
            raise ValueError(f"expected {self.V} cameras, got {len(cameras)}")
        for c in cameras:
            if (c.width, c.height) != (self.W, self.H):
                raise ValueError(f"camera {c.name!r} is {c.width}x{c.height}, the tiles are {self.W}x{self.H}")
            if c.has_distortion:
                raise ValueError(f"camera {c.name!r} has lens distortion; render with its undistorted (zoomed) camera")
        self.cameras = list(cameras)
        self.views.view_from_world.from_numpy(np.stack([c.camera_from_world for c in cameras]).astype(np.float32))
        self.views.intrinsics.from_numpy(np.array([view_intrinsics(c) for c in cameras], np.float32))

    def set_poses(self, poses) -> None:
        self.kin.set_poses(poses)

    def resolve(self, cull: bool | None, schedule: str | None) -> tuple[bool, bool]:
        return resolve_schedule(self.settings, cull, schedule)

    @contextmanager
    def live_poses(self, n: int):
        """Inside the block only poses 0 .. n-1 are rendered, reduced, scored and told (the live
        P in ``RasterBuffers.dims``); the atlas tiles, sums and E of the others are left as they
        were. For evaluating a few poses in a large batch (the tracker's hold) at their cost."""
        n = int(n)
        if not 1 <= n <= self.P:
            raise ValueError(f"live poses must be 1..{self.P}, got {n}")
        # Written by a kernel, not from the host: a launch is ordered with the kernels before and
        # after it on every backend, where a host write to device memory is not (measured on
        # Vulkan: the restoring write landed before the queued generation ran).
        _SET_LIVE_POSES(self.raster.dims, n)
        try:
            yield
        finally:
            _SET_LIVE_POSES(self.raster.dims, self.P)

    # ------------------------------------------------------------------ public
    def render(self, cull: bool | None = None, schedule: str | None = None) -> None:
        """Render every (pose, view) tile from the poses already on the device (stays there).

        ``schedule``: "bins" (one task per 8x8 bin, best on CPUs) or "pixels" (one thread per
        pixel, for GPUs); default by backend. Both give bit-identical images."""
        self._launches(self.resolve(cull, schedule), *self.kin.tables, *self.kin.batch, *self.views, *self.raster,
                       float(self.settings.near))

    def front_pixels(self) -> np.ndarray:
        """(V, K) int: per view, the pixels of the first pose's tile that show each primitive in
        front after :meth:`render`, counted on the device; K x V numbers come back. (A tracker
        generation's fused depth-view pass leaves hits unshaded and empty bins stale, so count
        after a render of your own.)"""
        front_pixels_kernel(self.raster.dims, self.raster.prim_id, self._front)
        return self._front.to_numpy()

    def to_numpy(self) -> RenderOutput:
        shape = (self.P, self.V, self.H, self.W)
        depth = self.raster.depth.to_numpy().reshape(shape)
        depth[depth >= INF * 0.5] = np.inf
        prim = self.raster.prim_id.to_numpy().reshape(shape)
        normal = self.raster.normal.to_numpy().reshape(shape + (3,))
        normal[prim < 0] = 0.0
        return RenderOutput(depth, normal, prim, prim >= 0)
