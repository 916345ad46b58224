"""Part sums and finger recombination vs their numpy references, and what recombination is for."""
import numpy as np
import pytest

from taichand import pose as P
from taichand.camera import CameraRig
from taichand.objective import ObjectiveSettings
from taichand.generation import HandSearch
from taichand.pso import Swarm
from taichand.recombine import PART_PARAMS, FingerRecombination

from .conftest import sample_poses
from .reference.objective_ref import part_sums as part_sums_ref
from .reference.recombine_ref import propose as propose_ref
from .test_objective import build

SETTINGS = ObjectiveSettings(part_sums=True)


def recombination_setup(model, true, poses, tile=24):
    obj, tiles = build(model, CameraRig.ring(2, width=160, height=120), true, len(poses), tile, SETTINGS)
    swarm = Swarm(len(poses), P.NUM_PARAMS, P.LOWER, P.UPPER, positions=obj.renderer.kin.poses)
    swarm.reset_around(poses[0], np.zeros(P.NUM_PARAMS), seed=0)  # clears the personal bests
    obj.renderer.set_poses(poses)
    obj.evaluate()
    return obj, tiles, swarm, FingerRecombination(obj, swarm)


def test_part_sums_match_reference_and_add_up(arch, model):
    rng = np.random.default_rng(3)
    true = sample_poses(rng, 1)[0]
    obj, tiles, _, _ = recombination_setup(model, true, sample_poses(rng, 4, centre=true, sigma_scale=1.5))
    buf = obj.renderer.to_numpy()
    ref = part_sums_ref(buf.primitive, buf.normal, buf.depth, tiles.skin, tiles.dist, model.primitive_part, SETTINGS)
    got = obj.result.part_sums.to_numpy()
    assert np.allclose(got, ref, rtol=1e-4, atol=1e-3)
    assert (ref[..., 1:, 0] > 0).sum() > 10  # fingers were seen
    totals = got.sum(axis=2)
    observed = obj.obs.view_stats.to_numpy()[:, 0][None, :]
    totals[..., 1] += observed
    totals[..., 7] += observed  # the observed sum, which no part holds
    assert np.allclose(totals, obj.result.sums.to_numpy(), rtol=1e-4, atol=1e-2)


def test_proposal_matches_reference(arch, model):
    rng = np.random.default_rng(8)
    true = sample_poses(rng, 1)[0]
    poses = sample_poses(rng, 7, centre=true, sigma_scale=2.0)
    obj, _, swarm, rec = recombination_setup(model, true, poses)
    rec.propose()
    prop, choice, value = propose_ref(swarm.x.to_numpy().astype(np.float64), obj.scores(), obj.result.part_sums.to_numpy(),
                                      obj.obs.view_stats.to_numpy()[:, 0], obj.obs.view_stats.to_numpy()[:, 1], SETTINGS)
    assert np.array_equal(rec.choice, choice)
    assert np.allclose(rec.proposal, prop, atol=1e-6)
    assert rec.predicted == pytest.approx(value, rel=1e-4)
    assert rec.changed == int(np.any(choice != choice[0]))


def test_recombination_assembles_the_right_fingers(arch, model):
    """Particle g holds finger g right and the others wrong: no particle is right, the proposal is."""
    rng = np.random.default_rng(4)
    true = sample_poses(rng, 1, sigma_scale=0.3)[0]
    wrong = true.copy()
    flex = np.array([i for i in range(7, 27) if "abduction" not in P.NAMES[i]])
    wrong[flex] += 0.35  # flexions only: abductions unchanged keep kc out of it
    wrong = P.clip_to_bounds(wrong)
    poses = np.repeat(wrong[None], 6, axis=0)
    for g in range(1, 6):
        lo, hi = PART_PARAMS[g]
        poses[g, lo:hi] = true[lo:hi]
    obj, _, swarm, rec = recombination_setup(model, true, poses, tile=32)
    E = obj.scores()
    swarm.tell(obj.E)
    rec.propose()
    assert list(rec.choice[1:]) == [1, 2, 3, 4, 5]
    assert np.allclose(rec.proposal[7:], true[7:], atol=1e-6)
    # Inject: the worst personal best takes the proposal, velocity zero, and it scores best of all.
    swarm.step()
    worst = int(np.argmax(E))
    rec.inject()
    x = swarm.x.to_numpy()
    assert np.allclose(x[worst], np.clip(rec.proposal, P.LOWER, P.UPPER), atol=1e-6)
    assert np.all(swarm.v.to_numpy()[worst] == 0)
    obj.evaluate()
    assert obj.scores()[worst] < E.min()


def test_recombination_needs_part_sums(cpu, model):
    obj, _ = build(model, CameraRig.ring(1, width=64, height=48), P.rest_pose(), 2, 16)
    swarm = Swarm(2, P.NUM_PARAMS, P.LOWER, P.UPPER, positions=obj.renderer.kin.poses)
    with pytest.raises(ValueError, match="part_sums"):
        FingerRecombination(obj, swarm)


GRAPHS_ON = __import__("os").environ.get("TAICHAND_GRAPHS", "0") == "1"
GRAPHS_OFF_REASON = ("ti.graph runs are opt-in (TAICHAND_GRAPHS=1; generation.graphs_enabled): with them on, "
                     "two of five full suite runs crashed, cause not found")


@pytest.fixture
def graphs():
    """Graphs built by one test are dropped right after, while their Taichi program is up."""
    from taichand import generation

    built = generation._GRAPHS  # a test may swap the module's dict; clear the one graphs went to
    yield
    built.clear()
    generation._GRAPHS.clear()


