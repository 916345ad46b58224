"""Canonical PSO with constriction (paper Sec. 2.4, Eq. 6-7), in place on Taichi fields.

The maths in small steps (kernels) so the caller owns the loop:

    swarm.reset_around(centre, sigma, seed)       # or reset_uniform(seed)
    for g in range(generations):
        evaluate(swarm.x) -> scores field          # e.g. Objective.evaluate()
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

from .backend import serial_small_loop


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


@ti.data_oriented
class Swarm:
    """P particles in D dimensions with box bounds, all state in Taichi fields.

    Args:
        positions: optional existing (P, D) f32 field to use as ``x`` (e.g. the renderer's pose
            batch), so the objective reads the particles with no copy.
    """

    def __init__(self, num_particles: int, dim: int, lower, upper, settings: PSOSettings = PSOSettings(),
                 max_generations: int = 1024, positions=None):
        P, D = int(num_particles), int(dim)
        if P < 1 or D < 1:
            raise ValueError(f"need at least one particle and one dimension, got P={P}, D={D}")
        self.P, self.D, self.settings = P, D, settings
        self.K = settings.K
        if positions is not None:
            if tuple(positions.shape) != (P, D):
                raise ValueError(f"positions field must be ({P}, {D}), got {positions.shape}")
            self.x = positions
        else:
            self.x = ti.field(ti.f32, shape=(P, D))
        self.v = ti.field(ti.f32, shape=(P, D))
        self.pbest = ti.field(ti.f32, shape=(P, D))
        self.pbest_score = ti.field(ti.f32, shape=P)
        self.gbest = ti.field(ti.f32, shape=D)
        self.gbest_score = ti.field(ti.f32, shape=())
        self.lower = ti.field(ti.f32, shape=D)
        self.upper = ti.field(ti.f32, shape=D)
        self.history = ti.field(ti.f32, shape=max(int(max_generations), 1))
        self.set_bounds(lower, upper)
        self._serial = serial_small_loop(P * D)
        self.seed = 0
        self.generation = 0

    # ------------------------------------------------------------------ kernels
    @ti.kernel
    def _reset_around(self, seed: ti.u32, split: ti.i32, exact: ti.i32, rows: ti.types.ndarray()):
        # rows (4, D): centre, spread centre, sigma, sigma_alt (one upload per run).
        ti.loop_config(serialize=self._serial)
        for p, d in ti.ndrange(self.P, self.D):
            val = rows[0, d]
            if p == 1 and exact == 1:
                val = rows[1, d]
            elif p > 0:
                sig = rows[2, d] if p < split else rows[3, d]
                val = rows[1, d] + sig * normal01(seed, 0, p, d)
            self.x[p, d] = ti.min(ti.max(val, self.lower[d]), self.upper[d])
            self.v[p, d] = 0.0
        for p in self.pbest_score:
            self.pbest_score[p] = 3.0e38
        self.gbest_score[None] = 3.0e38

    @ti.kernel
    def _reset_uniform(self, seed: ti.u32):
        for p, d in self.x:
            u = uniform01(seed, 0, p, d, 7)
            self.x[p, d] = self.lower[d] + u * (self.upper[d] - self.lower[d])
            self.v[p, d] = 0.0
        for p in self.pbest_score:
            self.pbest_score[p] = 3.0e38
        self.gbest_score[None] = 3.0e38

    @ti.kernel
    def _tell(self, scores: ti.template(), g: ti.i32):
        self.tell_loops(scores, g)

    @ti.func
    def tell_loops(self, scores: ti.template(), g):
        ti.loop_config(serialize=self._serial)
        for p in range(self.P):
            s = scores[p]
            if s < self.pbest_score[p]:  # NaN never wins
                self.pbest_score[p] = s
                for d in range(self.D):
                    self.pbest[p, d] = self.x[p, d]
        # Global best: a short serial scan (P is tens to hundreds), deterministic tie-break.
        ti.loop_config(serialize=True)
        for _ in range(1):
            best, arg = self.gbest_score[None], -1
            for p in range(self.P):
                if self.pbest_score[p] < best:
                    best, arg = self.pbest_score[p], p
            if arg >= 0:
                self.gbest_score[None] = best
                for d in range(self.D):
                    self.gbest[d] = self.pbest[arg, d]
            self.history[g] = self.gbest_score[None]

    @ti.kernel
    def _step(self, seed: ti.u32, g: ti.i32, K: ti.f32, c1: ti.f32, c2: ti.f32):
        self.step_loop(seed, g, K, c1, c2)

    @ti.kernel
    def _generation(self, problem: ti.template(), g: ti.i32, seed: ti.u32, K: ti.f32, c1: ti.f32, c2: ti.f32,
                    step: ti.template()):
        problem.evaluate_loops()
        self.tell_loops(problem.E, g)
        if ti.static(step):
            problem.before_step()
            self.step_loop(seed, g, K, c1, c2)
            problem.after_step()

    @ti.func
    def step_loop(self, seed, g, K, c1, c2):
        ti.loop_config(serialize=self._serial)
        for p, d in ti.ndrange(self.P, self.D):
            r1 = uniform01(seed, g + 1, p, d, 1)
            r2 = uniform01(seed, g + 1, p, d, 2)
            x = self.x[p, d]
            v = K * (self.v[p, d] + c1 * r1 * (self.pbest[p, d] - x) + c2 * r2 * (self.gbest[d] - x))
            nx = x + v
            if nx < self.lower[d] or nx > self.upper[d]:
                v = 0.0  # the paper's only velocity constraint: no move in this dimension
                nx = x
            self.v[p, d] = v
            self.x[p, d] = nx

    # ------------------------------------------------------------------ host API
    def set_bounds(self, lower, upper) -> None:
        """Replace the box bounds (e.g. a search window for one run)."""
        lo, hi = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
        if lo.shape != (self.D,) or hi.shape != (self.D,) or not np.all(lo <= hi) or not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            raise ValueError(f"lower/upper must be finite ({self.D},) arrays with lower <= upper")
        self.lower.from_numpy(lo.astype(np.float32))
        self.upper.from_numpy(hi.astype(np.float32))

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
        self._reset_around(self.seed, self.P if split is None else int(split), int(spread_centre is not None),
                           np.stack([c, sc, s, alt]).astype(np.float32))

    @ti.kernel
    def _set_rows(self, rows: ti.types.ndarray(), values: ti.types.ndarray()):
        for r, d in ti.ndrange(rows.shape[0], self.D):
            p = rows[r]
            self.x[p, d] = ti.min(ti.max(values[r, d], self.lower[d]), self.upper[d])
            self.v[p, d] = 0.0

    def set_particles(self, rows, values) -> None:
        """Overwrite the positions of particles ``rows`` (k,) with ``values`` (k, D) (clipped to
        the bounds, velocity zero); call after a reset, before the first evaluation."""
        rows = np.asarray(rows, np.int32).reshape(-1)
        values = np.asarray(values, np.float32).reshape(len(rows), -1)
        if values.shape[1] != self.D or not np.isfinite(values).all() or (rows.size and (rows.min() < 0 or rows.max() >= self.P)):
            raise ValueError(f"set_particles: rows must index the {self.P} particles and values be finite (k, {self.D})")
        if rows.size:
            self._set_rows(rows, values)

    def reset_uniform(self, seed: int) -> None:
        """Particles uniform in the bounds, velocities zero."""
        self.seed, self.generation = int(seed) & 0xFFFFFFFF, 0
        self._reset_uniform(self.seed)

    def _check_generation(self) -> None:
        if self.generation >= self.history.shape[0]:
            raise RuntimeError(f"more generations than max_generations={self.history.shape[0]}")

    def tell(self, scores) -> None:
        """Take the scores (a (P,) f32 field) of the current positions."""
        self._check_generation()
        self._tell(scores, self.generation)

    def step(self) -> None:
        """One velocity and position update (Eq. 6-7)."""
        self._step(self.seed, self.generation, self.K, self.settings.c1, self.settings.c2)
        self.generation += 1

    def run_generation(self, problem, step: bool = True) -> None:
        """One generation in one kernel launch: evaluate, :meth:`tell` and (``step``) :meth:`step`.

        ``problem`` is a ``ti.data_oriented`` object with ti.funcs ``evaluate_loops()`` (writes the
        scores of ``x`` into its (P,) f32 field ``E``), ``before_step()`` and ``after_step()``
        (run around the update, e.g. finger recombination; they may be empty). The same arithmetic
        as the separate calls; on CPUs a launch costs tens of microseconds of Python, which is a
        large part of a small swarm's generation."""
        self._check_generation()
        self._generation(problem, self.generation, self.seed, self.K, self.settings.c1, self.settings.c2, bool(step))
        if step:
            self.generation += 1

    @ti.kernel
    def _read_result(self, out: ti.types.ndarray()):
        ti.loop_config(serialize=True)
        for d in range(self.D):
            out[d] = self.gbest[d]
        out[self.D] = self.gbest_score[None]
        ti.loop_config(serialize=True)
        for g in range(self.history.shape[0]):
            out[self.D + 1 + g] = self.history[g]

    def result(self) -> PSOResult:
        """Read the global best back (the only device -> host transfer of a run; one launch)."""
        n = self.generation + 1
        out = np.empty(self.D + 1 + self.history.shape[0], np.float32)
        self._read_result(out)
        return PSOResult(out[:self.D].astype(np.float64), float(out[self.D]),
                         out[self.D + 1:self.D + 1 + n].astype(np.float64))


def minimize(objective: Callable, lower, upper, particles: int = 32, generations: int = 50, seed: int = 0,
             settings: PSOSettings = PSOSettings(), on_device: bool = False) -> PSOResult:
    """Minimize a batch objective with canonical PSO.

    ``objective`` is either a numpy function ``f(x: (P, D)) -> (P,)`` (``on_device=False``; the
    swarm crosses to the host each generation) or, with ``on_device=True``, a function
    ``f(x_field, scores_field)`` that fills the (P,) f32 field from the (P, D) field in Taichi.
    """
    lo = np.asarray(lower, np.float64)
    swarm = Swarm(particles, lo.size, lo, upper, settings, max_generations=generations)
    scores = ti.field(ti.f32, shape=particles)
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
