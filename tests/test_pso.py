"""Taichi PSO vs a numpy PSO of the same equations, bounds, constriction, reproducibility."""
import numpy as np
import pytest
import taichi as ti

from taichand.pso import PSOSettings, Swarm, constriction, minimize

from .reference import pso_ref

D = 27


def sphere(x):
    return (x ** 2).sum(axis=1)


def rosenbrock(x):
    return (100 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1 - x[:, :-1]) ** 2).sum(axis=1)


def rastrigin(x):
    return 10 * x.shape[1] + (x ** 2 - 10 * np.cos(2 * np.pi * x)).sum(axis=1)


def test_constriction_closed_form():
    assert constriction(2.8, 1.3) == pytest.approx(0.7298, abs=1e-4)
    psi = 4.1
    assert PSOSettings().K == pytest.approx(2 / abs(2 - psi - np.sqrt(psi ** 2 - 4 * psi)))
    with pytest.raises(ValueError, match="c1 \\+ c2 > 4"):
        constriction(2.0, 2.0)


@pytest.mark.parametrize("f, bound", [(sphere, 5.12), (rosenbrock, 2.048), (rastrigin, 5.12)])
def test_matches_numpy_reference_in_distribution(arch, f, bound):
    lo, hi = -bound * np.ones(D), bound * np.ones(D)
    seeds = range(8)
    ours = np.array([minimize(f, lo, hi, particles=32, generations=60, seed=s).score for s in seeds])
    ref = np.array([pso_ref.minimize(f, lo, hi, 32, 60, seed=100 + s)[1] for s in seeds])
    init = np.median([f(np.random.default_rng(s).uniform(lo, hi, (32, D))).min() for s in seeds])
    # Both make the same progress from the random start: medians within a factor of two...
    assert np.median(ours) < 0.6 * init and np.median(ref) < 0.6 * init
    assert 0.5 < np.median(ours) / np.median(ref) < 2.0, (np.median(ours), np.median(ref))
    # ... and the two samples overlap (neither dominates every run of the other).
    assert ours.min() < ref.max() and ref.min() < ours.max()


@pytest.mark.parametrize("f, bound", [(sphere, 5.12), (rastrigin, 5.12)])
def test_matches_numpy_reference_exactly(arch, f, bound):
    """The same equations and the same counter-based random stream in numpy float32
    (tests/reference/pso_ref.py): the same swarm, generation by generation."""
    rng = np.random.default_rng(3)
    lo, hi = -bound * rng.uniform(0.5, 1.0, D), bound * rng.uniform(0.5, 1.0, D)
    Pn, G, seed = 16, 12, 9
    gx, gscore, history, trail = pso_ref.minimize_same_stream(f, lo, hi, Pn, G, seed)
    sw = Swarm(Pn, D, lo, hi, max_generations=G)
    scores = ti.ndarray(ti.f32, (Pn,))
    sw.reset_uniform(seed)
    for g in range(G):
        scores.from_numpy(np.asarray(f(sw.x.to_numpy().astype(np.float64)), np.float32))
        sw.tell(scores)
        if g < G - 1:
            sw.step()
            np.testing.assert_allclose(sw.x.to_numpy(), trail[g], rtol=1e-5, atol=1e-5, err_msg=f"generation {g}")
    res = sw.result()
    np.testing.assert_allclose(res.history, history, rtol=1e-5)
    np.testing.assert_allclose(res.x, gx, rtol=1e-5, atol=1e-5)
    assert res.score == pytest.approx(float(gscore), rel=1e-5)
    assert not np.allclose(trail[0], trail[-1])  # the swarm moved: the comparison covered real steps


def test_bounds_never_left_and_history_monotone(arch):
    rng = np.random.default_rng(0)
    lo, hi = -rng.uniform(0.5, 3, D), rng.uniform(0.5, 3, D)
    sw = Swarm(24, D, lo, hi, max_generations=40)
    scores = ti.ndarray(ti.f32, (24,))
    sw.reset_around(np.zeros(D), np.full(D, 5.0), seed=3)  # wide: clipping at reset
    for g in range(40):
        x = sw.x.to_numpy()
        assert np.all(x >= lo.astype(np.float32)) and np.all(x <= hi.astype(np.float32)), g
        scores.from_numpy(rastrigin(x.astype(float) - 0.3).astype(np.float32))
        sw.tell(scores)
        if g < 39:
            sw.step()
    res = sw.result()
    assert len(res.history) == 40 and np.all(np.diff(res.history) <= 0)
    assert res.score == pytest.approx(res.history[-1])


