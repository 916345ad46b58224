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
from .backend import serial_small_loop
from .render import TileRenderer

#: Pose indices of the base abduction of index, middle, ring, little (kc pairs are neighbours).
ABDUCTION_INDEX = tuple(pose_index(f"{f}_base_abduction") for f in ("index", "middle", "ring", "little"))
NUM_SUMS = 4  # r_s, o_s xor r_s, r_e, o_d * r_e
NUM_PARTS = 6  # palm + five fingers (HandModel.primitive_part)
_NEIGHBOURS = ((1, 0), (-1, 0), (0, 1), (0, -1))


@ti.func
def view_distance(obs_skin_sum, rs, xor, re, ch, eps, lam, clamp):
    """Eq. 4 for one view from its sums: sum o_s, sum r_s, sum (o_s XOR r_s), sum r_e, sum o_d r_e.
    No rendered edge where skin is seen costs the clamp as chamfer mean (see ObjectiveSettings)."""
    chamfer = ch / (re + eps)
    if re < 0.5 and obs_skin_sum > 0.0:
        chamfer = clamp
    return xor / (obs_skin_sum + rs + eps) + lam * chamfer


@ti.func
def kc_penalty(abd):
    """Eq. 5 from the base abductions (index, middle, ring, little): sum of -phi where phi < 0."""
    total = 0.0
    for a in ti.static(range(3)):
        phi = abd[a] - abd[a + 1]
        if phi < 0.0:
            total -= phi
    return total


