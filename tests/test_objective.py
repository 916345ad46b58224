"""Observation model and objective (Eq. 3-5) vs the numpy reference, and its properties."""
import numpy as np
import pytest

from taichand import pose as P
from taichand.camera import CameraRig
from taichand.cues import (Observation, add_disc_noise, distance_transform, make_tiles, observe,
                           roi_box, skin_map)
from taichand.objective import Objective, ObjectiveSettings
from taichand.buffers import S_DBOTH, S_DSUM, S_DVALID, S_RE, S_RS, S_XOR
from taichand.render import TileRenderer
from taichand.synth import SceneRenderer

from .conftest import sample_poses
from .reference.objective_ref import kc as kc_ref, objective as objective_ref, rendered_edges


def spearman(a, b):
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return np.corrcoef(ra, rb)[0, 1]


def build(model, rig, true_pose, P_, tile, settings=ObjectiveSettings()):
    scene = SceneRenderer(model, rig)
    obs = scene.observations(true_pose)
    pts = model.surface_points(true_pose)
    boxes = [roi_box(c, pts, margin=0.15) for c in rig]
    tiles = make_tiles(list(rig), obs, boxes, tile, settings.dist_clamp)
    r = TileRenderer(model, P_, len(rig), tile)
    r.set_views(tiles.cameras)
    obj = Objective(r, settings)
    obj.set_observation(tiles.skin, tiles.dist)
    return obj, tiles


def scored_batch(model, seed):
    """(objective, tiles, true pose, poses, E): five poses around a random true pose, scored on
    two ring views' 24 px tiles of it."""
    rng = np.random.default_rng(seed)
    true = sample_poses(rng, 1)[0]
    obj, tiles = build(model, CameraRig.ring(2, width=160, height=120), true, 5, 24)
    poses = sample_poses(rng, 5, centre=true, sigma_scale=1.5)
    obj.renderer.set_poses(poses)
    obj.evaluate()
    return obj, tiles, true, poses, obj.scores()


def test_objective_matches_reference(arch, model):
    obj, tiles, _, poses, E = scored_batch(model, 11)
    buf = obj.renderer.to_numpy()
    E_ref, sums_ref = objective_ref(buf.primitive, buf.normal, buf.depth, tiles.skin, tiles.dist, poses, obj.settings)
    assert np.allclose(obj.result.sums.to_numpy(), sums_ref, rtol=1e-4, atol=1e-3)
    assert np.allclose(E, E_ref, rtol=1e-4)
    assert sums_ref[..., 2].min() > 0  # edges were rendered, so the chamfer term was exercised


def test_finger_prior_matches_reference(arch, model):
    # The prior term of Objective.set_prior against the reference's, then switched off again.
    obj, tiles, true, poses, E_free = scored_batch(model, 5)
    angles = true[7:] + np.random.default_rng(6).normal(0, 0.2, 20)
    obj.set_prior(angles, 0.7)
    obj.evaluate()
    E = obj.scores()
    buf = obj.renderer.to_numpy()
    E_ref, _ = objective_ref(buf.primitive, buf.normal, buf.depth, tiles.skin, tiles.dist, poses, obj.settings,
                             prior=(angles, 0.7))
    assert np.allclose(E, E_ref, rtol=1e-4)
    gap = 0.7 * ((poses[:, 7:] - angles) ** 2).sum(axis=1)
    assert gap.min() > 0.01 and np.allclose(E - E_free, gap, rtol=1e-3, atol=1e-4)
    obj.set_prior(None)
    obj.evaluate()
    assert np.allclose(obj.scores(), E_free, rtol=1e-6)
    with pytest.raises(ValueError, match="20 finite finger angles"):
        obj.set_prior(np.zeros(19), 1.0)


def test_kernel_edges_match_reference(arch, model):
    rng = np.random.default_rng(2)
    rig = CameraRig.ring(2, width=64, height=48)
    scene = SceneRenderer(model, rig)
    pose = sample_poses(rng, 1)[0]
    buf = scene.render(pose)
    e = scene.edges.edge_map()[0]
    for v in range(2):
        ref = rendered_edges(buf.primitive[0, v], buf.normal[0, v], buf.depth[0, v], ObjectiveSettings())
        assert ref.sum() > 20 and np.array_equal(e[v], ref)


def test_true_pose_is_minimum_and_E_grows(arch, model):
    rng = np.random.default_rng(5)
    true = sample_poses(rng, 1, sigma_scale=0.5)[0]
    rig = CameraRig.ring(4, width=200, height=150)
    N = 201
    obj, _ = build(model, rig, true, N, 32)
    scale = np.r_[0.0, rng.uniform(0.25, 2.0, N - 1)]
    x = true + rng.normal(0, 1, (N, 27)) * P.DEFAULT_SIGMA * scale[:, None]
    x = P.clip_to_bounds(x)
    x[0] = true
    obj.renderer.set_poses(x)
    obj.evaluate()
    E = obj.scores()
    assert np.all(np.isfinite(E))
    assert np.argmin(E) == 0
    err = np.linalg.norm(model.reference_points(x) - model.reference_points(true), axis=-1).mean(axis=-1)
    rho = spearman(err[1:], E[1:])
    assert rho > 0.8, rho


