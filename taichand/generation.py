"""One PSO generation of the hand objective in one kernel launch.

The stages meet here and only here: the objective's evaluation (FK, set-up, cast, reduce, E:
:func:`taichand.objective.evaluation_loops`), the swarm's tell, finger recombination's proposal,
the Eq. 6-7 step and the proposal's injection, as top-level loops of one kernel over the buffers
of :mod:`taichand.buffers`. With ``TAICHAND_GRAPHS=1`` a tracking run's generations go to the
device as one ``ti.graph`` of those launches (:meth:`HandSearch.run_generations`; opt-in, see
:func:`graphs_enabled`): a launch through Taichi's Python path, which checks this kernel's 39
arguments every time, costs about as much as a small swarm's generation, so the launches go
through :class:`taichand.launch.PreparedKernel`. Nothing returns to the host between generations.
"""
import functools
import os
import warnings

import taichi as ti
from taichi.lang import impl

from .backend import on_reset
from .launch import PreparedKernel
from .buffers import (F32_1D, F32_2D, F32_3D, F32_4D, I32_1D, I32_2D, I32_4D, I32_5D, IVEC4_3D, MAT4_1D,
                      MAT4_2D, MAT4_3D, ModelBuffers, ObservationBuffers, PoseBuffers, RasterBuffers,
                      RecombinationBuffers, ScoreBuffers, SwarmBuffers, VEC3_1D, VEC8_3D, ViewBuffers)
from .objective import Objective, evaluation_loops
from .pose import NUM_PARAMS
from .pso import Swarm, step_loop, tell_loops
from .recombine import FingerRecombination, inject_loop, propose_loop


def _generation_body(cull, bins, parts):
    """The generation kernel for one (cull, bins, parts) choice, those three compile-time
    switches closed over instead of passed as template arguments: a kernel with runtime
    arguments only can be dispatched from a ``ti.graph`` (:class:`GenerationGraph`)."""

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
                          view_stats: F32_2D, rest_views: I32_1D, hand_bins: F32_4D, sums: F32_3D,
                          part_sums: F32_4D, E: F32_1D, params: F32_1D,
                          v: F32_2D, pbest: F32_2D, pbest_score: F32_1D, box: F32_2D, best: F32_1D,
                          proposal: F32_1D, choice: I32_1D, predicted: F32_1D, total: F32_2D,
                          g: ti.i32, seed: ti.u32, K: ti.f32, c1: ti.f32, c2: ti.f32, step: ti.i32):
        """Evaluate, tell and (``step`` = 1) propose, Eq. 6-7 and inject. Arguments: the objective's
        :func:`taichand.objective.evaluation_args`, the swarm's buffers but ``x`` (= ``poses``),
        the recombination buffers, then the step's scalars (:meth:`Swarm.step_args`)."""
        sw = ti.static(SwarmBuffers(poses, v, pbest, pbest_score, box, best))
        obs = ti.static(ObservationBuffers(skin, dist, obs_depth, view_stats, rest_views, hand_bins))
        scores = ti.static(ScoreBuffers(sums, part_sums, E))
        rec = ti.static(RecombinationBuffers(proposal, choice, predicted, total))
        evaluation_loops(ti.static(ModelBuffers(joint_table, joint_fixed, prim_table, prim_shape)),
                         ti.static(PoseBuffers(poses, joints)), ti.static(ViewBuffers(view_from_world, intrinsics)),
                         ti.static(RasterBuffers(quadric, zw_rows, rect, bin_count, bin_list, dims, depth, normal,
                                                 prim_id)),
                         obs, scores, params, ti.static(cull), ti.static(bins), ti.static(parts))
        tell_loops(sw, E, g, dims[0])  # the poses evaluated: all but inside TileRenderer.live_poses
        propose_loop(sw, scores, obs, rec, params, step)
        step_loop(sw, seed, g, K, c1, c2, step)
        inject_loop(sw, rec, step)

    return generation_kernel


@functools.cache
def generation_kernel(cull: bool, bins: bool, parts: bool):
    """The generation kernel of a (cull, bins, parts) choice (made once per process; its compiled
    code is the offline cache's like every other kernel's)."""
    return _generation_body(bool(cull), bool(bins), bool(parts))


def _graph_arg(name, annotation):
    """The ``ti.graph.Arg`` standing for one kernel argument."""
    if isinstance(annotation, ti.types.ndarray_type.NdarrayType):
        return ti.graph.Arg(ti.graph.ArgKind.NDARRAY, name, annotation.dtype, ndim=annotation.ndim)
    return ti.graph.Arg(ti.graph.ArgKind.SCALAR, name, annotation)


