"""The tiled batch ray caster (paper Sec. 2.5, "geometry rendering").

P hand hypotheses x V views are rendered in one launch into an atlas of P x V tiles of H x W
pixels. Each pixel casts the ray of its tile camera and intersects it with every primitive that
can cover it, as a quadric: with ``Tinv`` the inverse of ``camera_from_world . T`` (T = Tk . Ts,
Eq. 2), the surface is ``X^T Q X = 0`` with ``Q = Tinv^T Q0 Tinv`` (Q0 = diag(1,1,1,-1) for the
unit sphere, diag(1,1,0,-1) for the unit cylinder's side). Rays start at the camera centre, so in
camera coordinates ``X = (s d, 1)`` and ``X^T Q X = a s^2 + 2 b s + c`` with c per primitive.
Cylinders are clipped to ``0 <= z/w <= 1`` in their unit frame (the projective Ts of Eq. 1 keeps
this exact, so a cone renders as a cone). Caps are closed per primitive (``prim_capped``): the hand
model leaves them all open because every end disc lies inside a joint sphere or a palm ellipsoid
(see ``HandModel.primitive_capped``), which a test checks against an all-closed render.

Culling: per (pose, view, primitive) the primitive's exact screen box (from the dual quadric of an
ellipsoid, or of a frustum's two end discs, plus a pixel) is computed once per generation, then per
8 x 8 pixel bin the list of primitives whose box meets it. A pixel tests only its bin's list,
in primitive order, with the same arithmetic as the unculled path: the images are bit-identical.

Multi-viewport clipping is implicit: each tile is its own field slice, so nothing bleeds.
"""

import math
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np
import taichi as ti

from .backend import serial_small_loop
from .camera import Camera
from .fk import BatchedKinematics, rigid_inverse
from .hand import CYLINDER, NUM_PRIMITIVES, HandModel

K_PRIM = NUM_PRIMITIVES
INF = 1e30


@dataclass(frozen=True)
class RenderSettings:
    """Renderer settings. ``bin_size``: culling bin edge in pixels; ``near``: nearest hit (mm)."""

    bin_size: int = 8
    near: float = 1.0
    cull: bool = True


class RenderBuffers(NamedTuple):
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
    """fx, fy, cx, cy and the inverse focals of a tile camera, as the renderer's views hold them
    (the inverses in float64 on the host)."""
    K = camera.K
    return (K[0, 0], K[1, 1], K[0, 2], K[1, 2], 1.0 / K[0, 0], 1.0 / K[1, 1])


