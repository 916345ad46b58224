"""Finger recombination: a proposal built per generation from the best finger of any particle.

E sums over pixels, and with the sums split by hand part (palm, each finger: the part of the
primitive seen at the pixel, ``ObjectiveSettings(part_sums=True)``) a particle's score is, up to
occlusions between parts, the score of its palm's sums plus each finger's. So the swarm of one
generation holds more information than its P scores: a finger that fits well in a particle whose
other fingers do not is otherwise lost to the PSO.

Per generation, after the swarm has been told the scores (:meth:`FingerRecombination.propose`):
start from the generation's best particle b; for each finger in turn, take the finger angles of
the particle q whose finger sums, swapped into the running sums, give the lowest approximate E
(Eq. 3-4 per view on the combined sums, kc on the combined abductions). After the PSO step
(:meth:`inject`) the proposal replaces the particle with the worst personal best, velocity zero,
and is scored exactly with the next generation. The budget (particles x generations) does not
change: the proposal takes one particle's evaluation. All on the device, one serial thread
(P x 5 x V candidate sums).
"""
import numpy as np
import taichi as ti

from .buffers import (C_CHANGED, C_ENABLED, F32_1D, F32_2D, F32_3D, F32_4D, I32_1D, NUM_PARTS, NUM_SUMS,
                      O_LAM_K, ObservationBuffers, RecombinationBuffers, S_OBS, S_OBS_DEPTH, S_XOR, ScoreBuffers,
                      SwarmBuffers, V_WEIGHT)
from .objective import ABDUCTION_INDEX, Objective, kc_penalty, view_score
from .pose import FINGERS, NUM_PARAMS, finger_slice
from .pso import Swarm

#: Pose-parameter range of each part: part 0 (palm) carries the global pose, parts 1..5 the fingers.
PART_PARAMS = ((0, 7),) + tuple((finger_slice(f).start, finger_slice(f).stop) for f in FINGERS)
#: The part whose angles hold each kc abduction (index, middle, ring, little).
ABDUCTION_PART = (2, 3, 4, 5)


@ti.func
def _approx_E(sw: ti.template(), scores: ti.template(), obs: ti.template(), rec: ti.template(), params: ti.template(),
              abd, cur, swap_part, q):
    """Approximate E of the running sums ``rec.total`` (V, NUM_SUMS) and abductions ``abd`` (4,)
    with part ``swap_part``'s sums and angles taken from particle ``q`` instead of ``cur``."""
    ps = ti.static(scores.part_sums)
    e = 0.0
    for v in range(rec.total.shape[0]):
        t = ti.Vector([rec.total[v, m] - ps[cur, v, swap_part, m] + ps[q, v, swap_part, m]
                       for m in ti.static(range(NUM_SUMS))], ti.f32)
        # Part sums hold sum over r_s of (1 - 2 o_s) and no observed sums: those are the base
        # particle's, whose palm (and so wrist plane) the proposal keeps.
        t[S_XOR] += scores.sums[cur, v, S_OBS]
        t[S_OBS] = scores.sums[cur, v, S_OBS]
        t[S_OBS_DEPTH] = scores.sums[cur, v, S_OBS_DEPTH]
        e += obs.view_stats[v, V_WEIGHT] * view_score(obs, params, v, t)
    a_q = abd
    for a in ti.static(range(4)):
        if swap_part == ABDUCTION_PART[a]:
            a_q[a] = sw.x[q, ABDUCTION_INDEX[a]]
    return e + params[O_LAM_K] * kc_penalty(a_q)


@ti.func
def propose_loop(sw: ti.template(), scores: ti.template(), obs: ti.template(), rec: ti.template(), params: ti.template(),
                 active=1):
    """The proposal from the scores and part sums of the current positions (one serial task;
    skipped unless ``rec.choice[C_ENABLED]`` and ``active``)."""
    ps = ti.static(scores.part_sums)
    P, V = sw.x.shape[0], rec.total.shape[0]
    ti.loop_config(serialize=True)
    for _ in range(1):
        if rec.choice[C_ENABLED] == 1 and active == 1:
            b, best = 0, scores.E[0]
            for p in range(P):
                if scores.E[p] < best:
                    b, best = p, scores.E[p]
            for v, k in ti.ndrange(V, NUM_SUMS):
                t = 0.0
                for g in range(NUM_PARTS):
                    t += ps[b, v, g, k]
                rec.total[v, k] = t
            # Choices and abductions are locals: Taichi 1.7's loop-invariant caching of global loads
            # at constant indices missed the stores of this loop (measured: a stale kc).
            abd = ti.Vector([sw.x[b, ABDUCTION_INDEX[a]] for a in ti.static(range(4))], ti.f32)
            choice = ti.Vector([b] * NUM_PARTS, ti.i32)
            value = _approx_E(sw, scores, obs, rec, params, abd, b, 0, b)
            changed = 0
            # A runtime loop over the fingers (static indices inside): one copy of the search to
            # compile, not five.
            for g in range(1, NUM_PARTS):
                arg = b
                for q in range(P):
                    e = _approx_E(sw, scores, obs, rec, params, abd, b, g, q)
                    if e < value:
                        value, arg = e, q
                if arg != b:
                    for v, k in ti.ndrange(V, NUM_SUMS):
                        rec.total[v, k] += ps[arg, v, g, k] - ps[b, v, g, k]
                    for a in ti.static(range(4)):
                        if ABDUCTION_PART[a] == g:
                            abd[a] = sw.x[arg, ABDUCTION_INDEX[a]]
                    for gg in ti.static(range(1, NUM_PARTS)):
                        if gg == g:
                            choice[gg] = arg
                    changed = 1
            for d in range(sw.x.shape[1]):
                rec.proposal[d] = sw.x[b, d]
            for g in ti.static(range(1, NUM_PARTS)):
                for d in range(PART_PARAMS[g][0], PART_PARAMS[g][1]):
                    rec.proposal[d] = sw.x[choice[g], d]
            for g in ti.static(range(NUM_PARTS)):
                rec.choice[g] = choice[g]
            rec.choice[C_CHANGED] = changed
            rec.predicted[0] = value


