"""The objective E(h, M) of Eq. 3-5, for all P hypotheses at once, in Taichi.

Cue-map generation and reduction (paper Sec. 2.5) are one pass over the atlas: per (particle,
view, tile row) a thread walks the row, derives the rendered edge r_e of each pixel from the
rendered silhouette, primitive ids, normals and depths of its 4-neighbourhood, and accumulates
sum r_s, sum (o_s XOR r_s), sum r_e and sum (o_d * r_e); one atomic add per row and sum folds the
rows into the tile's sums. The per-view sum o_s is computed once per multiframe.

Eq. 4's second numerator is the chamfer term sum(o_d * r_e) (DESIGN.md: the printed o_d * r_s
is a typo), with o_d in tile pixels and clamped to ``dist_clamp``.
"""
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from .pose import index as pose_index
from .render import TileRenderer

#: Pose indices of the base abduction of index, middle, ring, little (kc pairs are neighbours).
ABDUCTION_INDEX = tuple(pose_index(f"{f}_base_abduction") for f in ("index", "middle", "ring", "little"))
NUM_SUMS = 4  # r_s, o_s xor r_s, r_e, o_d * r_e
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


@dataclass(frozen=True)
class ObjectiveSettings:
    """lam: edge-term weight (Eq. 4). lam_k: kc weight (Eq. 3). eps: the denominators' epsilon.
    edge_angle_deg / edge_depth_mm: a rendered pixel is an edge where a 4-neighbour shows another
    primitive whose normal turns more than this angle or whose depth jumps more than this, or where
    the silhouette ends. dist_clamp: o_d clamp in tile pixels."""

    lam: float = 10.0
    lam_k: float = 10.0
    eps: float = 1e-6
    edge_angle_deg: float = 45.0
    edge_depth_mm: float = 10.0
    dist_clamp: float = 5.0


@ti.data_oriented
class EdgeDetector:
    """Rendered edges r_e from a renderer's atlas (shared by the objective and full-frame maps)."""

    def __init__(self, renderer: TileRenderer, settings: ObjectiveSettings):
        self.r = renderer
        self.cos_t = float(math.cos(math.radians(settings.edge_angle_deg)))
        self.depth_t = float(settings.edge_depth_mm)
        self._map = None

    @ti.func
    def is_edge(self, p, v, i, j) -> ti.i32:
        r = self.r
        k = r.prim_id[p, v, i, j]
        e = 0
        if k >= 0:
            n = r.normal[p, v, i, j]
            d = r.depth[p, v, i, j]
            for t in ti.static(range(4)):
                ni = i + ti.static(_NEIGHBOURS[t][0])
                nj = j + ti.static(_NEIGHBOURS[t][1])
                if ni >= 0 and ni < r.H and nj >= 0 and nj < r.W:
                    kn = r.prim_id[p, v, ni, nj]
                    if kn < 0:
                        e = 1
                    elif kn != k:
                        if n.dot(r.normal[p, v, ni, nj]) < self.cos_t or ti.abs(d - r.depth[p, v, ni, nj]) > self.depth_t:
                            e = 1
        return e

    @ti.kernel
    def _fill(self, out: ti.template()):
        for p, v, i, j in out:
            out[p, v, i, j] = ti.u8(self.is_edge(p, v, i, j))

    def edge_map(self) -> np.ndarray:
        """(P, V, H, W) uint8 0/1 rendered edges of the current atlas."""
        if self._map is None:
            self._map = ti.field(ti.u8, shape=(self.r.P, self.r.V, self.r.H, self.r.W))
        self._fill(self._map)
        return self._map.to_numpy()