def test_empty_and_all_skin_views_are_finite(arch, model):
    rig = CameraRig.ring(2, width=64, height=48)
    r = TileRenderer(model, 3, 2, 16)
    pose = P.rest_pose()
    pts = model.surface_points(pose)
    from taichand.camera import square_box
    r.set_views([c.zoom(square_box(c.project(pts)), 16) for c in rig])
    obj = Objective(r)
    skin = np.stack([np.zeros((16, 16)), np.ones((16, 16))])
    obj.set_observation(skin, np.full((2, 16, 16), 1e9))
    x = np.stack([pose, P.rest_pose([0, 0, 5000]), P.rest_pose([0, 0, -5000])])  # visible, out of view, behind
    r.set_poses(x)
    obj.evaluate()
    E = obj.scores()
    # Empty render: 0 in the empty view; in the all-skin view XOR term 1 plus the clamp as chamfer mean.
    s = obj.settings
    assert np.all(np.isfinite(E)) and E[1] == pytest.approx(1.0 + s.lam * s.dist_clamp, abs=1e-4)
    assert E[2] == pytest.approx(E[1], abs=1e-4)  # behind the camera = out of view


def test_kc_penalty(arch, model):
    x = np.stack([P.rest_pose()] * 3)
    x[1, P.index("index_base_abduction")] = 0.2  # spread: plausible
    x[2, P.index("index_base_abduction")] = -0.3  # index crosses over the middle finger
    x[2, P.index("middle_base_abduction")] = 0.2
    ref = kc_ref(x)
    assert ref[0] == 0 and ref[1] == 0 and ref[2] == pytest.approx(0.5)
    rig = CameraRig.ring(1, width=32, height=32)
    r = TileRenderer(model, 3, 1, 16)
    r.set_views([c.zoom((0, 0, 32), 16) for c in rig])
    obj = Objective(r, ObjectiveSettings(lam=0.0))
    obj.set_observation(np.zeros((1, 16, 16)), np.zeros((1, 16, 16)))
    r.set_poses(x)
    obj.evaluate()
    base = obj.scores() - 10 * ref
    assert np.allclose(base, base[0], atol=1e-3)  # only kc differs among these near-identical renders


def test_observation_bad_input(cpu, model):
    rig = CameraRig.ring(1, width=64, height=48)
    r = TileRenderer(model, 1, 1, 16)
    obj = Objective(r)
    with pytest.raises(ValueError, match="observation tiles must be"):
        obj.set_observation(np.zeros((2, 16, 16)), np.zeros((2, 16, 16)))
    with pytest.raises(ValueError, match="NaN"):
        obj.set_observation(np.full((1, 16, 16), np.nan), np.zeros((1, 16, 16)))
    with pytest.raises(ValueError, match="is 32x48 but camera"):
        observe(rig[0], rgb=np.zeros((48, 32, 3), np.uint8))
    with pytest.raises(ValueError, match="need an RGB image"):
        observe(rig[0], mask=np.zeros((48, 64), np.uint8))


# ----------------------------------------------------------------------------- host-side cues
def test_skin_and_edges_from_rgb(cpu, model):
    rig = CameraRig.ring(1, width=160, height=120)
    scene = SceneRenderer(model, rig)
    pose = P.rest_pose()
    rgb = scene.rgb(pose)[0]
    truth = scene.render(pose).silhouette[0, 0]
    skin = skin_map(rgb)
    iou = (skin & truth).sum() / (skin | truth).sum()
    assert iou > 0.9, iou
    obs = observe(rig[0], rgb=rgb)
    assert obs.edges.sum() > 50 and obs.dist.dtype == np.float32
    # Canny edges lie on the silhouette boundary, mostly.
    dt_true = distance_transform(truth ^ np.roll(truth, 1, 0))
    assert np.median(dt_true[obs.edges > 0]) <= 2.0


def test_distance_transform_and_noise():
    e = np.zeros((20, 20), np.uint8)
    e[10, 10] = 1
    d = distance_transform(e)
    assert d[10, 10] == 0 and d[10, 13] == pytest.approx(3, abs=0.05)
    assert np.all(distance_transform(np.zeros((4, 4))) > 5)
    rng = np.random.default_rng(0)
    m = np.zeros((100, 120), np.uint8)
    m[30:70, 40:80] = 1
    for frac in (0.0, 0.05, 0.2):
        noisy = add_disc_noise(m, frac, np.random.default_rng(1))
        got = (noisy != m).mean()
        assert frac <= got < frac + 0.03
    assert np.array_equal(add_disc_noise(m, 0.1, np.random.default_rng(7)), add_disc_noise(m, 0.1, np.random.default_rng(7)))
    with pytest.raises(ValueError, match="noise fraction"):
        add_disc_noise(m, 1.5, rng)