def test_reset_around_keeps_particle_zero_and_perturbs(arch):
    lo, hi = -10 * np.ones(4), 10 * np.ones(4)
    sw = Swarm(2000, 4, lo, hi)
    c, s = np.array([1.0, -2.0, 0.5, 0.0]), np.array([0.5, 1.0, 2.0, 0.1])
    sw.reset_around(c, s, seed=11)
    x = sw.x.to_numpy()
    assert np.allclose(x[0], c)
    assert np.allclose(x[1:].mean(0), c, atol=0.15) and np.allclose(x[1:].std(0), s, rtol=0.08)


def test_reproducible_for_a_seed(arch):
    lo, hi = -5 * np.ones(D), 5 * np.ones(D)
    a = minimize(rastrigin, lo, hi, 16, 20, seed=42)
    b = minimize(rastrigin, lo, hi, 16, 20, seed=42)
    c = minimize(rastrigin, lo, hi, 16, 20, seed=43)
    assert np.array_equal(a.x, b.x) and a.score == b.score and a.score != c.score


def test_device_objective(arch):
    @ti.kernel
    def f(x: ti.types.ndarray(dtype=ti.f32, ndim=2), out: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        for p in range(out.shape[0]):
            s = 0.0
            for d in range(x.shape[1]):
                s += (x[p, d] - 1.0) ** 2
            out[p] = s

    res = minimize(f, -4 * np.ones(6), 4 * np.ones(6), 24, 80, seed=1, on_device=True)
    assert np.allclose(res.x, 1.0, atol=0.05) and res.score < 1e-2


def test_bad_arguments(cpu):
    with pytest.raises(ValueError, match="lower <= upper"):
        Swarm(4, 3, [1, 1, 1], [0, 0, 0])
    sw = Swarm(4, 3, -np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="finite"):
        sw.reset_around([0, np.nan, 0], [1, 1, 1], 0)


def test_reset_around_spread_centre_and_split(arch):
    lo, hi = -10 * np.ones(3), 10 * np.ones(3)
    sw = Swarm(3000, 3, lo, hi)
    c, sc = np.zeros(3), np.array([1.0, 2.0, 3.0])
    sw.reset_around(c, np.full(3, 0.5), seed=2, spread_centre=sc, sigma_alt=np.array([0.0, 0.0, 2.0]), split=1500)
    x = sw.x.to_numpy()
    assert np.allclose(x[0], c) and np.allclose(x[1], sc)
    assert np.allclose(x[2:1500].std(0), 0.5, rtol=0.1) and np.allclose(x[2:1500].mean(0), sc, atol=0.1)
    assert np.allclose(x[1500:, :2], sc[:2]) and x[1500:, 2].std() == pytest.approx(2.0, rel=0.1)


def test_set_particles_overwrites_rows_within_bounds(arch):
    sw = Swarm(6, 3, -np.ones(3), np.ones(3))
    sw.reset_around(np.zeros(3), np.full(3, 0.3), seed=1)
    before = sw.x.to_numpy()
    sw.set_particles([2, 4], [[0.5, -0.5, 0.25], [3.0, 0.0, -3.0]])
    x = sw.x.to_numpy()
    assert np.allclose(x[2], [0.5, -0.5, 0.25]) and np.allclose(x[4], [1.0, 0.0, -1.0])  # clipped
    assert np.array_equal(np.delete(x, [2, 4], axis=0), np.delete(before, [2, 4], axis=0))
    for rows, vals in (([6], [[0, 0, 0]]), ([0], [[np.nan, 0, 0]]), ([0], [[0, 0]])):
        with pytest.raises(ValueError):
            sw.set_particles(rows, vals)
