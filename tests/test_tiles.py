"""Observation tiles on the device (taichand.tiles) against the numpy reference and OpenCV's path."""
import numpy as np
import pytest

from taichand.camera import CameraRig
from taichand.cues import make_tiles, roi_box
from taichand.objective import Objective, ObjectiveSettings
from taichand.render import TileRenderer
from taichand.synth import SceneRenderer
from taichand.tiles import TileSampler, stack_maps

from .conftest import sample_poses
from .reference.tiles_ref import distance_map, tiles as tiles_ref


def _rig():
    """Two views of different sizes (the second at 3/4 resolution) so padding is exercised."""
    ring = CameraRig.ring(2, width=96, height=72)
    return CameraRig([ring[0], ring[1].scaled(0.75, name="small")])


def _sampler(model, rig, tile, clamp):
    r = TileRenderer(model, 1, len(rig), tile)
    obj = Objective(r, ObjectiveSettings(dist_clamp=clamp))
    return obj, TileSampler(obj, list(rig))


def _device_tiles(obj, sampler, obs, boxes, weights):
    shape = (sampler.Hmax, sampler.Wmax)
    sampler.sample(stack_maps([o.skin for o in obs], shape), stack_maps([o.edges for o in obs], shape), boxes, weights)
    return *obj.observation_tiles(), obj.obs.view_stats.to_numpy()[:, 0], obj.obs.view_stats.to_numpy()[:, 1]


def test_device_tiles_match_reference(arch, model):
    """Skin and clamped distance tiles, per-view skin sums and weights, boxes inside, across the
    border and wholly outside the image, two clamps; distances only within each crop on the
    device against the whole frame's brute-force transform in the reference."""
    rng = np.random.default_rng(11)
    rig = _rig()
    scenes = [SceneRenderer(model, CameraRig([c])) for c in rig]  # one size per scene renderer
    checked = 0
    for tile, clamp in [(16, 3.0), (24, 12.0)]:
        obj, sampler = _sampler(model, rig, tile, clamp)
        for pose in sample_poses(rng, 2):
            obs = [scene.observations(pose)[0] for scene in scenes]
            full = [distance_map(o.edges) for o in obs]
            pts = model.surface_points(pose)
            for shift, grow in [(0, 0), (20, 6), (-50, 0), (300, 0)]:
                boxes = [(b[0] + shift, b[1] - shift / 2, b[2] + grow) for b in (roi_box(c, pts, 0.15) for c in rig)]
                weights = np.array([1.0, 0.5], np.float32)
                skin, dist, sums, w = _device_tiles(obj, sampler, obs, boxes, weights)
                for v, o in enumerate(obs):
                    s_ref, d_ref = tiles_ref(o.skin, o.edges, boxes[v], tile, clamp, dist=full[v])
                    # a sample exactly at the 0.5 threshold may round either way in float32
                    assert (skin[v] != s_ref).sum() <= 1, (v, shift, tile)
                    np.testing.assert_allclose(dist[v], d_ref, atol=2e-4, err_msg=f"view {v} shift {shift} tile {tile}")
                    assert sums[v] == skin[v].sum()
                    checked += int((d_ref < clamp).any())
                np.testing.assert_array_equal(w, weights)
    assert checked >= 12  # edges fell inside the tiles, not only clamped background


def test_device_tiles_close_to_opencv_path(arch, model):
    """The host path (make_tiles + set_observation) with OpenCV's warps, whose bilinear weights
    are quantized to 1/32 pixel: the same tiles up to that quantization."""
    rng = np.random.default_rng(3)
    rig = CameraRig.ring(2, width=160, height=120)
    scene = SceneRenderer(model, rig)
    obj, sampler = _sampler(model, rig, 32, 5.0)
    for pose in sample_poses(rng, 3):
        obs = scene.observations(pose)
        pts = model.surface_points(pose)
        boxes = [roi_box(c, pts, 0.15) for c in rig]
        skin, dist, _, _ = _device_tiles(obj, sampler, obs, boxes, np.ones(2))
        host = make_tiles(list(rig), obs, boxes, 32, 5.0)
        assert (skin != host.skin).mean() < 0.01
        assert np.abs(dist - host.dist).max() < 0.1


def test_no_edges_gives_clamp_and_empty_box_no_skin(cpu, model):
    rig = _rig()
    obj, sampler = _sampler(model, rig, 16, 4.0)
    skin = np.zeros((2, 72, 96), np.uint8)
    skin[:, 20:40, 30:60] = 1
    edges = np.zeros_like(skin)
    sampler.sample(skin, edges, [(25, 15, 40), (25, 15, 40)], np.ones(2))
    assert np.all(obj.observation_tiles()[1] == 4.0)
    s = obj.observation_tiles()[0]
    assert s[0].sum() > 0 and obj.obs.view_stats.to_numpy()[:, 0][0] == s[0].sum()
    sampler.sample(skin, edges, [(500, 500, 30), (-200, 10, 30)], np.zeros(2))  # boxes off the image
    assert obj.observation_tiles()[0].sum() == 0 and np.all(obj.observation_tiles()[1] == 4.0)


def test_sampler_rejects_bad_input(cpu, model):
    rig = _rig()
    obj, sampler = _sampler(model, rig, 16, 4.0)
    good = np.zeros((2, 72, 96), np.uint8)
    with pytest.raises(ValueError, match="skin maps must be a uint8 array of shape"):
        sampler.sample(good[:, :50], good, [(0, 0, 10)] * 2, np.ones(2))
    with pytest.raises(ValueError, match="edges maps must be a uint8"):
        sampler.sample(good, good.astype(np.float32), [(0, 0, 10)] * 2, np.ones(2))
    with pytest.raises(ValueError, match="expected 2 boxes"):
        sampler.sample(good, good, [(0, 0, 10)], np.ones(2))
    with pytest.raises(ValueError, match="view 1: box must be finite"):
        sampler.sample(good, good, [(0, 0, 10), (np.nan, 0, 10)], np.ones(2))
    with pytest.raises(ValueError, match="view_weight must be 2 finite"):
        sampler.sample(good, good, [(0, 0, 10)] * 2, np.ones(3))
    with pytest.raises(ValueError, match="expected 2 cameras"):
        TileSampler(obj, [rig[0]])


def test_sampler_sets_the_tile_cameras(arch, model):
    """The renderer's views after sample() are those set_views() uploads for the zoomed cameras,
    also after someone else changed the renderer's views in between."""
    rig = _rig()
    obj, sampler = _sampler(model, rig, 16, 4.0)
    r = obj.renderer
    maps = np.zeros((2, 72, 96), np.uint8)
    boxes = [(10.5, -3.25, 50.0), (20.0, 5.0, 33.3)]

    def views():
        return r.views.view_from_world.to_numpy(), r.views.intrinsics.to_numpy()

    for other in (None, [c.zoom((0, 0, 40), 16) for c in reversed(list(rig))]):
        if other is not None:
            r.set_views([type(c)(c.name, c.width, c.height, c.K, rig[0].R, rig[0].t) for c in other])
        zoomed = sampler.sample(maps, maps, boxes, np.ones(2))
        got = views()
        assert r.cameras is zoomed and [c.width for c in zoomed] == [16, 16]
        r.set_views(zoomed)
        for a, b in zip(got, views()):
            np.testing.assert_array_equal(a, b)