@ti.data_oriented
class TileRenderer:
    """Renders P poses (``self.kin.poses``, filled in place) from V cameras into P x V tiles.

    Args:
        model: the hand model.
        num_poses: P.
        num_views: V.
        height, width: tile size in pixels (a full-frame render is a single large tile).
    """

    def __init__(self, model: HandModel, num_poses: int, num_views: int, height: int, width: int | None = None,
                 settings: RenderSettings = RenderSettings(), kinematics: BatchedKinematics | None = None,
                 chunk: int | None = None):
        width = height if width is None else width
        if int(num_views) < 1 or int(height) < 1 or int(width) < 1:
            raise ValueError(f"need num_views, height, width >= 1, got {num_views}, {height}, {width}")
        self.settings = settings
        self.kin = kinematics if kinematics is not None else BatchedKinematics(model, num_poses)
        if self.kin.num_poses != int(num_poses):
            raise ValueError("kinematics batch size does not match num_poses")
        self.P, self.V, self.H, self.W = int(num_poses), int(num_views), int(height), int(width)
        b = int(settings.bin_size)
        self.bin = b
        self.BY, self.BX = -(-self.H // b), -(-self.W // b)
        self._serial_bins = serial_small_loop(self.P * self.V * self.BY, limit=512)
        # The atlas holds ``chunk`` poses at a time (default all): the objective renders and reduces
        # the swarm chunk by chunk so the atlas stays in cache.
        self.C = min(self.P, int(chunk)) if chunk else self.P
        if self.C < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        P, V, H, W = self.P, self.V, self.H, self.W
        # Views: camera_from_world and (fx, fy, cx, cy) of each tile camera.
        self.view_from_world = ti.Matrix.field(4, 4, ti.f32, shape=V)
        self.intrinsics = ti.Vector.field(4, ti.f32, shape=V)
        self.inv_focal = ti.Vector.field(2, ti.f32, shape=V)
        # Per (pose, view, primitive): camera-frame quadric, the unit-frame z and w rows, screen box.
        self.quadric = ti.Matrix.field(4, 4, ti.f32, shape=(P, V, K_PRIM))
        self.zw_rows = ti.Vector.field(8, ti.f32, shape=(P, V, K_PRIM))
        self.rect = ti.Vector.field(4, ti.i32, shape=(P, V, K_PRIM))  # i0, i1, j0, j1 inclusive
        self.bin_count = ti.field(ti.i32, shape=(P, V, self.BY, self.BX))
        self.bin_list = ti.field(ti.i32, shape=(P, V, self.BY, self.BX, K_PRIM))
        # The atlas.
        self.depth = ti.field(ti.f32, shape=(self.C, V, H, W))
        self.normal = ti.Vector.field(3, ti.f32, shape=(self.C, V, H, W))
        self.prim_id = ti.field(ti.i32, shape=(self.C, V, H, W))
        self.cameras: list[Camera] = []
        from .backend import current

        # Fields belong to one backend for their whole life, so the schedule is fixed here.
        self.default_schedule = "bins" if current() == "cpu" else "pixels"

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
        # One upload per multiframe (a from_numpy per field would be three launches).
        self._upload_views(np.stack([c.camera_from_world for c in cameras]).astype(np.float32),
                           np.array([view_intrinsics(c) for c in cameras], np.float32))

    @ti.kernel
    def _upload_views(self, view_from_world: ti.types.ndarray(), intrinsics: ti.types.ndarray()):
        ti.loop_config(serialize=True)
        for v in range(self.V):
            for a, b in ti.static(ti.ndrange(4, 4)):
                self.view_from_world[v][a, b] = view_from_world[v, a, b]
            self.store_intrinsics(v, intrinsics, 0)

    @ti.func
    def store_intrinsics(self, v, values: ti.template(), col):
        """View v's intrinsics from ``values[v, col:col + 6]``, laid out as :func:`view_intrinsics`."""
        self.intrinsics[v] = ti.Vector([values[v, col], values[v, col + 1], values[v, col + 2], values[v, col + 3]],
                                       ti.f32)
        self.inv_focal[v] = ti.Vector([values[v, col + 4], values[v, col + 5]], ti.f32)

    def set_poses(self, poses) -> None:
        self.kin.set_poses(poses)

    # ------------------------------------------------------------------ kernels
    @ti.kernel
    def _setup(self):
        self.setup_loops()

    @ti.func
    def setup_loops(self):
        """Per (pose, view, primitive) quadrics and screen boxes, then the bin lists (two
        top-level loops of the calling kernel)."""
        for p, v, k in self.quadric:
            G = self.view_from_world[v] @ self.kin.joints[p, self.kin.prim_joint[k]]
            Tinv = self.kin.prim_shape_inv[k] @ rigid_inverse(G)
            Q0 = ti.Matrix([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, -1.0]], ti.f32)
            if self.kin.prim_kind[k] == CYLINDER:
                Q0[2, 2] = 0.0
            self.quadric[p, v, k] = Tinv.transpose() @ Q0 @ Tinv
            self.zw_rows[p, v, k] = ti.Vector([Tinv[2, 0], Tinv[2, 1], Tinv[2, 2], Tinv[2, 3],
                                               Tinv[3, 0], Tinv[3, 1], Tinv[3, 2], Tinv[3, 3]], ti.f32)
            # Screen box: exact for an ellipsoid, from its dual quadric; a frustum is the convex hull
            # of its two end discs (flat ellipsoids), so its box is the union of theirs.
            Tcam = G @ self.kin.prim_shape[k]
            box = ti.Vector([INF, -INF, INF, -INF], ti.f32)
            state = 0  # 0: in front, 1: crosses the near plane (whole tile), 2: wholly behind
            if self.kin.prim_kind[k] == CYLINDER:
                n_front, n_behind = 0, 0
                for end in ti.static(range(2)):
                    S = ti.Matrix([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, ti.static(float(end))],
                                   [0.0, 0.0, 0.0, 1.0]], ti.f32)
                    b, st = self.dual_box(Tcam @ S, v)
                    box = ti.Vector([ti.min(box[0], b[0]), ti.max(box[1], b[1]), ti.min(box[2], b[2]), ti.max(box[3], b[3])])
                    if st == 0:
                        n_front += 1
                    elif st == 2:
                        n_behind += 1
                state = 0 if n_front == 2 else (2 if n_behind == 2 else 1)
            else:
                box, state = self.dual_box(Tcam, v)
            i0, i1, j0, j1 = 0, self.H - 1, 0, self.W - 1
            if state == 2:
                i0, i1, j0, j1 = 1, 0, 1, 0
            elif state == 0:
                u0, u1, w0, w1 = box[0], box[1], box[2], box[3]
                if u1 < -2.0 or u0 > self.W + 1.0 or w1 < -2.0 or w0 > self.H + 1.0:
                    i0, i1, j0, j1 = 1, 0, 1, 0
                else:
                    # Clamp before the integer cast so far-off boxes cannot overflow it.
                    j0 = ti.max(ti.i32(ti.floor(ti.max(u0, -4.0))) - 1, 0)
                    j1 = ti.min(ti.i32(ti.ceil(ti.min(u1, self.W + 4.0))) + 1, self.W - 1)
                    i0 = ti.max(ti.i32(ti.floor(ti.max(w0, -4.0))) - 1, 0)
                    i1 = ti.min(ti.i32(ti.ceil(ti.min(w1, self.H + 4.0))) + 1, self.H - 1)
            self.rect[p, v, k] = ti.Vector([i0, i1, j0, j1])
        # Bin lists, one bin row per task: each primitive (in ascending order, so lists are
        # deterministic) is appended to the bins its box spans.
        ti.loop_config(serialize=self._serial_bins)
        for p, v, by in ti.ndrange(self.P, self.V, self.BY):
            for bx in range(self.BX):
                self.bin_count[p, v, by, bx] = 0
            y0, y1 = by * self.bin, by * self.bin + self.bin - 1
            for k in range(K_PRIM):
                rc = self.rect[p, v, k]
                if rc[0] <= y1 and rc[1] >= y0 and rc[0] <= rc[1] and rc[2] <= rc[3]:
                    for bx in range(rc[2] // self.bin, rc[3] // self.bin + 1):
                        n = self.bin_count[p, v, by, bx]
                        self.bin_list[p, v, by, bx, n] = k
                        self.bin_count[p, v, by, bx] = n + 1

    @ti.func
    def dual_box(self, M, v):
        """Pixel box (u0, u1, w0, w1) of the ellipsoid ``M . unit sphere`` (camera frame) and its
        state: 0 wholly in front of the near plane, 1 crossing it, 2 wholly behind."""
        Qd = M @ ti.Matrix([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, -1.0]], ti.f32) @ M.transpose()
        near = self.settings.near
        w = Qd[3, 3]
        state = 1
        box = ti.Vector([0.0, 0.0, 0.0, 0.0], ti.f32)
        if w < 0.0:
            cz = Qd[2, 3] / w
            apart = (Qd[2, 2] - 2.0 * near * Qd[2, 3] + near * near * w) / w  # > 0: the plane misses it
            if apart > 0.0:
                state = 0 if cz > near else 2
        if state == 0:
            fx, fy, cx, cy = self.intrinsics[v][0], self.intrinsics[v][1], self.intrinsics[v][2], self.intrinsics[v][3]
            c33 = Qd[2, 2]
            du = ti.sqrt(ti.max(Qd[0, 2] * Qd[0, 2] - Qd[0, 0] * c33, 0.0))
            dv = ti.sqrt(ti.max(Qd[1, 2] * Qd[1, 2] - Qd[1, 1] * c33, 0.0))
            ua, ub = (Qd[0, 2] - du) / c33, (Qd[0, 2] + du) / c33
            va, vb = (Qd[1, 2] - dv) / c33, (Qd[1, 2] + dv) / c33
            box = ti.Vector([fx * ti.min(ua, ub) + cx, fx * ti.max(ua, ub) + cx, fy * ti.min(va, vb) + cy, fy * ti.max(va, vb) + cy])
        return box, state

    @ti.func
    def row_coeffs(self, p, v, k, dy):
        """The ray test of primitive k along a pixel row (fixed dy) as polynomials in dx:
        a = (A2 dx + A1) dx + A0, b = B1 dx + B0, c; the unit-frame z and w of the ray point
        are zc + s (Z1 dx + Z0) and wc + s (W1 dx + W0). Hoisted out of a row by the bin
        schedule, evaluated per pixel by the pixel schedule: the same arithmetic either way."""
        Q = self.quadric[p, v, k]
        zw = self.zw_rows[p, v, k]
        return ti.Vector([Q[0, 0], 2.0 * (Q[0, 1] * dy + Q[0, 2]), (Q[1, 1] * dy + 2.0 * Q[1, 2]) * dy + Q[2, 2],
                          Q[0, 3], Q[1, 3] * dy + Q[2, 3], Q[3, 3],
                          zw[0], zw[1] * dy + zw[2], zw[4], zw[5] * dy + zw[6], zw[3], zw[7]], ti.f32)

    @ti.func
    def hit_at(self, kind, capped, R, dx):
        """Nearest hit along ray (dx, dy, 1) given the row coefficients R of a primitive:
        (s, surface) with s = INF for a miss; surface 0 = quadric, 1 = cap z=0, 2 = cap z=1."""
        a = (R[0] * dx + R[1]) * dx + R[2]
        b = R[3] * dx + R[4]
        c = R[5]
        near = self.settings.near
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
                for r in ti.static(range(2)):
                    s = (-b + (2 * r - 1) * sq) * inv_a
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
    def intersect(self, p, v, k, dx, dy):
        return self.hit_at(self.kin.prim_kind[k], self.kin.prim_capped[k], self.row_coeffs(p, v, k, dy), dx)

    @ti.func
    def surface_normal(self, p, v, k, surf, dx, dy, s):
        """Unit normal (camera frame) at the hit, facing the camera."""
        n = ti.Vector([0.0, 0.0, 0.0], ti.f32)
        if surf == 0:
            Q = self.quadric[p, v, k]
            X = ti.Vector([s * dx, s * dy, s, 1.0], ti.f32)
            g = Q @ X
            n = ti.Vector([g[0], g[1], g[2]], ti.f32)
        else:
            zw = self.zw_rows[p, v, k]
            n = ti.Vector([zw[0], zw[1], zw[2]], ti.f32)
            if surf == 2:
                n -= ti.Vector([zw[4], zw[5], zw[6]], ti.f32)
        d = ti.Vector([dx, dy, 1.0], ti.f32)
        if n.dot(d) > 0.0:
            n = -n
        return n.normalized(1e-30)

    @ti.func
    def ray_x(self, v, j):
        return (ti.f32(j) - self.intrinsics[v][2]) * self.inv_focal[v][0]

    @ti.func
    def ray_y(self, v, i):
        return (ti.f32(i) - self.intrinsics[v][3]) * self.inv_focal[v][1]

    @ti.func
    def pixel_ray(self, v, i, j):
        return self.ray_x(v, j), self.ray_y(v, i)

    @ti.func
    def cast_loop(self, cull: ti.template(), start):
        """Nearest hit per pixel: writes ``hit = 3 k + surface`` (or -1) and the ray parameter s,
        for poses start .. start + C - 1 (atlas slot q = pose - start)."""
        for q, v, i, j in self.depth:
            p = ti.min(start + q, self.P - 1)
            dx, dy = self.pixel_ray(v, i, j)
            best, best_hit = INF, -1
            if ti.static(cull):
                by, bx = i // self.bin, j // self.bin
                for m in range(self.bin_count[p, v, by, bx]):
                    k = self.bin_list[p, v, by, bx, m]
                    rc = self.rect[p, v, k]
                    if i >= rc[0] and i <= rc[1] and j >= rc[2] and j <= rc[3]:
                        s, surf = self.intersect(p, v, k, dx, dy)
                        if s < best:
                            best, best_hit = s, 3 * k + surf
            else:
                for k in range(K_PRIM):
                    s, surf = self.intersect(p, v, k, dx, dy)
                    if s < best:
                        best, best_hit = s, 3 * k + surf
            self.prim_id[q, v, i, j] = best_hit
            self.depth[q, v, i, j] = best

    @ti.func
    def cast_bins_loop(self, start):
        """CPU schedule of the culled cast: one task per 8x8 bin; each listed primitive is swept
        over its box within the bin, row coefficients hoisted, then the bin is shaded while hot.
        Per pixel the primitives are still met in ascending order with the same arithmetic, so
        the result is bit-identical to ``cast_loop`` + ``shade_loop``."""
        for q, v, by, bx in ti.ndrange(self.C, self.V, self.BY, self.BX):
            p = ti.min(start + q, self.P - 1)
            y0, x0 = by * self.bin, bx * self.bin
            y1, x1 = ti.min(y0 + self.bin, self.H) - 1, ti.min(x0 + self.bin, self.W) - 1
            for i in range(y0, y1 + 1):
                for j in range(x0, x1 + 1):
                    self.prim_id[q, v, i, j] = -1
                    self.depth[q, v, i, j] = INF
            n = self.bin_count[p, v, by, bx]
            for m in range(n):
                k = self.bin_list[p, v, by, bx, m]
                rc = self.rect[p, v, k]
                kind, capped = self.kin.prim_kind[k], self.kin.prim_capped[k]
                for i in range(ti.max(rc[0], y0), ti.min(rc[1], y1) + 1):
                    R = self.row_coeffs(p, v, k, self.ray_y(v, i))
                    for j in range(ti.max(rc[2], x0), ti.min(rc[3], x1) + 1):
                        s, surf = self.hit_at(kind, capped, R, self.ray_x(v, j))
                        if s < self.depth[q, v, i, j]:
                            self.depth[q, v, i, j] = s
                            self.prim_id[q, v, i, j] = 3 * k + surf
            if n > 0:
                for i in range(y0, y1 + 1):
                    for j in range(x0, x1 + 1):
                        self.shade_pixel(q, p, v, i, j)

    @ti.func
    def shade_pixel(self, q, p, v, i, j):
        """Hit -> primitive id, world normal and depth along the ray (one code path for any cast)."""
        hit = self.prim_id[q, v, i, j]
        if hit >= 0:
            k, surf = hit // 3, hit % 3
            dx, dy = self.pixel_ray(v, i, j)
            s = self.depth[q, v, i, j]
            n_cam = self.surface_normal(p, v, k, surf, dx, dy, s)
            M = self.view_from_world[v]
            self.normal[q, v, i, j] = ti.Vector([
                M[0, 0] * n_cam[0] + M[1, 0] * n_cam[1] + M[2, 0] * n_cam[2],
                M[0, 1] * n_cam[0] + M[1, 1] * n_cam[1] + M[2, 1] * n_cam[2],
                M[0, 2] * n_cam[0] + M[1, 2] * n_cam[1] + M[2, 2] * n_cam[2]], ti.f32)
            self.depth[q, v, i, j] = s * ti.sqrt(dx * dx + dy * dy + 1.0)
            self.prim_id[q, v, i, j] = k

    @ti.func
    def shade_loop(self, start):
        """Shading after the pixel-schedule cast. Only bins that some primitive's box meets can
        hold a hit (the boxes are conservative), so empty bins are skipped; background normals
        are left unwritten (never read; :meth:`to_numpy` zeroes them)."""
        for q, v, by, bx in ti.ndrange(self.C, self.V, self.BY, self.BX):
            p = ti.min(start + q, self.P - 1)
            if self.bin_count[p, v, by, bx] > 0:
                y0, x0 = by * self.bin, bx * self.bin
                for i in range(y0, ti.min(y0 + self.bin, self.H)):
                    for j in range(x0, ti.min(x0 + self.bin, self.W)):
                        self.shade_pixel(q, p, v, i, j)

    @ti.func
    def render_chunk_loops(self, start, cull: ti.template(), bins: ti.template()):
        """:meth:`render_chunk` as top-level loops of the calling kernel (one launch for a fused
        evaluation); ``bins``: the bin schedule (needs ``cull``)."""
        if ti.static(cull and bins):
            self.cast_bins_loop(start)
        else:
            self.cast_loop(cull, start)
            self.shade_loop(start)

    @ti.kernel
    def _render_chunk(self, start: ti.i32, cull: ti.template(), bins: ti.template()):
        self.render_chunk_loops(start, cull, bins)

    def resolve(self, cull: bool | None, schedule: str | None) -> tuple[bool, bool]:
        """(cull, bins) from the render options, defaults filled in and checked."""
        cull = self.settings.cull if cull is None else bool(cull)
        schedule = schedule or self.default_schedule
        if schedule not in ("bins", "pixels"):
            raise ValueError(f"schedule must be 'bins' or 'pixels', got {schedule!r}")
        return cull, cull and schedule == "bins"

    # ------------------------------------------------------------------ public
    def prepare(self) -> None:
        """Forward kinematics and per-primitive set-up for the poses in ``kin.poses``."""
        self.kin.run()
        self._setup()

    @property
    def chunk_starts(self) -> range:
        return range(0, self.P, self.C)

    def render(self, cull: bool | None = None, schedule: str | None = None) -> None:
        """Render every (pose, view) tile from the poses already in the field (stays on device).
        With ``chunk < num_poses`` the atlas ends up holding the last chunk.

        ``schedule``: "bins" (one task per 8x8 bin, best on CPUs) or "pixels" (one thread per
        pixel, for GPUs); default by backend. Both give bit-identical images."""
        self.prepare()
        for start in self.chunk_starts:
            self.render_chunk(start, cull, schedule)

    def render_chunk(self, start: int, cull: bool | None = None, schedule: str | None = None) -> None:
        """Cast and shade poses ``start .. start + C - 1`` into the atlas (after :meth:`prepare`)."""
        self._render_chunk(start, *self.resolve(cull, schedule))

    def to_numpy(self) -> RenderBuffers:
        depth = self.depth.to_numpy()
        depth[depth >= INF * 0.5] = np.inf
        prim = self.prim_id.to_numpy()
        normal = self.normal.to_numpy()
        normal[prim < 0] = 0.0
        return RenderBuffers(depth, normal, prim, prim >= 0)