@ti.func
def inject_loop(sw: ti.template(), rec: ti.template(), active=1):
    """The proposal (when it differs from its base particle) replaces the worst personal best,
    never the global best's owner; velocity zero."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        if rec.choice[C_ENABLED] == 1 and rec.choice[C_CHANGED] == 1 and active == 1:
            worst, arg = -1.0, -1
            for p in range(sw.x.shape[0]):
                s = sw.pbest_score[p]
                if s > worst and s > sw.best[0]:
                    worst, arg = s, p
            if arg >= 0:
                for d in range(sw.x.shape[1]):
                    sw.x[arg, d] = ti.min(ti.max(rec.proposal[d], sw.box[1, d]), sw.box[2, d])
                    sw.v[arg, d] = 0.0


@ti.kernel
def propose_kernel(x: F32_2D, v: F32_2D, pbest: F32_2D, pbest_score: F32_1D, box: F32_2D, best: F32_1D,
                   sums: F32_3D, part_sums: F32_4D,
                   E: F32_1D, view_stats: F32_2D, params: F32_1D, proposal: F32_1D,
                   choice: I32_1D, predicted: F32_1D, total: F32_2D):
    propose_loop(ti.static(SwarmBuffers(x, v, pbest, pbest_score, box, best)), ti.static(ScoreBuffers(sums, part_sums, E)),
                 ti.static(ObservationBuffers(None, None, None, view_stats, None, None)),
                 ti.static(RecombinationBuffers(proposal, choice, predicted, total)), params)


@ti.kernel
def inject_kernel(x: F32_2D, v: F32_2D, pbest: F32_2D, pbest_score: F32_1D, box: F32_2D, best: F32_1D,
                  proposal: F32_1D, choice: I32_1D, predicted: F32_1D, total: F32_2D):
    inject_loop(ti.static(SwarmBuffers(x, v, pbest, pbest_score, box, best)),
                ti.static(RecombinationBuffers(proposal, choice, predicted, total)))


class FingerRecombination:
    """Greedy per-finger recombination for one swarm / objective pair (they must share the pose
    batch). Owns the :class:`RecombinationBuffers`.

    After :meth:`propose`: ``proposal`` (D,), ``choice`` the particle each part was taken from
    (part 0 = the base particle), ``predicted`` the approximate E of the proposal, ``changed``
    whether some finger comes from another particle than the base (read back with the properties).
    """

    def __init__(self, objective: Objective, swarm: Swarm):
        if not objective.settings.part_sums:
            raise ValueError("finger recombination needs ObjectiveSettings(part_sums=True)")
        if swarm.D != NUM_PARAMS or swarm.P != objective.renderer.P or swarm.x is not objective.renderer.kin.poses:
            raise ValueError("swarm and objective must share the pose batch")
        self.obj, self.swarm = objective, swarm
        self.buffers = RecombinationBuffers.allocate(objective.renderer.V)
        c = np.zeros(8, np.int32)
        c[C_ENABLED] = 1  # the kernels skip recombination where this flag is 0 (HandSearch without it)
        self.buffers.choice.from_numpy(c)

    @property
    def proposal(self) -> np.ndarray:
        return self.buffers.proposal.to_numpy()

    @property
    def choice(self) -> np.ndarray:
        return self.buffers.choice.to_numpy()[:NUM_PARTS]

    @property
    def changed(self) -> int:
        return int(self.buffers.choice.to_numpy()[C_CHANGED])

    @property
    def predicted(self) -> float:
        return float(self.buffers.predicted.to_numpy()[0])

    def propose(self) -> None:
        """Build the proposal from the scores and part sums of the current positions."""
        propose_kernel(*self.swarm.buffers, *self.obj.result, self.obj.obs.view_stats, self.obj.params, *self.buffers)

    def inject(self) -> None:
        """Put the proposal (if it differs from the base particle) in the worst particle's place."""
        inject_kernel(*self.swarm.buffers, *self.buffers)