def test_one_launch_generation_matches_separate_calls(arch, model, graphs):
    """HandSearch.run_generation (evaluate, tell, propose, step, inject in one kernel) and
    run_generations (three of those launches as one ti.graph) against the same steps launched one
    by one, from the same start: the same swarms after three generations."""
    rng = np.random.default_rng(9)
    true = sample_poses(rng, 1)[0]
    poses = sample_poses(rng, 6, centre=true, sigma_scale=1.5)
    sigma = P.DEFAULT_SIGMA * 0.5
    runs = []
    for mode in (("graph",) if GRAPHS_ON else ()) + ("launches", "stages"):
        obj, _, swarm, rec = recombination_setup(model, true, poses)
        search = HandSearch(obj, swarm)
        rec = search.recombination
        swarm.reset_around(true, sigma, seed=5)
        if mode == "graph":
            search.run_generations(3)
            assert swarm.generation == 2
        for g in range(3 if mode != "graph" else 0):
            if mode == "launches":
                search.run_generation(step=g < 2)
            else:
                obj.evaluate_steps()
                swarm.tell(obj.E)
                if g < 2:
                    rec.propose()
                    swarm.step()
                    rec.inject()
        res = swarm.result()
        runs.append((swarm.x.to_numpy(), swarm.pbest_score.to_numpy(), res.history, rec.changed))
        # The global best's position scores what the swarm says it scored.
        x = swarm.x.to_numpy()
        x[0] = res.x
        obj.renderer.set_poses(x)
        obj.evaluate()
        assert obj.scores()[0] == pytest.approx(res.score, rel=1e-5)
    for other in runs[1:]:  # equal up to the order of the reduction's atomic float additions
        for a, b in zip(runs[0], other):
            assert np.allclose(a, b, rtol=1e-5, atol=1e-5)
    assert runs[0][2][-1] < runs[0][2][0]  # three generations improved on the start
    assert runs[0][3] == 1  # and recombination took a finger from another particle (the path ran)


@pytest.mark.skipif(not GRAPHS_ON, reason=GRAPHS_OFF_REASON)
def test_run_generations_falls_back_to_launches(cpu, model, monkeypatch, graphs):
    """Where a backend cannot build the ti.graph, run_generations warns and launches the same
    generations one by one: the same swarm as the graph's."""
    from taichand import generation

    rng = np.random.default_rng(4)
    true = sample_poses(rng, 1)[0]
    poses = sample_poses(rng, 6, centre=true, sigma_scale=1.5)
    runs = []
    for broken in (False, True):
        obj, _, swarm, _ = recombination_setup(model, true, poses)
        search = HandSearch(obj, swarm)
        swarm.reset_around(true, P.DEFAULT_SIGMA * 0.5, seed=2)
        if broken:
            def no_graph(*args, **kwargs):
                raise RuntimeError("no graphs here")
            monkeypatch.setattr(generation, "GenerationGraph", no_graph)
            monkeypatch.setattr(generation, "_GRAPHS", {})
            with pytest.warns(RuntimeWarning, match="no graphs here"):
                search.run_generations(3)
        else:
            search.run_generations(3)
        assert swarm.generation == 2
        runs.append((swarm.x.to_numpy(), swarm.result().history))
    for a, b in zip(*runs):
        assert np.allclose(a, b, rtol=1e-5, atol=1e-5)


def test_live_poses_evaluate_and_tell_only_the_first_n(arch, model):
    """Inside TileRenderer.live_poses(n) a generation renders, scores and tells poses 0..n-1
    only (the tracker's hold): with all six particles moved, the first two's E equal a full
    evaluation's, the others' E and personal bests stay those of where they were, and the live
    count is P again after the block."""
    rng = np.random.default_rng(4)
    true = sample_poses(rng, 1)[0]
    first = sample_poses(rng, 6, centre=true, sigma_scale=1.5)
    obj, _, swarm, _ = recombination_setup(model, true, first)
    search = HandSearch(obj, swarm, recombine=False)
    swarm.reset_around(true, np.zeros(P.NUM_PARAMS), seed=0)
    swarm.set_particles(np.arange(6), first)
    search.run_generation(step=False)
    E_first, pbest_first = obj.scores(), swarm.buffers.pbest_score.to_numpy()
    second = sample_poses(rng, 6, centre=true, sigma_scale=1.5)
    obj.renderer.set_poses(second)
    obj.evaluate()
    E_second = obj.scores()
    obj.renderer.set_poses(first)
    obj.evaluate()
    assert np.abs(E_second - E_first).min() > 0  # the two batches score apart everywhere
    swarm.set_particles(np.arange(6), second)  # all six move; only two are evaluated and told
    with obj.renderer.live_poses(2):
        search.run_generation(step=False)
        with pytest.raises(ValueError):
            with obj.renderer.live_poses(7):
                pass
    E = obj.scores()
    np.testing.assert_allclose(E[:2], E_second[:2], rtol=1e-6)
    np.testing.assert_array_equal(E[2:], E_first[2:])
    pbest = swarm.buffers.pbest_score.to_numpy()
    np.testing.assert_array_equal(pbest[2:], pbest_first[2:])
    np.testing.assert_allclose(pbest[:2], np.minimum(pbest_first[:2], E_second[:2]), rtol=1e-6)
    assert obj.renderer.raster.dims.to_numpy()[0] == 6
    obj.evaluate()
    np.testing.assert_allclose(obj.scores(), E_second, rtol=1e-6)  # all six again
