"""Canonical PSO with constriction (paper Sec. 2.4, Eq. 6-7), in place on device buffers.

The maths in small steps (module-level kernels over :class:`taichand.buffers.SwarmBuffers`) so
the caller owns the loop:

    swarm.reset_around(centre, sigma, seed)       # or reset_uniform(seed)
    for g in range(generations):
        evaluate(swarm.x) -> scores (P,) ndarray   # e.g. Objective.evaluate()
        swarm.tell(scores)                         # personal / global bests, history[g]
        if g < generations - 1: swarm.step()       # Eq. 6-7, bounds

Random numbers come from a counter-based hash (seed, generation, particle, dimension) evaluated
inside the kernels: the same seed gives the same swarm on any backend and any thread count
(Taichi's ``ti.random`` is seeded once per ``ti.init`` and its streams follow thread scheduling).
"""
import math
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
import taichi as ti

from .backend import light_loops_serial
from .buffers import F32_1D, F32_2D, I32_1D, SwarmBuffers


def constriction(c1: float, c2: float) -> float:
    """Clerc & Kennedy's K = 2 / |2 - psi - sqrt(psi^2 - 4 psi)|, psi = c1 + c2 > 4."""
    psi = c1 + c2
    if psi <= 4.0:
        raise ValueError(f"constriction needs c1 + c2 > 4, got {psi}")
    return 2.0 / abs(2.0 - psi - math.sqrt(psi * psi - 4.0 * psi))


@dataclass(frozen=True)
class PSOSettings:
    """c1: cognitive, c2: social weight (the paper's 2.8 and 1.3)."""

    c1: float = 2.8
    c2: float = 1.3

    @property
    def K(self) -> float:
        return constriction(self.c1, self.c2)


@ti.func
def _mix(x: ti.u32) -> ti.u32:
    # lowbias32 (C. Wellons): a well-distributed 32-bit integer hash.
    x ^= x >> 16
    x *= ti.u32(0x7FEB352D)
    x ^= x >> 15
    x *= ti.u32(0x846CA68B)
    x ^= x >> 16
    return x


@ti.func
def uniform01(seed: ti.u32, a: ti.i32, b: ti.i32, c: ti.i32, stream: ti.i32) -> ti.f32:
    """A uniform number in [0, 1) from (seed, a, b, c, stream)."""
    h = _mix(seed ^ _mix(ti.u32(a) * ti.u32(0x9E3779B1) + _mix(ti.u32(b) * ti.u32(0x85EBCA77)
                                                              + _mix(ti.u32(c) * ti.u32(0xC2B2AE3D) + ti.u32(stream)))))
    return ti.f32(h >> 8) * (1.0 / 16777216.0)


@ti.func
def normal01(seed: ti.u32, a: ti.i32, b: ti.i32, c: ti.i32) -> ti.f32:
    """A standard normal number (Box-Muller on two hashed uniforms)."""
    u1 = ti.max(uniform01(seed, a, b, c, 101), 1e-7)
    u2 = uniform01(seed, a, b, c, 202)
    return ti.sqrt(-2.0 * ti.log(u1)) * ti.cos(2.0 * math.pi * u2)


class PSOResult(NamedTuple):
    x: np.ndarray  # (D,) best position
    score: float
    history: np.ndarray  # (G,) best score after each generation


#: Scores above every real one: a fresh personal best loses to any score but NaN.
_WORST = 3.0e38


# ---------------------------------------------------------------------- the steps as ti.funcs
@ti.func
def clear_bests(sw: ti.template()):
    for p in range(sw.pbest_score.shape[0]):
        sw.pbest_score[p] = _WORST
    sw.best[0] = _WORST