def test_tiles_follow_box(model):
    rig = CameraRig.ring(1, width=160, height=120)
    cam = rig[0]
    skin = np.zeros((120, 160), np.uint8)
    skin[40:80, 60:100] = 1
    e = np.zeros_like(skin)
    e[40, 60:100] = 1
    obs = Observation(skin, e, distance_transform(e))
    tiles = make_tiles([cam], [obs], [(60, 40, 40)], 20, dist_clamp=50)
    assert tiles.skin[0].mean() == pytest.approx(1.0, abs=0.1)  # box = the skin square
    assert tiles.dist[0, 0].max() < 1.0 and tiles.dist[0, -1].mean() == pytest.approx(19.5 * 20 / 40 * 2, rel=0.1)
    assert tiles.cameras[0].width == 20 and tiles.in_view[0]


def test_tiles_from_box_distances_match_full_frame(cpu, model):
    """Observation(dist=None): make_tiles takes distances around each box only; the clamped tiles
    must match the whole-frame transform, boxes half or wholly outside the image included."""
    rng = np.random.default_rng(5)
    rig = CameraRig.ring(3, width=160, height=120)
    scene = SceneRenderer(model, rig)
    checked = 0
    for _ in range(3):
        pose = sample_poses(rng, 1)[0]
        obs = scene.observations(pose)
        lazy = [Observation(o.skin, o.edges, None) for o in obs]
        pts = model.surface_points(pose)
        for shift, grow in [(0, 0), (25, 10), (-70, 0), (400, 0)]:
            boxes = [(b[0] + shift, b[1] - shift / 2, b[2] + grow) for b in (roi_box(c, pts, 0.15) for c in rig)]
            for tile, clamp in [(32, 5.0), (64, 5.0), (24, 20.0)]:
                full = make_tiles(list(rig), obs, boxes, tile, clamp)
                part = make_tiles(list(rig), lazy, boxes, tile, clamp)
                assert np.array_equal(full.skin, part.skin)
                assert np.allclose(full.dist, part.dist, atol=1e-4), (shift, grow, tile)
                checked += int((full.dist < clamp).sum() > 0)
    assert checked > 10  # edges fell inside the tiles, not only clamped background


@pytest.mark.parametrize("schedule", ["bins", "pixels"])
@pytest.mark.parametrize("with_depth", [False, True])
def test_fused_evaluation_matches_kernel_by_kernel(arch, model, schedule, with_depth):
    """evaluate() is one launch of the same loops as FK, set-up, cast, reduce and score launched
    one by one: identical pixel counts; the chamfer and depth sums and E may differ only in the
    order of the per-bin atomic float additions. ``with_depth``: view 1 is a depth view, which
    the CPU's bins schedule reduces inside the cast (objective.cast_reduce_bins_loop)."""
    rng = np.random.default_rng(21)
    true = sample_poses(rng, 1)[0]
    rig = CameraRig.ring(2, width=160, height=120)
    _, tiles = build(model, rig, true, 5, 24)
    r = TileRenderer(model, 5, 2, 24)
    r.set_views(tiles.cameras)
    depth = None
    if with_depth:  # the true pose's own depth, 10 mm off, as the observation of view 1
        r.set_poses(np.repeat(true[None], 5, axis=0))
        r.render()
        z = r.to_numpy().depth[0, 1]
        depth = np.stack([np.full_like(z, np.nan), np.where(np.isfinite(z), z + 10.0, 0.0)])
    fused = Objective(r, ObjectiveSettings(part_sums=True))
    fused.set_observation(tiles.skin, tiles.dist, depth=depth)
    r.set_poses(sample_poses(rng, 5, centre=true, sigma_scale=1.5))
    fused.evaluate(schedule=schedule)
    E1, s1, p1 = fused.scores(), fused.result.sums.to_numpy(), fused.result.part_sums.to_numpy()
    fused.E.fill(0.0)  # the kernel-by-kernel path must write E itself
    fused.evaluate_steps(schedule=schedule)
    s2, p2 = fused.result.sums.to_numpy(), fused.result.part_sums.to_numpy()
    counts = [S_RS, S_XOR, S_RE, S_DBOTH, S_DVALID]
    assert np.array_equal(s1[..., counts], s2[..., counts]) and np.array_equal(p1[..., counts], p2[..., counts])
    assert np.allclose(s1, s2, rtol=1e-6, atol=1e-3) and np.allclose(p1, p2, rtol=1e-6, atol=1e-3)
    assert np.allclose(E1, fused.scores(), rtol=1e-6)
    assert np.isfinite(E1).all() and np.ptp(E1) > 0
    if with_depth:
        assert s1[:, 1, S_DVALID].min() > 30 and s1[:, 1, S_DSUM].max() > 0  # depth compared in view 1
