"""One PSO generation of the hand objective in one kernel launch.

The stages meet here and only here: the objective's evaluation (FK, set-up, cast, reduce, E:
:func:`taichand.objective.evaluation_loops`), the swarm's tell, finger recombination's proposal,
the Eq. 6-7 step and the proposal's injection, as top-level loops of one kernel over the buffers
of :mod:`taichand.buffers`. On CPUs a launch costs tens of microseconds of Python, which is a
large part of a small swarm's generation; nothing returns to the host between generations.
"""
import taichi as ti

from .buffers import (F32_1D, F32_2D, F32_3D, F32_4D, I32_1D, I32_2D, I32_4D, I32_5D, IVEC4_3D, MAT4_1D,
                      MAT4_2D, MAT4_3D, ModelBuffers, ObservationBuffers, PoseBuffers, RasterBuffers,
                      RecombinationBuffers, ScoreBuffers, SwarmBuffers, VEC3_1D, VEC8_3D, ViewBuffers)
from .objective import Objective, evaluation_loops
from .pose import NUM_PARAMS
from .pso import Swarm, step_loop, tell_loops
from .recombine import FingerRecombination, inject_loop, propose_loop



@ti.kernel
def generation_kernel(joint_table: I32_2D, joint_fixed: MAT4_2D, prim_table: I32_2D,
                      prim_shape: MAT4_3D,
                      poses: F32_2D, joints: MAT4_2D,
                      view_from_world: MAT4_1D, intrinsics: F32_2D,
                      quadric: MAT4_3D, zw_rows: VEC8_3D,
                      rect: IVEC4_3D, bin_count: I32_4D,
                      bin_list: I32_5D, dims: I32_1D,
                      depth: F32_1D, normal: VEC3_1D, prim_id: I32_1D,
                      skin: F32_1D, dist: F32_1D, obs_depth: F32_1D,
                      view_stats: F32_2D, sums: F32_3D,
                      part_sums: F32_4D, E: F32_1D, params: F32_1D,
                      v: F32_2D, pbest: F32_2D, pbest_score: F32_1D, box: F32_2D, best: F32_1D,
                      proposal: F32_1D, choice: I32_1D, predicted: F32_1D, total: F32_2D,
                      g: ti.i32, seed: ti.u32, K: ti.f32, c1: ti.f32, c2: ti.f32, step: ti.i32,
                      cull: ti.template(), bins: ti.template(), parts: ti.template()):
    """Evaluate, tell and (``step`` = 1) propose, Eq. 6-7 and inject. Arguments: the objective's
    :func:`taichand.objective.evaluation_args`, the swarm's buffers but ``x`` (= ``poses``),
    the recombination buffers, then the step's scalars (:meth:`Swarm.step_args`)."""
    sw = ti.static(SwarmBuffers(poses, v, pbest, pbest_score, box, best))
    obs = ti.static(ObservationBuffers(skin, dist, obs_depth, view_stats))
    scores = ti.static(ScoreBuffers(sums, part_sums, E))
    rec = ti.static(RecombinationBuffers(proposal, choice, predicted, total))
    evaluation_loops(ti.static(ModelBuffers(joint_table, joint_fixed, prim_table, prim_shape)),
                     ti.static(PoseBuffers(poses, joints)), ti.static(ViewBuffers(view_from_world, intrinsics)),
                     ti.static(RasterBuffers(quadric, zw_rows, rect, bin_count, bin_list, dims, depth, normal, prim_id)),
                     obs, scores, params, cull, bins, parts)
    tell_loops(sw, E, g)
    propose_loop(sw, scores, obs, rec, params, step)
    step_loop(sw, seed, g, K, c1, c2, step)
    inject_loop(sw, rec, step)


class HandSearch:
    """The objective, its swarm and (optionally) finger recombination, run one generation per
    launch. The swarm must drive the objective's pose batch (``Swarm(..., positions=
    objective.renderer.kin.poses)``); recombination off is a flag in its buffers, so a search
    with and one without share one compiled kernel."""

    def __init__(self, objective: Objective, swarm: Swarm, recombine: bool = True):
        if swarm.x is not objective.renderer.kin.poses or swarm.D != NUM_PARAMS:
            raise ValueError("the swarm must drive the objective's pose batch (positions=renderer.kin.poses)")
        self.objective, self.swarm = objective, swarm
        self.recombination = FingerRecombination(objective, swarm) if recombine else None
        if self.recombination is None:  # disabled stand-in buffers: the kernel takes them regardless
            self._rec = RecombinationBuffers.allocate(objective.renderer.V)
            self._rec.choice.fill(0)
        else:
            self._rec = self.recombination.buffers
        self._cull, self._bins = objective.renderer.resolve(None, None)

    def run_generation(self, step: bool = True) -> None:
        """One generation: evaluate, tell and (``step``) recombine and move the swarm."""
        sw = self.swarm
        sw.check_generation()
        generation_kernel(*self.objective.args(), *sw.buffers[1:], *self._rec, *sw.step_args(), int(bool(step)),
                          self._cull, self._bins, bool(self.objective.settings.part_sums))
        if step:
            sw.generation += 1