@ti.func
def tell_loops(sw: ti.template(), scores: ti.template(), g, scored):
    """Personal bests of the first ``scored`` particles from ``scores`` (P,) (the others were not
    evaluated this time), then the global best over all and history[g]."""
    P, D = sw.x.shape[0], sw.x.shape[1]
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for p in range(scored):
        s = scores[p]
        if s < sw.pbest_score[p]:  # NaN never wins
            sw.pbest_score[p] = s
            for d in range(D):
                sw.pbest[p, d] = sw.x[p, d]
    # Global best: a short serial scan (P is tens to hundreds), deterministic tie-break.
    ti.loop_config(serialize=True)
    for _ in range(1):
        best, arg = sw.best[0], -1
        for p in range(P):
            if sw.pbest_score[p] < best:
                best, arg = sw.pbest_score[p], p
        if arg >= 0:
            sw.best[0] = best
            for d in range(D):
                sw.box[0, d] = sw.pbest[arg, d]
        sw.best[1 + g] = sw.best[0]


@ti.func
def step_loop(sw: ti.template(), seed, g, K, c1, c2, active=1):
    """Eq. 6-7 with the paper's bounds rule (a move that leaves the box is not made); nothing
    when ``active`` is 0 (a runtime flag: a kernel's last generation needs no second compile)."""
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for p, d in ti.ndrange(sw.x.shape[0] * active, sw.x.shape[1]):
        r1 = uniform01(seed, g + 1, p, d, 1)
        r2 = uniform01(seed, g + 1, p, d, 2)
        x = sw.x[p, d]
        v = K * (sw.v[p, d] + c1 * r1 * (sw.pbest[p, d] - x) + c2 * r2 * (sw.box[0, d] - x))
        nx = x + v
        if nx < sw.box[1, d] or nx > sw.box[2, d]:
            v = 0.0  # the paper's only velocity constraint: no move in this dimension
            nx = x
        sw.v[p, d] = v
        sw.x[p, d] = nx


# ---------------------------------------------------------------------- stage kernels
@ti.kernel
def reset_around_kernel(x: F32_2D, v: F32_2D, pbest: F32_2D, pbest_score: F32_1D, box: F32_2D, best: F32_1D,
                        seed: ti.u32, split: ti.i32, exact: ti.i32, rows: F32_2D):
    """rows (4, D): centre, spread centre, sigma, sigma_alt (one upload per run)."""
    sw = ti.static(SwarmBuffers(x, v, pbest, pbest_score, box, best))
    ti.loop_config(serialize=ti.static(light_loops_serial()))
    for p, d in ti.ndrange(x.shape[0], x.shape[1]):
        val = rows[0, d]
        if p == 1 and exact == 1:
            val = rows[1, d]
        elif p > 0:
            sig = rows[2, d] if p < split else rows[3, d]
            val = rows[1, d] + sig * normal01(seed, 0, p, d)
        x[p, d] = ti.min(ti.max(val, box[1, d]), box[2, d])
        v[p, d] = 0.0
    ti.loop_config(serialize=True)
    for _ in range(1):
        clear_bests(sw)


@ti.kernel
def reset_uniform_kernel(x: F32_2D, v: F32_2D, pbest: F32_2D, pbest_score: F32_1D, box: F32_2D, best: F32_1D,
                         seed: ti.u32):
    sw = ti.static(SwarmBuffers(x, v, pbest, pbest_score, box, best))
    for p, d in ti.ndrange(x.shape[0], x.shape[1]):
        u = uniform01(seed, 0, p, d, 7)
        x[p, d] = box[1, d] + u * (box[2, d] - box[1, d])
        v[p, d] = 0.0
    ti.loop_config(serialize=True)
    for _ in range(1):
        clear_bests(sw)


@ti.kernel
def tell_kernel(x: F32_2D, v: F32_2D, pbest: F32_2D, pbest_score: F32_1D, box: F32_2D, best: F32_1D,
                scores: F32_1D, g: ti.i32):
    tell_loops(ti.static(SwarmBuffers(x, v, pbest, pbest_score, box, best)), scores, g, x.shape[0])