class GenerationGraph:
    """``n`` generations of one generation kernel as one ``ti.graph``: one Python call for the
    whole run instead of one launch per generation (measured: launching the generation kernel's
    33 arrays and 6 scalars costs about a millisecond of Python each time, docs/design.md).
    The arrays are named once; each generation has its own generation index and step flag."""

    def __init__(self, kernel, n: int):
        args = kernel._primal.arguments
        self.n = int(n)
        self.array_names = [a.name for a in args[:-6]]
        fixed = [_graph_arg(a.name, a.annotation) for a in args[:-6]]
        seed, K, c1, c2 = (_graph_arg(a.name, a.annotation) for a in args[-5:-1])
        builder = ti.graph.GraphBuilder()
        for i in range(self.n):
            builder.dispatch(kernel, *fixed, _graph_arg(f"g{i}", ti.i32), seed, K, c1, c2,
                             _graph_arg(f"step{i}", ti.i32))
        self.graph = builder.compile()

    def run(self, arrays, g0: int, seed: int, K: float, c1: float, c2: float, last_steps: bool) -> None:
        """Generations g0 .. g0 + n - 1; the last one steps only if ``last_steps``."""
        values = dict(zip(self.array_names, arrays))
        values.update(seed=int(seed), K=float(K), c1=float(c1), c2=float(c2))
        for i in range(self.n):
            values[f"g{i}"] = int(g0 + i)
            values[f"step{i}"] = int(last_steps or i < self.n - 1)
        self.graph.run(values)


def graphs_enabled() -> bool:
    """Whether :meth:`HandSearch.run_generations` sends a run as one ``ti.graph``: only with
    ``TAICHAND_GRAPHS=1``. Off by default: with graphs on, two of five full test-suite runs on
    this machine crashed (a segmentation fault, and an "argument not found" from a later,
    unrelated kernel launch after a backend switch). The same error later came once with graphs
    off; its likely cause, ndarrays of a replaced program freeing the next one's arrays, is fixed
    in :func:`taichand.backend._retire_ndarrays`, but graphs were not re-validated since. Prepared
    launches (:mod:`taichand.launch`) measured as fast as the graph (docs/results.md, "Kernel throughput")."""
    return os.environ.get("TAICHAND_GRAPHS", "0") == "1"


#: Compiled graphs by (program, kernel, n): a graph lives in the Taichi program it was built in.
_GRAPHS: dict = {}
on_reset(_GRAPHS.clear)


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
        cull, bins = objective.renderer.resolve(None, None)
        self._kernel = generation_kernel(cull, bins, bool(objective.settings.part_sums))
        self._launch = PreparedKernel(self._kernel)

    def _arrays(self) -> tuple:
        return (*self.objective.args(), *self.swarm.buffers[1:], *self._rec)

    def run_generation(self, step: bool = True) -> None:
        """One generation: evaluate, tell and (``step``) recombine and move the swarm."""
        sw = self.swarm
        sw.check_generation()
        self._launch(*self._arrays(), *sw.step_args(), int(bool(step)))
        if step:
            sw.generation += 1

    def run_generations(self, n: int, last_step: bool = False) -> None:
        """``n`` generations in one call; the last steps only with ``last_step``. The same
        launches, in the same order, as ``n`` calls of :meth:`run_generation`: as one ``ti.graph``
        (built once per n and kernel) where :func:`graphs_enabled`, else one by one."""
        sw = self.swarm
        n = int(n)
        if n < 1:
            return
        if sw.generation + n - 1 >= sw.max_generations:
            raise RuntimeError(f"more generations than max_generations={sw.max_generations}")
        graph = self._graph(n) if graphs_enabled() else None
        if graph is None:
            for g in range(n):
                self.run_generation(step=g < n - 1 or bool(last_step))
            return
        g0, seed, K, c1, c2 = sw.step_args()
        graph.run(self._arrays(), g0, seed, K, c1, c2, last_step)
        sw.generation += n - 1 + int(bool(last_step))

    def _graph(self, n: int):
        """The cached graph of ``n`` generations, or None where the backend cannot build one
        (warned once per program, kernel and n)."""
        key = (id(impl.get_runtime().prog), self._kernel, n)
        if key not in _GRAPHS:
            try:
                _GRAPHS[key] = GenerationGraph(self._kernel, n)
            except Exception as e:  # a backend without ti.graph: the same launches one by one
                warnings.warn(f"ti.graph unavailable on this backend ({type(e).__name__}: {e}); "
                              "launching each generation from Python instead", RuntimeWarning, stacklevel=3)
                _GRAPHS[key] = None
        return _GRAPHS[key]