@ti.data_oriented
class Objective:
    """E[P] for the poses in ``renderer.kin.poses`` against V observation tiles.

    Call :meth:`set_observation` once per multiframe, then :meth:`evaluate` per generation; the
    scores stay on the device in ``self.E`` (and the four sums per tile in ``self.sums``).
    """

    def __init__(self, renderer: TileRenderer, settings: ObjectiveSettings = ObjectiveSettings()):
        self.renderer = r = renderer
        self.settings = settings
        self.edges = EdgeDetector(renderer, settings)
        self.obs_skin = ti.field(ti.f32, shape=(r.V, r.H, r.W))
        self.obs_dist = ti.field(ti.f32, shape=(r.V, r.H, r.W))
        self.obs_skin_sum = ti.field(ti.f32, shape=r.V)
        self.view_weight = ti.field(ti.f32, shape=r.V)
        self.sums = ti.field(ti.f32, shape=(r.P, r.V, NUM_SUMS))
        self.E = ti.field(ti.f32, shape=r.P)

    def set_observation(self, skin: np.ndarray, dist: np.ndarray, view_weight=None) -> None:
        """Upload (V, H, W) skin 0/1 and distance (tile pixels) tiles; ``view_weight`` (V,) lets
        views that cannot see the hand drop out of Eq. 3 (default: all 1)."""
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
        self.obs_skin.from_numpy((skin > 0.5).astype(np.float32))
        self.obs_dist.from_numpy(np.minimum(dist, self.settings.dist_clamp))
        self.view_weight.from_numpy(w)
        self._skin_sums()

    @ti.kernel
    def _skin_sums(self):
        for v in self.obs_skin_sum:
            self.obs_skin_sum[v] = 0.0
        for v, i, j in self.obs_skin:
            self.obs_skin_sum[v] += self.obs_skin[v, i, j]

    @ti.func
    def row_sums(self, p, v, i):
        r = self.renderer
        rs, xo, re, ch = 0.0, 0.0, 0.0, 0.0
        for j in range(r.W):
            sil = 1.0 if r.prim_id[p, v, i, j] >= 0 else 0.0
            rs += sil
            xo += ti.abs(sil - self.obs_skin[v, i, j])
            if sil > 0.0:
                if self.edges.is_edge(p, v, i, j):
                    re += 1.0
                    ch += self.obs_dist[v, i, j]
        return ti.Vector([rs, xo, re, ch])

    @ti.kernel
    def _reduce_rows(self):
        """A thread per tile row, one atomic add per row and sum."""
        r = self.renderer
        for p, v, c in self.sums:
            self.sums[p, v, c] = 0.0
        for p, v, i in ti.ndrange(r.P, r.V, r.H):
            t = self.row_sums(p, v, i)
            for c in ti.static(range(NUM_SUMS)):
                self.sums[p, v, c] += t[c]

    def _reduce(self, schedule: str | None = None):
        # One schedule on every backend: a task per tile row measured faster on the CPU than a
        # task per tile (9.7 vs 18.9 ms at P=64, V=8, S=64), and it suits GPUs.
        self._reduce_rows()

    @ti.func
    def kc(self, p):
        """Eq. 5: sum over adjacent finger pairs of -phi where phi < 0."""
        x = ti.static(self.renderer.kin.poses)
        total = 0.0
        for a in ti.static(range(3)):
            phi = x[p, ABDUCTION_INDEX[a]] - x[p, ABDUCTION_INDEX[a + 1]]
            if phi < 0.0:
                total -= phi
        return total

    @ti.kernel
    def _score(self):
        r = self.renderer
        eps, lam, lam_k = ti.static(self.settings.eps, self.settings.lam, self.settings.lam_k)
        for p in range(r.P):
            e = 0.0
            for v in range(r.V):
                d = (self.sums[p, v, 1] / (self.obs_skin_sum[v] + self.sums[p, v, 0] + eps)
                     + lam * self.sums[p, v, 3] / (self.sums[p, v, 2] + eps))
                e += self.view_weight[v] * d
            self.E[p] = e + lam_k * self.kc(p)

    def evaluate(self, cull: bool | None = None, schedule: str | None = None) -> None:
        """Render and score every pose in ``renderer.kin.poses``; results in ``self.E`` (device).
        ``schedule``: as :meth:`TileRenderer.render` ("bins" for CPUs, "pixels" for GPUs)."""
        self.renderer.render(cull, schedule)
        self._reduce(schedule)
        self._score()

    def scores(self) -> np.ndarray:
        return self.E.to_numpy()
