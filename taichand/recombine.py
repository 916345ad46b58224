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
import taichi as ti

from .objective import ABDUCTION_INDEX, NUM_PARTS, NUM_SUMS, Objective, kc_penalty, view_distance
from .pose import FINGERS, NUM_PARAMS, finger_slice
from .pso import Swarm

#: Pose-parameter range of each part: part 0 (palm) carries the global pose, parts 1..5 the fingers.
PART_PARAMS = ((0, 7),) + tuple((finger_slice(f).start, finger_slice(f).stop) for f in FINGERS)
#: The part whose angles hold each kc abduction (index, middle, ring, little).
ABDUCTION_PART = (2, 3, 4, 5)


@ti.data_oriented
class FingerRecombination:
    """Greedy per-finger recombination for one swarm / objective pair.

    Fields after :meth:`propose`: ``proposal`` (D,), ``choice`` (6,) the particle each part was
    taken from (part 0 = the base particle), ``predicted`` () the approximate E of the proposal,
    ``changed`` () 1 when some finger comes from another particle than the base.
    """

    def __init__(self, objective: Objective, swarm: Swarm):
        if not objective.settings.part_sums:
            raise ValueError("finger recombination needs ObjectiveSettings(part_sums=True)")
        if swarm.D != NUM_PARAMS or swarm.P != objective.renderer.P:
            raise ValueError("swarm and objective must share the pose batch")
        self.obj, self.swarm = objective, swarm
        # Kernels read these directly (fields, and Python numbers as compile-time constants).
        self.part_sums, self.E = objective.part_sums, objective.E
        self.obs_skin_sum, self.view_weight = objective.obs_skin_sum, objective.view_weight
        self.x, self.v, self.lower, self.upper = swarm.x, swarm.v, swarm.lower, swarm.upper
        self.pbest_score, self.gbest_score = swarm.pbest_score, swarm.gbest_score
        st = objective.settings
        self.eps, self.lam, self.lam_k, self.clamp = float(st.eps), float(st.lam), float(st.lam_k), float(st.dist_clamp)
        self.P, self.V, self.D = swarm.P, objective.renderer.V, swarm.D
        self.proposal = ti.field(ti.f32, shape=NUM_PARAMS)
        self.choice = ti.field(ti.i32, shape=NUM_PARTS)
        self.predicted = ti.field(ti.f32, shape=())
        self.changed = ti.field(ti.i32, shape=())

    @ti.func
    def _approx_E(self, total, abd, cur, swap_part, q):
        """Approximate E of the combined sums ``total`` (V, 4) and abductions ``abd`` (4,) with
        part ``swap_part``'s sums and angles taken from particle ``q`` instead of ``cur``."""
        ps = ti.static(self.part_sums)
        e = 0.0
        for v in ti.static(range(self.V)):
            t0 = total[v, 0] - ps[cur, v, swap_part, 0] + ps[q, v, swap_part, 0]
            t1 = total[v, 1] - ps[cur, v, swap_part, 1] + ps[q, v, swap_part, 1]
            t2 = total[v, 2] - ps[cur, v, swap_part, 2] + ps[q, v, swap_part, 2]
            t3 = total[v, 3] - ps[cur, v, swap_part, 3] + ps[q, v, swap_part, 3]
            e += self.view_weight[v] * view_distance(self.obs_skin_sum[v], t0, self.obs_skin_sum[v] + t1, t2, t3,
                                                     self.eps, self.lam, self.clamp)
        a_q = abd
        for a in ti.static(range(4)):
            if swap_part == ABDUCTION_PART[a]:
                a_q[a] = self.x[q, ABDUCTION_INDEX[a]]
        return e + self.lam_k * kc_penalty(a_q)

    @ti.kernel
    def _propose(self):
        self.propose_loop()

    @ti.func
    def propose_loop(self):
        # Running sums, choices and abductions are locals: Taichi 1.7's loop-invariant caching of
        # global loads at constant indices missed the stores of this loop (measured: a stale kc).
        ps = ti.static(self.part_sums)
        ti.loop_config(serialize=True)
        for _ in range(1):
            b, best = 0, self.E[0]
            for p in range(self.P):
                if self.E[p] < best:
                    b, best = p, self.E[p]
            total = ti.Matrix.zero(ti.f32, self.V, NUM_SUMS)
            for v in ti.static(range(self.V)):
                for k in ti.static(range(NUM_SUMS)):
                    for g in range(NUM_PARTS):
                        total[v, k] += ps[b, v, g, k]
            abd = ti.Vector([self.x[b, ABDUCTION_INDEX[a]] for a in ti.static(range(4))], ti.f32)
            choice = ti.Vector([b] * NUM_PARTS, ti.i32)
            value = self._approx_E(total, abd, b, 0, b)
            changed = 0
            for g in ti.static(range(1, NUM_PARTS)):
                arg = b
                for q in range(self.P):
                    e = self._approx_E(total, abd, b, g, q)
                    if e < value:
                        value, arg = e, q
                if arg != b:
                    for v in ti.static(range(self.V)):
                        for k in ti.static(range(NUM_SUMS)):
                            total[v, k] += ps[arg, v, g, k] - ps[b, v, g, k]
                    for a in ti.static(range(4)):
                        if ti.static(ABDUCTION_PART[a] == g):
                            abd[a] = self.x[arg, ABDUCTION_INDEX[a]]
                    choice[g] = arg
                    changed = 1
            for d in range(self.D):
                self.proposal[d] = self.x[b, d]
            for g in ti.static(range(1, NUM_PARTS)):
                for d in ti.static(range(PART_PARAMS[g][0], PART_PARAMS[g][1])):
                    self.proposal[d] = self.x[choice[g], d]
            for g in ti.static(range(NUM_PARTS)):
                self.choice[g] = choice[g]
            self.changed[None] = changed
            self.predicted[None] = value

    @ti.kernel
    def _inject(self):
        self.inject_loop()

    @ti.func
    def inject_loop(self):
        ti.loop_config(serialize=True)
        for _ in range(1):
            if self.changed[None] == 1:
                # The worst personal best gives its place; never the global best's owner.
                worst, arg = -1.0, -1
                for p in range(self.P):
                    s = self.pbest_score[p]
                    if s > worst and s > self.gbest_score[None]:
                        worst, arg = s, p
                if arg >= 0:
                    for d in range(self.D):
                        self.x[arg, d] = ti.min(ti.max(self.proposal[d], self.lower[d]), self.upper[d])
                        self.v[arg, d] = 0.0

    # The problem protocol of Swarm.run_generation: the objective, then recombination around the step.
    @ti.func
    def evaluate_loops(self):
        self.obj.evaluate_loops()

    @ti.func
    def before_step(self):
        self.propose_loop()

    @ti.func
    def after_step(self):
        self.inject_loop()

    def propose(self) -> None:
        """Build the proposal from the scores and part sums of the current positions."""
        self._propose()

    def inject(self) -> None:
        """Put the proposal (if it differs from the base particle) in the worst particle's place."""
        self._inject()