@dataclass(frozen=True)
class ObjectiveSettings:
    """lam: edge-term weight (Eq. 4). lam_k: kc weight (Eq. 3). eps: the denominators' epsilon.
    edge_angle_deg / edge_depth_mm: a rendered pixel is an edge where a 4-neighbour shows another
    primitive whose normal turns more than this angle or whose depth jumps more than this, or where
    the silhouette ends. dist_clamp: o_d clamp in tile pixels. part_sums: also split the sums by
    hand part (palm, each finger) by the primitive seen at each pixel (for finger recombination).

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
        """(C, V, H, W) uint8 0/1 rendered edges of the current atlas (C = the renderer's chunk)."""
        if self._map is None:
            self._map = ti.field(ti.u8, shape=(self.r.C, self.r.V, self.r.H, self.r.W))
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
        # Per part: r_s, sum over r_s of (1 - 2 o_s) (the XOR sum less sum o_s), r_e, o_d r_e.
        self.part_sums = ti.field(ti.f32, shape=(r.P, r.V, NUM_PARTS, NUM_SUMS) if settings.part_sums else (1, 1, 1, 1))
        self.part_of = ti.field(ti.i32, shape=len(r.kin.model.primitive_part))
        self.part_of.from_numpy(r.kin.model.primitive_part)
        self.E = ti.field(ti.f32, shape=r.P)
        self._cull, self._bins = r.resolve(None, None)
        self._serial = serial_small_loop(r.P * r.V * NUM_PARTS)
        self._serial_upload = serial_small_loop(r.V * r.H * r.W, limit=65536)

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
        self._upload(np.ascontiguousarray(skin), np.ascontiguousarray(dist), w)

    @ti.kernel
    def _upload(self, skin: ti.types.ndarray(), dist: ti.types.ndarray(), weight: ti.types.ndarray()):
        # One launch per multiframe: tiles thresholded and clamped, weights, per-view sum o_s.
        r = self.renderer
        ti.loop_config(serialize=True)
        for v in range(r.V):
            self.obs_skin_sum[v] = 0.0
            self.view_weight[v] = weight[v]
        if ti.static(self._serial_upload):
            # CPU: one serial pass summing in a local (V x S x S atomic adds on V floats from two
            # threads, plus a parallel launch, cost more than the loop itself).
            ti.loop_config(serialize=True)
            for v in range(r.V):
                total = 0.0
                for i in range(r.H):
                    for j in range(r.W):
                        total += self._store_tile_pixel(skin, dist, v, i, j)
                self.obs_skin_sum[v] = total
        else:
            for v, i, j in self.obs_skin:
                self.obs_skin_sum[v] += self._store_tile_pixel(skin, dist, v, i, j)

    @ti.func
    def _store_tile_pixel(self, skin: ti.template(), dist: ti.template(), v, i, j):
        """Thresholded skin and clamped distance of one tile pixel; returns the skin value."""
        s = 1.0 if skin[v, i, j] > 0.5 else 0.0
        self.obs_skin[v, i, j] = s
        self.obs_dist[v, i, j] = ti.min(dist[v, i, j], ti.static(self.settings.dist_clamp))
        return s

    @ti.kernel
    def _reduce(self, start: ti.i32):
        self.reduce_loops(start)

    @ti.func
    def reduce_loops(self, start):
        """Sums of the atlas chunk holding poses start ...

        Only silhouette pixels contribute once sum(o_s XOR r_s) is written as sum(o_s) +
        sum over r_s of (1 - 2 o_s), and only bins that some primitive's box meets can hold
        silhouette, so a thread takes one 8 x 8 bin, skips it when empty, and adds its four
        partial sums atomically."""
        r = self.renderer
        ti.loop_config(serialize=self._serial)
        for q, v in ti.ndrange(r.C, r.V):
            if start + q < r.P:
                self.sums[start + q, v, 0] = 0.0
                self.sums[start + q, v, 1] = self.obs_skin_sum[v]
                self.sums[start + q, v, 2] = 0.0
                self.sums[start + q, v, 3] = 0.0
                if ti.static(self.settings.part_sums):
                    for g, k in ti.ndrange(NUM_PARTS, NUM_SUMS):
                        self.part_sums[start + q, v, g, k] = 0.0
        for q, v, by, bx in ti.ndrange(r.C, r.V, r.BY, r.BX):
            p = start + q
            if p < r.P:
                if r.bin_count[p, v, by, bx] > 0:
                    rs, xo, re, ch = 0.0, 0.0, 0.0, 0.0
                    acc = ti.Matrix.zero(ti.f32, NUM_PARTS, NUM_SUMS)
                    y0, x0 = by * r.bin, bx * r.bin
                    for i in range(y0, ti.min(y0 + r.bin, r.H)):
                        for j in range(x0, ti.min(x0 + r.bin, r.W)):
                            k = r.prim_id[q, v, i, j]
                            if k >= 0:
                                x1 = 1.0 - 2.0 * self.obs_skin[v, i, j]
                                e1, c1 = 0.0, 0.0
                                if self.edges.is_edge(q, v, i, j):
                                    e1, c1 = 1.0, self.obs_dist[v, i, j]
                                rs += 1.0
                                xo += x1
                                re += e1
                                ch += c1
                                if ti.static(self.settings.part_sums):
                                    g = self.part_of[k]
                                    acc[g, 0] += 1.0
                                    acc[g, 1] += x1
                                    acc[g, 2] += e1
                                    acc[g, 3] += c1
                    if ti.static(self.settings.part_sums):
                        for g, m in ti.static(ti.ndrange(NUM_PARTS, NUM_SUMS)):
                            if acc[g, m] != 0.0:
                                self.part_sums[p, v, g, m] += acc[g, m]
                    self.sums[p, v, 0] += rs
                    self.sums[p, v, 1] += xo
                    self.sums[p, v, 2] += re
                    self.sums[p, v, 3] += ch

    @ti.func
    def kc(self, p):
        """Eq. 5 of pose p."""
        x = ti.static(self.renderer.kin.poses)
        return kc_penalty(ti.Vector([x[p, ABDUCTION_INDEX[a]] for a in ti.static(range(4))], ti.f32))

    @ti.kernel
    def _score(self):
        self.score_loop()

    @ti.func
    def score_loop(self):
        r = self.renderer
        eps, lam, lam_k = ti.static(self.settings.eps, self.settings.lam, self.settings.lam_k)
        clamp = ti.static(self.settings.dist_clamp)
        ti.loop_config(serialize=self._serial)
        for p in range(r.P):
            e = 0.0
            for v in range(r.V):
                e += self.view_weight[v] * view_distance(self.obs_skin_sum[v], self.sums[p, v, 0], self.sums[p, v, 1],
                                                         self.sums[p, v, 2], self.sums[p, v, 3], eps, lam, clamp)
            self.E[p] = e + lam_k * self.kc(p)

    @ti.func
    def evaluation_loops(self, cull: ti.template(), bins: ti.template()):
        """The whole evaluation as top-level loops of the calling kernel: joint frames, set-up,
        cast + reduce per atlas chunk, E. One launch instead of a dozen: on CPUs a launch costs
        tens of microseconds of Python, as much as a small batch's pixels. One atlas chunk only:
        with several, Taichi 1.7's SPIR-V codegen fails on the unrolled loops ("Value ... does not
        yet exist"), so :meth:`evaluate` launches chunked atlases kernel by kernel."""
        r = self.renderer
        ti.static_assert(len(r.chunk_starts) == 1, "the fused evaluation needs a single atlas chunk")
        r.kin.joints_loop()
        r.setup_loops()
        r.render_chunk_loops(0, cull, bins)
        self.reduce_loops(0)
        self.score_loop()

    @ti.kernel
    def _evaluate(self, cull: ti.template(), bins: ti.template()):
        self.evaluation_loops(cull, bins)

    # The problem protocol of Swarm.run_generation: default render options, no step hooks.
    @ti.func
    def evaluate_loops(self):
        self.evaluation_loops(ti.static(self._cull), ti.static(self._bins))

    @ti.func
    def before_step(self):
        pass

    @ti.func
    def after_step(self):
        pass

    def evaluate(self, cull: bool | None = None, schedule: str | None = None) -> None:
        """Render and score every pose in ``renderer.kin.poses``; results in ``self.E`` (device).
        ``schedule``: as :meth:`TileRenderer.render` ("bins" for CPUs, "pixels" for GPUs)."""
        if len(self.renderer.chunk_starts) > 1:
            self.evaluate_steps(cull, schedule)
        else:
            self._evaluate(*self.renderer.resolve(cull, schedule))

    def evaluate_steps(self, cull: bool | None = None, schedule: str | None = None) -> None:
        """:meth:`evaluate` launched kernel by kernel (FK, set-up, cast, reduce, score), for
        profiling each stage and for checking the fused launch against it."""
        r = self.renderer
        r.prepare()
        for start in r.chunk_starts:
            r.render_chunk(start, cull, schedule)
            self._reduce(start)
        self._score()

    def scores(self) -> np.ndarray:
        return self.E.to_numpy()