@ti.kernel
def step_kernel(x: F32_2D, v: F32_2D, pbest: F32_2D, pbest_score: F32_1D, box: F32_2D, best: F32_1D,
                g: ti.i32, seed: ti.u32, K: ti.f32, c1: ti.f32, c2: ti.f32):
    step_loop(ti.static(SwarmBuffers(x, v, pbest, pbest_score, box, best)), seed, g, K, c1, c2)


@ti.kernel
def _set_rows(x: F32_2D, v: F32_2D, box: F32_2D, rows: I32_1D, values: F32_2D):
    for r, d in ti.ndrange(rows.shape[0], x.shape[1]):
        p = rows[r]
        x[p, d] = ti.min(ti.max(values[r, d], box[1, d]), box[2, d])
        v[p, d] = 0.0


@ti.kernel
def _read_result(box: F32_2D, best: F32_1D, out: F32_1D):
    ti.loop_config(serialize=True)
    for d in range(box.shape[1]):
        out[d] = box[0, d]
    ti.loop_config(serialize=True)
    for g in range(best.shape[0]):
        out[box.shape[1] + g] = best[g]


class Swarm:
    """P particles in D dimensions with box bounds, all state in :class:`SwarmBuffers` on the
    device (host-side set-up only; the kernels are module-level and take the buffers).

    Args:
        positions: optional existing (P, D) f32 ndarray to use as ``x`` (e.g. the renderer's pose
            batch), so the objective reads the particles with no copy.
        max_generations: G, the length of the history buffer.
    """

    def __init__(self, num_particles: int, dim: int, lower, upper, settings: PSOSettings = PSOSettings(),
                 max_generations: int = 1024, positions=None):
        P, D = int(num_particles), int(dim)
        if P < 1 or D < 1:
            raise ValueError(f"need at least one particle and one dimension, got P={P}, D={D}")
        self.P, self.D, self.settings = P, D, settings
        self.K = settings.K
        if positions is not None and tuple(positions.shape) != (P, D):
            raise ValueError(f"positions array must be ({P}, {D}), got {tuple(positions.shape)}")
        self.buffers = SwarmBuffers.allocate(P, D, max(int(max_generations), 1), positions)
        self.set_bounds(lower, upper)
        self.seed = 0
        self.generation = 0

    # The buffers by name (for tests and callers that read the state back).
    x = property(lambda self: self.buffers.x)
    v = property(lambda self: self.buffers.v)
    pbest = property(lambda self: self.buffers.pbest)
    pbest_score = property(lambda self: self.buffers.pbest_score)

    @property
    def max_generations(self) -> int:
        return self.buffers.best.shape[0] - 1

    # ------------------------------------------------------------------ host API
    def set_bounds(self, lower, upper) -> None:
        """Replace the box bounds (e.g. a search window for one run); the global best is kept."""
        lo, hi = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
        if lo.shape != (self.D,) or hi.shape != (self.D,) or not np.all(lo <= hi) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"lower/upper must be finite ({self.D},) arrays with lower <= upper")
        box = self.buffers.box.to_numpy()
        box[1], box[2] = lo, hi
        self.buffers.box.from_numpy(box.astype(np.float32))

    def reset_around(self, centre, sigma, seed: int, spread_centre=None, sigma_alt=None, split: int | None = None) -> None:
        """Particle 0 = ``centre``; particle 1 = ``spread_centre`` when one is given, and the others
        spread_centre (default: centre) + N(0, sigma^2) per dimension, with ``sigma_alt`` instead for particles
        ``split`` and up; all clipped to the bounds."""
        c, s = np.asarray(centre, np.float32), np.asarray(sigma, np.float32)
        sc = c if spread_centre is None else np.asarray(spread_centre, np.float32)
        if (c.shape != (self.D,) or s.shape != (self.D,) or sc.shape != (self.D,)
                or not (np.isfinite(c).all() and np.isfinite(s).all() and np.isfinite(sc).all())):
            raise ValueError(f"centre, spread_centre and sigma must be finite ({self.D},) arrays")
        alt = s if sigma_alt is None else np.asarray(sigma_alt, np.float32)
        if alt.shape != (self.D,) or not np.isfinite(alt).all():
            raise ValueError(f"sigma_alt must be a finite ({self.D},) array")
        self.seed, self.generation = int(seed) & 0xFFFFFFFF, 0
        reset_around_kernel(*self.buffers, self.seed, self.P if split is None else int(split),
                            int(spread_centre is not None), np.stack([c, sc, s, alt]).astype(np.float32))

    def set_particles(self, rows, values) -> None:
        """Overwrite the positions of particles ``rows`` (k,) with ``values`` (k, D) (clipped to
        the bounds, velocity zero); call after a reset, before the first evaluation."""
        rows = np.asarray(rows, np.int32).reshape(-1)
        values = np.asarray(values, np.float32).reshape(len(rows), -1)
        if values.shape[1] != self.D or not np.isfinite(values).all() or (rows.size and (rows.min() < 0 or rows.max() >= self.P)):
            raise ValueError(f"set_particles: rows must index the {self.P} particles and values be finite (k, {self.D})")
        if rows.size:
            _set_rows(self.buffers.x, self.buffers.v, self.buffers.box, rows, values)

    def reset_uniform(self, seed: int) -> None:
        """Particles uniform in the bounds, velocities zero."""
        self.seed, self.generation = int(seed) & 0xFFFFFFFF, 0
        reset_uniform_kernel(*self.buffers, self.seed)

    def check_generation(self) -> None:
        if self.generation >= self.max_generations:
            raise RuntimeError(f"more generations than max_generations={self.max_generations}")

    def tell(self, scores) -> None:
        """Take the scores (a (P,) f32 ndarray on the device) of the current positions."""
        self.check_generation()
        tell_kernel(*self.buffers, scores, self.generation)

    def step(self) -> None:
        """One velocity and position update (Eq. 6-7)."""
        step_kernel(*self.buffers, *self.step_args())
        self.generation += 1

    def step_args(self) -> tuple:
        """generation, seed, K, c1, c2: the scalars of the step at the current generation."""
        return self.generation, self.seed, self.K, self.settings.c1, self.settings.c2

    def result(self) -> PSOResult:
        """Read the global best back (the only device -> host transfer of a run; one launch)."""
        n = self.generation + 1
        out = np.empty(self.D + self.buffers.best.shape[0], np.float32)
        _read_result(self.buffers.box, self.buffers.best, out)
        return PSOResult(out[:self.D].astype(np.float64), float(out[self.D]),
                         out[self.D + 1:self.D + 1 + n].astype(np.float64))


def minimize(objective: Callable, lower, upper, particles: int = 32, generations: int = 50, seed: int = 0,
             settings: PSOSettings = PSOSettings(), on_device: bool = False) -> PSOResult:
    """Minimize a batch objective with canonical PSO.

    ``objective`` is either a numpy function ``f(x: (P, D)) -> (P,)`` (``on_device=False``; the
    swarm crosses to the host each generation) or, with ``on_device=True``, a function
    ``f(x, scores)`` that fills the (P,) f32 ndarray from the (P, D) f32 ndarray in Taichi.
    """
    lo = np.asarray(lower, np.float64)
    swarm = Swarm(particles, lo.size, lo, upper, settings, max_generations=generations)
    scores = ti.ndarray(ti.f32, (particles,))
    swarm.reset_uniform(seed)
    for g in range(int(generations)):
        if on_device:
            objective(swarm.x, scores)
        else:
            s = np.asarray(objective(swarm.x.to_numpy().astype(np.float64)), np.float32)
            if s.shape != (particles,):
                raise ValueError(f"objective must return shape ({particles},), got {s.shape}")
            scores.from_numpy(s)
        swarm.tell(scores)
        if g < generations - 1:
            swarm.step()
    return swarm.result()
