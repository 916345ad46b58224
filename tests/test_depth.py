"""Depth views (docs/design.md, "Depth views"): tiles, the BMVC 2011 objective and recombination
against their numpy references, the hand mask, the synthetic sensor, and tracking from RGB-D."""
from dataclasses import replace

import numpy as np
import pytest

from taichand import pose as P
from taichand.buffers import KIND_DEPTH, KIND_RGB, V_HAND_DEPTH, V_KIND
from taichand.camera import CameraRig
from taichand.cues import (AUTO_HAND_AREA, AUTO_SKIN_SHARE, DepthSettings, edge_map, hand_mask, measured_pixels,
                           nearest_blob, nearest_surface, roi_box, skin_misses_hand)
from taichand.metrics import summarize
from taichand.objective import Objective, ObjectiveSettings
from taichand.pso import Swarm
from taichand.recombine import FingerRecombination
from taichand.render import TileRenderer
from taichand.synth import DepthSensor, SceneRenderer, SyntheticSequence, default_rig, z_along_axis
from taichand.tiles import TileSampler, stack_maps
from taichand.tracker import Tracker, TrackerSettings

from .conftest import sample_poses
from .reference.objective_ref import hand_bins, objective as objective_ref, part_sums as part_sums_ref, wrist_planes
from .reference.recombine_ref import propose as propose_ref
from .reference.tiles_ref import depth_tile, tiles as tiles_ref


def _scene(model, rig, pose, rng, forearm=None):
    """Observations of ``pose`` with sensor depth in view 1 (view 0 colour only); ``forearm``:
    a :class:`taichand.synth.Forearm` in the scene."""
    scene = SceneRenderer(model, rig, forearm=forearm)
    obs = scene.observations(pose)
    z = DepthSensor().measure(scene.last_z[1], rng).astype(np.float32)
    return obs, z


@pytest.mark.parametrize("depth_view_edges", [0.0, 1.0])
def test_depth_tiles_match_reference(arch, model, depth_view_edges):
    """Nearest-sample depth tiles, the hand-with-depth sums and view kinds, boxes inside and off
    the image; the colour view's tile stays 0 and its kind RGB. The depth view's distance tile
    is the reference's where its D keeps the edge term, else all at the clamp (not computed)."""
    rng = np.random.default_rng(3)
    rig = CameraRig.ring(2, width=96, height=72)
    tile = 20
    r = TileRenderer(model, 1, 2, tile)
    obj = Objective(r, ObjectiveSettings(depth_view_edges=depth_view_edges))
    sampler = TileSampler(obj, list(rig))
    for pose in sample_poses(rng, 2):
        obs, z = _scene(model, rig, pose, rng)
        depth = np.zeros((2, 72, 96), np.float32)
        depth[1] = z
        pts = model.surface_points(pose)
        for shift in (0, 15, -400):
            boxes = [(b[0] + shift, b[1], b[2]) for b in (roi_box(c, pts, 0.15) for c in rig)]
            sampler.sample(stack_maps([o.skin for o in obs], (72, 96)), stack_maps([o.edges for o in obs], (72, 96)),
                           boxes, np.ones(2), depth, np.array([False, True]))
            got = obj.observed_depth_tiles()
            skin = obj.observation_tiles()[0]
            stats = obj.obs.view_stats.to_numpy()
            np.testing.assert_array_equal(got[1], depth_tile(z, boxes[1], tile))
            assert np.all(got[0] == 0)
            assert list(stats[:, V_KIND]) == [KIND_RGB, KIND_DEPTH]
            assert stats[1, V_HAND_DEPTH] == ((skin[1] > 0.5) & (got[1] > 0)).sum()
            np.testing.assert_array_equal(obj.obs.hand_bins.to_numpy(), hand_bins(skin, got).astype(np.float32))
            assert stats[0, V_HAND_DEPTH] == 0
            s_ref, d_ref = tiles_ref(obs[1].skin, obs[1].edges, boxes[1], tile, 5.0)
            assert (skin[1] != s_ref).sum() <= 1
            dist = obj.observation_tiles()[1]
            if depth_view_edges > 0:
                np.testing.assert_allclose(dist[1], d_ref, atol=1e-3)
            else:
                assert np.all(dist[1] == 5.0)
            _, d0_ref = tiles_ref(obs[0].skin, obs[0].edges, boxes[0], tile, 5.0)
            np.testing.assert_allclose(dist[0], d0_ref, atol=1e-3)  # a colour view's always
            if shift == 0:
                assert stats[1, V_HAND_DEPTH] > 20  # the hand was in the tile, with depth


@pytest.mark.parametrize("depth_view_edges,forearm_cut,occlusion", [(0.0, False, 0.0), (1.0, False, 0.0), (0.0, True, 0.0),
                                                                    (1.0, True, 0.0), (0.0, True, 20.0), (1.0, True, 20.0)])
def test_depth_objective_and_recombination_match_reference(arch, model, depth_view_edges, forearm_cut, occlusion):
    """The fused evaluation on a mixed rig (view 0 colour, view 1 depth) against the per-pixel
    numpy objective, the part sums against theirs, and the recombination proposal against the
    numpy greedy search on the same sums; with ``forearm_cut``, each pose's own wrist plane
    cutting view 1's observed hand, which then shows an arm (the proposal keeps its base
    particle's cut); with ``occlusion`` (ObjectiveSettings.occlusion_margin_mm), the hand turned
    away from view 1 so that the arm hides its palm there, and the pixels behind the arm drop out."""
    from taichand.synth import Forearm

    rng = np.random.default_rng(5)
    true = sample_poses(rng, 1)[0]
    rig = CameraRig.ring(2, width=160, height=120)
    if occlusion:  # the fingers point away from camera 1, 15 degrees off its axis: the arm hides the palm
        away = rig[1].R[2] + 0.27 * rig[1].R[0]
        y = away / np.linalg.norm(away)
        zh = np.cross(y, rig[1].R[1])
        zh /= np.linalg.norm(zh)
        true[3:7] = P.matrix_to_quat(np.stack([np.cross(y, zh), y, zh], axis=1))
    obs, z = _scene(model, rig, true, rng, Forearm() if forearm_cut else None)
    tile, P_ = 24, 6
    settings = ObjectiveSettings(part_sums=True, depth_view_edges=depth_view_edges, forearm_cut=forearm_cut,
                                 occlusion_margin_mm=occlusion)
    r = TileRenderer(model, P_, 2, tile)
    obj = Objective(r, settings)
    sampler = TileSampler(obj, list(rig))
    pts = model.surface_points(true)
    boxes = [roi_box(c, pts, 0.15) for c in rig]
    depth = np.stack([np.zeros_like(z), z])
    sampler.sample(stack_maps([o.skin for o in obs], (120, 160)), stack_maps([o.edges for o in obs], (120, 160)),
                   boxes, np.ones(2), depth, np.array([False, True]))
    swarm = Swarm(P_, 27, *model_bounds(), positions=r.kin.poses)
    poses = sample_poses(rng, P_, centre=true, sigma_scale=1.5)
    r.set_poses(poses)
    obj.evaluate()
    r.render()  # the full atlas: evaluate() leaves a fused depth view's normals and empty bins unwritten
    buf = r.to_numpy()
    skin, dist = obj.observation_tiles()
    obs_depth = obj.observed_depth_tiles().astype(np.float64)
    obs_depth[0] = np.nan  # the colour view
    planes = wrist_planes(model, poses, r.cameras, settings.forearm_margin_mm) if forearm_cut else None
    E_ref, sums_ref = objective_ref(buf.primitive, buf.normal, buf.depth, skin, dist, poses, settings, obs_depth=obs_depth,
                                    cameras=r.cameras, planes=planes)
    assert sums_ref[:, 1, 6].min() > 30 and sums_ref[:, 1, 4].max() > 0  # depth compared in view 1
    if occlusion:  # pixels behind the arm count as not rendered: fewer than the poses render
        hidden = sums_ref[:, 1, 0] - (buf.primitive[:, 1] >= 0).sum(axis=(1, 2))
        assert (hidden < 0).sum() >= 3 and hidden.min() < -10, hidden
    if forearm_cut:  # the perturbed poses' wrists cut into the observed hand, each its own amount
        assert sums_ref[:, 1, 7].min() < skin[1].sum() and len(set(sums_ref[:, 1, 7])) > 2
    np.testing.assert_allclose(obj.result.sums.to_numpy(), sums_ref, rtol=1e-4, atol=2e-2)
    np.testing.assert_allclose(obj.scores(), E_ref, rtol=1e-4)
    parts = part_sums_ref(buf.primitive, buf.normal, buf.depth, skin, dist, model.primitive_part, settings, obs_depth,
                          r.cameras, planes)
    np.testing.assert_allclose(obj.result.part_sums.to_numpy(), parts, rtol=1e-4, atol=2e-2)

    rec = FingerRecombination(obj, swarm)
    rec.propose()
    stats = obj.obs.view_stats.to_numpy()
    prop, choice, value = propose_ref(poses, obj.scores(), obj.result.part_sums.to_numpy(), sums_ref[:, :, 7], stats[:, 1],
                                      settings, kinds=stats[:, V_KIND], hand_depth=sums_ref[:, :, 8])
    np.testing.assert_array_equal(rec.choice, choice)
    np.testing.assert_allclose(rec.predicted, value, rtol=1e-4)


def model_bounds():
    return P.LOWER, P.UPPER


def test_true_depth_scores_best(arch, model):
    """With depth, the true pose beats poses a few mm deeper or nearer along the camera's axis,
    which a single colour view cannot tell apart (its silhouette barely changes)."""
    rng = np.random.default_rng(8)
    true = sample_poses(rng, 1)[0]
    rig = CameraRig.ring(1, width=160, height=120)
    scene = SceneRenderer(model, rig)
    obs = scene.observations(true)
    z = DepthSensor(noise_scale=0.0).measure(scene.last_z[0], rng).astype(np.float32)
    r = TileRenderer(model, 5, 1, 32)
    obj = Objective(r, ObjectiveSettings())
    sampler = TileSampler(obj, list(rig))
    box = roi_box(rig[0], model.surface_points(true), 0.3)
    poses = np.repeat(true[None], 5, axis=0)
    axis = rig[0].R[2]  # the optical axis in world
    for k, dz in enumerate((0.0, -20.0, 20.0, -40.0, 40.0)):
        poses[k, :3] += dz * axis
    r.set_poses(poses)
    maps = [stack_maps([o.skin for o in obs], (120, 160)), stack_maps([o.edges for o in obs], (120, 160))]
    sampler.sample(*maps, [box], np.ones(1), z[None], np.array([True]))
    obj.evaluate()
    E_depth = obj.scores()
    assert np.argmin(E_depth) == 0 and E_depth[1:].min() > E_depth[0] + 5.0
    sampler.sample(*maps, [box], np.ones(1))  # colour only: the same poses are much closer in E
    obj.evaluate()
    E_rgb = obj.scores()
    assert (E_depth[1:] - E_depth[0]).min() > 3 * (E_rgb[1:] - E_rgb[0]).min()


def test_hand_mask_band_holes_and_forearm():
    cam = CameraRig.ring(1, width=40, height=30)[0]
    skin = np.ones((30, 40), np.uint8)
    depth = np.full((30, 40), 600.0, np.float32)
    depth[:, :5] = 1500.0  # a wall: skin-coloured but far
    depth[10, 10] = 0.0  # a hole: stays hand
    m = hand_mask(skin, depth, (500.0, 700.0))
    assert m[:, :5].sum() == 0 and m[10, 10] == 1 and m[:, 5:].all()
    # The forearm: in the camera frame the wrist at the image centre, fingers towards +x.
    z = 600.0
    wrist_cam = np.array([0.0, 0.0, z])
    wrist = cam.R.T @ (wrist_cam - cam.t)
    axis = cam.R.T @ np.array([1.0, 0.0, 0.0])
    m = hand_mask(skin, np.full((30, 40), z, np.float32), (500.0, 700.0), cam, wrist, axis, forearm_margin_mm=20.0)
    x_mm = (np.arange(40) - cam.K[0, 2]) / cam.K[0, 0] * z
    np.testing.assert_array_equal(m[0], (x_mm >= -20.0).astype(np.uint8))
    assert 0 < m.sum() < m.size
    # Within a region only (the tracker's ROI): the same mask there, the forearm cut included
    # (pixel coordinates keep their frame origin), and 0 outside.
    r = hand_mask(skin, np.full((30, 40), z, np.float32), (500.0, 700.0), cam, wrist, axis, forearm_margin_mm=20.0,
                  region=(6, 3, 31, 25))
    np.testing.assert_array_equal(r[3:25, 6:31], m[3:25, 6:31])
    assert r.sum() == r[3:25, 6:31].sum() and 0 < r.sum() < m.sum()
    assert hand_mask(skin, depth, (500.0, 700.0), region=(10, 10, 10, 20)).sum() == 0  # an empty region
    stacked = np.zeros((2, 30, 40), np.uint8)  # written in place into a view, as the tracker does
    hand_mask(skin, np.full((30, 40), z, np.float32), (500.0, 700.0), cam, wrist, axis, forearm_margin_mm=20.0,
              region=(6, 3, 31, 25), out=stacked[1])
    np.testing.assert_array_equal(stacked[1], r)
    assert stacked[0].sum() == 0
    with pytest.raises(ValueError, match="out must be"):
        hand_mask(skin, depth, (500.0, 700.0), out=np.zeros((30, 40), np.float32))


def test_segmenting_by_depth_alone():
    """DepthSettings.segment = "depth": the nearest surface (flying pixels in front do not set
    it, the wall behind is not in it), and the hand mask from the measured pixels in the band
    closed by a 3 x 3 cross (a one-pixel dropout inside and a one-pixel gap filled), not a dropout on the
    wall nor a ring of them along the hand's border."""
    depth = np.full((30, 40), 900.0, np.float32)  # the wall
    depth[8:22, 10:30] = 600.0  # the hand
    depth[0, 0:5] = 200.0  # five flying pixels far in front
    depth[15, 20] = 0.0  # a dropout inside the hand
    depth[3, 35] = 0.0  # and one on the wall
    near = nearest_surface(depth, 150.0, min_pixels=10)
    assert near[8:22, 10:30].sum() == 14 * 20 - 1 and near.sum() == 14 * 20 - 1 + 5
    assert nearest_surface(depth, 150.0, min_pixels=2).sum() == 5  # too few pixels asked: the specks win
    assert nearest_surface(np.zeros((30, 40), np.float32), 150.0).sum() == 0
    depth[8:22, 15] = 900.0  # the wall seen through a one-pixel gap between two fingers
    depth[8:22, 30:32] = 0.0  # dropouts along the hand's right border, two pixels wide
    skin = measured_pixels(depth)
    m = hand_mask(skin, depth, (550.0, 650.0), close_holes=True)
    assert m[15, 20] == 1 and m[3, 35] == 0  # the hole in the hand is hand, the one in the wall is not
    assert m[9:21, 15].all() and m[8:22, 30:32].sum() == 0  # a one-pixel gap closed (but its ends); a ring is not
    assert m.sum() == 14 * 20 - 2
    assert hand_mask(skin, depth, (550.0, 650.0))[15, 20] == 0  # without: no measurement, no skin
    eroded = hand_mask(skin, depth, (550.0, 650.0), close_holes=True, erode_px=1)
    assert eroded.sum() < m.sum() and not (eroded & ~m).any()  # the closed mask less its border
    assert eroded[9:21, 11:29].sum() == eroded.sum() and eroded[12:18, 16:29].all()
    with pytest.raises(ValueError, match="segment"):
        DepthSettings(segment="colour")
    assert DepthSettings().band_mm == 60.0 and DepthSettings(segment="depth").band_mm == 20.0
    assert DepthSettings(segment="depth", band_margin_mm=35).band_mm == 35.0
    assert DepthSettings().segment == "auto" and DepthSettings().band_for(True) == 20.0
    with pytest.raises(ValueError, match="depth_erode_px"):
        DepthSettings(depth_erode_px=-1)
    with pytest.raises(ValueError, match="band_margin_mm"):
        DepthSettings(band_margin_mm=-1.0)


def test_skin_misses_hand_only_where_depth_shows_a_hand_sized_surface():
    """segment = "auto"'s test (cues.skin_misses_hand): on the nearest surface's largest blob, True
    when skin covers less than AUTO_SKIN_SHARE of it, False from there up; None (no verdict) when that blob
    is not of a hand's area: a wall filling the view, a speck, nothing measured. Areas in mm^2
    at the blob's depth: a 40 x 60 px blob at 600 mm through f = 300 px is 40 * 60 * 4 = 9,600."""
    from taichand.camera import Camera

    cam = Camera("c", 160, 120, np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]]), np.eye(3), np.zeros(3))
    hand_area = 9600.0
    depth = np.full((120, 160), 900.0, np.float32)
    depth[30:90, 60:100] = 600.0
    skin = np.zeros((120, 160), np.uint8)
    assert skin_misses_hand(skin, depth, cam, hand_area, 150.0) is True
    cols = int(np.ceil(AUTO_SKIN_SHARE * 40))  # the blob is 40 columns wide
    skin[30:90, 60:60 + cols] = 1  # the share's worth of the blob
    assert skin_misses_hand(skin, depth, cam, hand_area, 150.0) is False
    skin[30:90, 60 + cols - 1] = 0  # one column less
    assert skin_misses_hand(skin, depth, cam, hand_area, 150.0) is True
    lo, hi = AUTO_HAND_AREA
    assert skin_misses_hand(skin, depth, cam, hand_area / (hi * 1.01), 150.0) is None  # far larger than a hand
    assert skin_misses_hand(skin, depth, cam, hand_area / (lo * 0.99), 150.0) is None  # a speck for this hand
    wall = np.full((120, 160), 900.0, np.float32)
    assert skin_misses_hand(skin, wall, cam, hand_area, 150.0) is None  # 153,600 px at 900 mm: 138x the hand
    assert skin_misses_hand(skin, np.zeros((120, 160), np.float32), cam, hand_area, 150.0) is None
    # A wall leaning back whose top rows reach into the band, in a patch larger than the hand:
    # the nearest blob is still the hand (the largest was the wall, and skin "missed" it).
    tilted = depth.copy()
    tilted[:20] = 700.0  # 3,200 px against the hand's 2,400
    assert (nearest_blob(tilted, 150.0) > 0).sum() == 60 * 40 and skin_misses_hand(skin, tilted, cam, hand_area, 150.0)
    skin[30:90, 60:100] = 1
    assert skin_misses_hand(skin, tilted, cam, hand_area, 150.0) is False


def test_tracking_one_rgbd_view_by_depth_alone(cpu, model, rgbd_clip):
    """The clip of the test above with every skin map empty (a glove, or lighting the skin
    model misses): tracked by skin, every frame is lost (nothing is hand); by depth alone it
    tracks. Measured over seeds 0-2 (24 x 12, true first pose): by depth 1.57 / 1.50 / 2.70 mm
    with or without the skin maps (by skin, with them: 1.50 / 1.95 / 1.49); bound 4.5 mm as
    above (about 3x seed 0's, the seed run here). From no first pose, by depth alone: position
    3.8 / 3.2 / 6.8 mm off on frame 0, error on frame 3 5.1 / 6.3 / 14.5 mm; bounds as in the
    automatic initialization test (30 and 20 mm)."""
    seq, frames = rgbd_clip
    blind = [[o._replace(skin=np.zeros_like(o.skin)) for o in f] for f in frames]
    truth = model.reference_points(seq.poses[:12])
    s = TrackerSettings(particles=24, generations=12, seed=0, depth=DepthSettings(segment="skin"))
    by_skin = Tracker(model, seq.rig, s, init_pose=seq.poses[0])
    assert all(by_skin.step(o).status == "lost" for o in blind[:3])
    s = replace(s, depth=DepthSettings(segment="depth"))
    tr = Tracker(model, seq.rig, s, init_pose=seq.poses[0])
    est = [tr.step(o) for o in blind]
    err = summarize(np.array([e.reference_points for e in est]), truth)
    assert all(e.status == "tracking" for e in est)
    assert err.mean_mm < 4.5, err.per_frame_mm
    assert tr.last_observations[0].skin.sum() > 0.5 * tr.last_observations[0].skin.size  # the measured pixels
    # The default, "auto", finds on the first frame that the skin misses the hand the depth
    # shows, and from there segments by depth alone: the same run, pose for pose.
    auto = Tracker(model, seq.rig, replace(s, depth=DepthSettings()), init_pose=seq.poses[0])
    assert not auto.by_depth
    for o, e in zip(blind[:4], est):
        np.testing.assert_array_equal(auto.step(o).pose, e.pose)
    assert auto.by_depth
    s = replace(s, init_particles=48, init_generations=20, init_restarts=2)
    tr = Tracker(model, seq.rig, s)
    est = [tr.step(o) for o in blind[:4]]
    assert est[0].status == "initialized"
    assert np.linalg.norm(est[0].pose[:3] - seq.poses[0, :3]) < 30.0
    err = summarize(np.array([e.reference_points for e in est]), truth[:4])
    assert err.per_frame_mm[-1] < 20.0, err.per_frame_mm


def test_depth_sensor_model():
    rng = np.random.default_rng(0)
    flat = lambda z: np.full((200, 200), z, np.float64)
    s = DepthSensor(random_dropout=0.0, wall_mm=0.0)
    near, far = s.measure(flat(500.0), rng), s.measure(flat(2000.0), rng)
    assert near.dtype == np.uint16
    ratio = far[far > 0].astype(float).std() / max(near[near > 0].astype(float).std(), 1e-9)
    assert 8.0 < ratio < 25.0  # sigma ~ z^2: 16x from 0.5 to 2 m (quantization blurs the near one)
    assert abs(far[far > 0].mean() - 2000.0) < 1.0
    clean = DepthSensor(noise_scale=0.0).measure(flat(700.4), rng)
    assert np.all(clean == 700)  # 1 mm steps, no noise, no holes
    hand = np.full((60, 60), np.inf)
    hand[20:40, 20:40] = 600.0
    out = DepthSensor(random_dropout=0.0).measure(hand, rng)
    assert np.all(out[:10, :10] > 800)  # the wall behind the hand
    border = np.zeros((60, 60), bool)
    border[19:41, 19:41] = True
    border[21:39, 21:39] = False
    assert 0.3 < (out[border] == 0).mean() < 0.9 and (out[25:35, 25:35] > 0).all()
    holes = DepthSensor(random_dropout=0.05, border_dropout=0.0).measure(flat(800.0), rng)
    assert 0.02 < (holes == 0).mean() < 0.08


def test_registration_offset_finds_how_far_the_depth_lies_off():
    """cues.registration_offset on the sensor model's depth moved by DepthSensor.shift_px: the
    offset found is the shift (right, down), the overlap moved back better than as is, and
    moving the depth back by it (cues.shift_map) gives the registered map's overlap; registered
    depth gives (0, 0) with nothing to gain; no skin blob, None."""
    from taichand.cues import registration_offset, shift_map

    hand = np.full((80, 100), np.inf)
    hand[20:60, 30:50] = 600.0
    hand[35:45, 50:80] = 610.0  # a finger to the right
    skin = np.isfinite(hand).astype(np.uint8)
    clean = dict(noise_scale=0.0, wall_mm=250.0)
    rng = np.random.default_rng(0)
    assert registration_offset(skin, DepthSensor(**clean).measure(hand, rng))[:3] == (0, 0, 1.0)
    off = DepthSensor(shift_px=(3, -2), **clean).measure(hand, rng)
    dx, dy, as_is, best = registration_offset(skin, off)
    assert (dx, dy) == (3, -2) and best == 1.0 > as_is
    assert registration_offset(skin, shift_map(off, -dx, -dy))[:2] == (0, 0)
    assert registration_offset(np.zeros_like(skin), off) is None


def test_depth_sensor_artefacts():
    """The real-sensor artefacts, off by default: edge fattening grows the nearer side of a jump
    by its pixels (the hand's square 2 px wider each way, the wall untouched beyond), flying
    pixels lie between the two sides and only beside the jump, a shift moves the map by whole
    pixels and leaves the uncovered border unmeasured; bad values name their field."""
    rng = np.random.default_rng(1)
    hand = np.full((60, 60), np.inf)
    hand[20:40, 20:40] = 600.0
    clean = dict(noise_scale=0.0, wall_mm=200.0, wall_slope=0.0)
    base = DepthSensor(**clean).measure(hand, rng)
    assert (base[20:40, 20:40] == 600).all() and (base[base != 600] == 800).all()
    fat = DepthSensor(fattening_px=2, **clean).measure(hand, rng)
    assert (fat[18:42, 18:42] == 600).all() and (fat == 600).sum() == 24 * 24
    fly = DepthSensor(flying=1.0, **clean).measure(hand, rng)
    moved = fly != base
    assert moved.sum() > 0.5 * (22 * 22 - 18 * 18)  # most of the pixels beside the square's edge
    ring = np.zeros((60, 60), bool)
    ring[19:41, 19:41] = True
    ring[21:39, 21:39] = False
    assert not (moved & ~ring).any() and ((fly[moved] >= 600) & (fly[moved] <= 800)).all()
    shifted = DepthSensor(shift_px=(3, -2), **clean).measure(hand, rng)
    np.testing.assert_array_equal(shifted[:-2, 3:], base[2:, :-3])
    assert (shifted[:, :3] == 0).all() and (shifted[-2:] == 0).all()
    for bad, name in (({"fattening_px": -1}, "fattening_px"), ({"fattening_px": 1.5}, "fattening_px"),
                      ({"flying": 1.5}, "flying"), ({"shift_px": (1,)}, "shift_px"), ({"shift_px": (0.5, 0)}, "shift_px")):
        with pytest.raises(ValueError, match=name):
            DepthSensor(**bad)


@pytest.fixture(scope="module")
def rgbd_clip(cpu, model):
    seq = SyntheticSequence(model, default_rig(1), num_frames=12, depth=DepthSensor())
    return seq, [seq.frame(n).observations for n in range(12)]


def test_part_pixels_in_a_depth_view(model, rgbd_clip):
    """Estimate.part_pixels where the view has depth (whose fused cast leaves the tracker's own
    atlas unshaded): the counts of the estimate rendered afresh on the frame's tile camera, by
    part (on the ring's camera 0 at apps.track's tile 64, frame 0, measured: the palm 224 tile
    pixels, the thumb 0, behind the palm, the fingers 30-67)."""
    from taichand.render import TileRenderer

    seq, frames = rgbd_clip
    tr = Tracker(model, seq.rig, TrackerSettings(particles=16, generations=5, tile=32), init_pose=seq.poses[0])
    e = tr.step(frames[0])
    r = TileRenderer(model, 1, 1, 32)
    r.set_views(tr.observation_tiles().cameras)
    r.set_poses(e.pose[None])
    r.render()
    prim = r.to_numpy().primitive[0]
    expected = [int(np.isin(prim, np.flatnonzero(model.primitive_part == k)).sum()) for k in range(6)]
    assert e.part_pixels.tolist() == expected
    assert expected[0] > 0 and sum(expected) > 100, expected


def test_no_finger_prior_while_the_starts_are_judged(model, rgbd_clip, monkeypatch):
    """The prior pulls toward the last estimate, per seeing depth view; a (re)initializing
    frame's candidates have none (measured: pulled toward each candidate's own start, the judge
    chose a hand turned over, 81.7 mm over the run against 6.95 without)."""
    seq, frames = rgbd_clip
    t = Tracker(model, seq.rig, TrackerSettings(particles=24, generations=12, tile=40, init_particles=64,
                                                init_generations=25, init_restarts=2, finger_prior=0.1))
    weights = []
    monkeypatch.setattr(t.engine.objective, "set_prior", lambda a, w: weights.append(w))
    t.step(frames[0])
    n_first = len(weights)
    t.step(frames[1])
    assert n_first >= 2 and set(weights[:n_first]) == {0.0}
    assert weights[n_first:] == [pytest.approx(0.1)]  # one depth view


def test_tracking_one_rgbd_view(cpu, model, rgbd_clip):
    """One RGB-D camera, true first pose, a short excerpt at a small budget: measured 1.50 /
    3.29 / 2.20 mm over seeds 0-2 (commit 926f0c6; with hold_tolerance=-1, no fingers held,
    2.67 / 5.47 / 3.82; the same clip without its depth, before the hold: 8.85 / 6.29 / 11.82 mm);
    bound 4.5 mm (3x seed 0's, the seed run here)."""
    seq, frames = rgbd_clip
    tr = Tracker(model, seq.rig, TrackerSettings(particles=24, generations=12, seed=0), init_pose=seq.poses[0])
    est = [tr.step(o) for o in frames]
    s = summarize(np.array([e.reference_points for e in est]), model.reference_points(seq.poses[:12]))
    assert all(e.status == "tracking" for e in est)
    assert s.mean_mm < 4.5, s.per_frame_mm
    # The default segmentation ("auto") found the skin-coloured hand by skin: as "skin", pose for pose.
    assert not tr.by_depth
    by_skin = Tracker(model, seq.rig, TrackerSettings(particles=24, generations=12, seed=0,
                                                      depth=DepthSettings(segment="skin")), init_pose=seq.poses[0])
    for o, e in zip(frames[:3], est):
        np.testing.assert_array_equal(by_skin.step(o).pose, e.pose)


def test_automatic_initialization_from_one_rgbd_view(cpu, model, rgbd_clip):
    """No first pose: the position comes from the skin blob's measured depth; the wide search
    then lands near the truth. Measured over seeds 0-2: position 2.7 / 8.0 / 7.1 mm off on frame
    0, error on frame 3 8.3 / 13.4 / 7.3 mm; bounds 30 mm and 20 mm (seed 0 runs here)."""
    seq, frames = rgbd_clip
    s = TrackerSettings(particles=24, generations=12, init_particles=48, init_generations=20, init_restarts=2, seed=0)
    tr = Tracker(model, seq.rig, s)
    est = [tr.step(o) for o in frames[:4]]
    assert est[0].status == "initialized"
    err = summarize(np.array([e.reference_points for e in est]), model.reference_points(seq.poses[:4]))
    assert np.linalg.norm(est[0].pose[:3] - seq.poses[0, :3]) < 30.0
    assert err.per_frame_mm[-1] < 20.0, err.per_frame_mm


@pytest.mark.parametrize("shift", [(3000.0, 0.0, 0.0), (0.0, 0.0, -2000.0)], ids=["beside", "behind_the_camera"])
def test_an_estimate_that_left_the_hand_is_lost(cpu, model, rgbd_clip, shift):
    """Started 2 m beside the hand (clipped to the position bounds), or behind the camera, where
    no view sees it: before TrackerSettings.lost_min_hand it scored E 20 per view (below
    lost_score) or 0 (no seeing view) and reported tracking on every frame, 2 m off. Now the
    third frame is lost and the fourth re-initializes onto the hand (its palm centre measured
    42.6 mm off at this small budget, bound 100 mm)."""
    seq, frames = rgbd_clip
    start = seq.poses[0].copy()
    start[:3] += shift
    s = TrackerSettings(particles=16, generations=5, seed=0, init_particles=32, init_generations=8, init_restarts=1)
    tr = Tracker(model, seq.rig, s, init_pose=start)
    est = [tr.step(o) for o in frames[:4]]
    assert [e.status for e in est] == ["tracking", "tracking", "lost", "reinitialized"]
    assert np.linalg.norm(est[1].pose[:3] - seq.poses[1, :3]) > 1000.0
    assert np.linalg.norm(est[3].pose[:3] - seq.poses[3, :3]) < 100.0


def test_overlap_is_the_share_of_the_rendered_hand_on_observed_hand(cpu, model, rgbd_clip):
    """Tracker._overlap, on the tiles of a frame tracked from the truth: the truth puts nearly all
    its rendered pixels on the observed hand (measured 0.92-0.98 on tracked frames, the capsule
    hand included); the same pose moved 90 mm along the image's y axis, across the hand seen
    edge-on, almost none (measured 0.00). A frame whose estimate puts under lost_min_overlap of its pixels on the
    hand is bad (three in a row: lost), and a (re)initialization that does is lost at once and
    searches again on the next frame."""
    seq, frames = rgbd_clip
    s = TrackerSettings(particles=16, generations=5, seed=0, init_particles=32, init_generations=8, init_restarts=1)
    tr = Tracker(model, seq.rig, s, init_pose=seq.poses[0])
    tr.step(frames[0])
    assert tr._overlap(seq.poses[0]) > 0.9
    beside = seq.poses[0].copy()
    beside[:3] += 90.0 * seq.rig[0].R[1]  # along the image's y axis
    assert tr._overlap(beside) < 0.1
    # Wired into the loss test: with every estimate judged astray, the third frame is lost and the
    # re-initialization that follows is lost at once; without the test (0) all are tracking.
    statuses = {}
    for min_overlap in (0.25, 0.0):
        t = Tracker(model, seq.rig, replace(s, lost_min_overlap=min_overlap), init_pose=seq.poses[0])
        t._overlap = lambda pose: 0.0
        statuses[min_overlap] = [t.step(o).status for o in frames[:5]]
    assert statuses[0.25] == ["tracking", "tracking", "lost", "lost", "lost"], statuses
    assert statuses[0.0] == ["tracking"] * 5, statuses


def outline_share(model, cam, obs) -> float:
    """The share of the model's outline that the observation's largest skin blob covers at its
    median depth (what init_min_hand bounds)."""
    from taichand.cues import area_at_depth_mm2, depth_of_blob, largest_blob

    n, _, blob = largest_blob(obs.skin > 0)
    return area_at_depth_mm2(n, depth_of_blob(obs.depth, blob), cam) / model.outline_area_mm2()


def test_a_sliver_of_hand_does_not_start_the_search(cpu, model, rgbd_clip):
    """A depth view's blob covering under init_min_hand of the model's outline at its depth, or
    under init_edge_hand where it touches the image's border (a hand coming into view; measured:
    started from 90-650 pixels at the border the search put the hand 200-700 mm off, from 0.2-0.3
    of the outline 70-300 mm), starts nothing: the frame is lost until more of the hand shows.
    With those set to 0 the same blobs start the search."""
    seq, frames = rgbd_clip
    obs = frames[0][0]
    rows = np.nonzero(obs.skin.any(axis=1))[0]
    sliver = obs.skin.copy()
    sliver[rows[0] + max(2, len(rows) // 8):] = 0  # the top eighth of the hand's rows
    assert 30 < sliver.sum() < 0.3 * obs.skin.sum()
    s = TrackerSettings(particles=16, generations=5, seed=0, init_particles=32, init_generations=8, init_restarts=1)
    default = TrackerSettings()
    assert outline_share(model, seq.rig[0], obs._replace(skin=sliver)) < default.init_min_hand
    runs = {}
    for min_hand, min_overlap in ((default.init_min_hand, default.lost_min_overlap), (0.0, default.lost_min_overlap),
                                  (0.0, 0.0)):
        tr = Tracker(model, seq.rig, replace(s, init_min_hand=min_hand, lost_min_overlap=min_overlap,
                                             depth=DepthSettings(segment="skin")))
        est = tr.step([obs._replace(skin=sliver)])
        runs[min_hand, min_overlap] = (est.status, "initialize" in est.timings)
    # No search; searched, but the hand found explains too little of itself (lost_min_overlap);
    # with neither test, the sliver is taken for the hand.
    assert list(runs.values()) == [("lost", False), ("lost", True), ("initialized", True)], runs
    tr = Tracker(model, seq.rig, replace(s, depth=DepthSettings(segment="skin")))
    assert tr.step(frames[0]).status == "initialized"  # the whole hand starts it
    # Moved left until the image's border cuts off part of it, the hand starts nothing either
    # while the part left covers under init_edge_hand; with init_edge_hand = 0 it starts the search.
    from taichand.cues import shift_map

    cols = np.nonzero(obs.skin.any(axis=0))[0]
    dx = -(cols[0] + (cols[-1] - cols[0]) // 3)
    cut = obs._replace(skin=shift_map(obs.skin, dx, 0), depth=shift_map(obs.depth, dx, 0))
    assert cut.skin[:, 0].any() and default.init_min_hand < outline_share(model, seq.rig[0], cut) < default.init_edge_hand
    for edge_hand, searched in ((default.init_edge_hand, False), (0.0, True)):
        tr = Tracker(model, seq.rig, replace(s, init_edge_hand=edge_hand, depth=DepthSettings(segment="skin")))
        assert ("initialize" in tr.step([cut]).timings) == searched, edge_hand
    for name in ("lost_min_overlap", "init_min_hand", "init_edge_hand"):
        with pytest.raises(ValueError, match=name):
            TrackerSettings(**{name: 1.5})


def test_a_settled_segmentation_is_kept_at_reinitializations(cpu, model, rgbd_clip):
    """DepthSettings.segment = "auto" decides at the first frame and, until the choice has
    tracked SEGMENT_SETTLED_FRAMES good frames, at each re-initialization; after that it keeps it
    (measured: a hand leaving the view left a sliver whose nearest blob, reaching into the wall,
    was hand-sized with 5 % skin, and a re-initialization switched to depth alone and tracked the
    wall, over a metre off). A frame whose skin shows nothing of the hand its depth shows (a
    glove, say) at a re-initialization switches an unsettled tracker to depth alone, not a
    settled one."""
    from taichand.tracker import SEGMENT_SETTLED_FRAMES

    seq, frames = rgbd_clip
    glove = [frames[1][0]._replace(skin=np.zeros_like(frames[1][0].skin))]
    s = TrackerSettings(particles=8, generations=2, seed=0, init_particles=16, init_generations=4, init_restarts=1)
    for good, want in ((0, True), (SEGMENT_SETTLED_FRAMES, False)):
        tr = Tracker(model, seq.rig, s, init_pose=seq.poses[0])
        tr.step(frames[0])
        assert not tr.by_depth
        tr._segment_good, tr._bad = good, s.lost_frames  # lost: the next frame re-initializes
        tr.step(glove)
        assert tr.by_depth == want, good


def test_mirror_image_is_flipped_and_scores_worse(cpu, model, rgbd_clip):
    """TrackerSettings.init_flip's candidate: the pose turned 180 degrees about the palm's long
    axis keeps the wrist and the long axis, reverses the palm's normal and undoes itself; from
    one RGB-D view the objective tells it from the truth. Measured: E 1.25 true, 28.31 mirrored;
    asserted: the mirror at least 10 higher."""
    from taichand.tracker import flipped_about_long_axis

    seq, frames = rgbd_clip
    x = seq.poses[0]
    f = flipped_about_long_axis(x)
    (jx, jf) = model.joint_transforms(np.stack([x, f]))[:, 0, :3, :3]
    assert jx[:, 1] @ jf[:, 1] == pytest.approx(1.0) and jx[:, 2] @ jf[:, 2] == pytest.approx(-1.0)
    kx, kf = model.keypoints(x), model.keypoints(f)
    assert np.linalg.norm(kx[0] - kf[0]) < 1e-6 and np.linalg.norm(kx[4] - kf[4]) > 50.0  # wrist kept, thumb moved
    np.testing.assert_allclose(model.keypoints(flipped_about_long_axis(f)), kx, atol=1e-6)
    tr = Tracker(model, seq.rig, TrackerSettings(particles=8, generations=2), init_pose=x)
    tr.step(frames[0])
    e_true, e_mirror = tr.score_poses(np.stack([x, f]))
    assert e_mirror > e_true + 10.0, (e_true, e_mirror)


def test_flip_recheck_turns_a_turned_over_hand_back(cpu, model, rgbd_clip):
    """TrackerSettings.flip_recheck: on those multiframes after a search found the hand, the
    estimate is judged against its mirror image again. Started turned over (the truth's mirror,
    as if a search had just chosen it): with a recheck on the first multiframe after it, the
    estimate turns back (the palm's normal within 45 degrees of the truth's; measured about 2-10);
    without rechecks it stays turned over (more than 135 degrees off). The recheck comes on the
    multiframe numbered in flip_recheck after the search's, and where the mirror does not win
    the frame's pose is the one it would have been without the recheck."""
    from taichand.tracker import flipped_about_long_axis

    seq, frames = rgbd_clip
    s = TrackerSettings(particles=16, generations=6, seed=0)

    def back_axis_error(pose, truth):
        (a, b) = model.joint_transforms(np.stack([pose, truth]))[:, 0, :3, 2]
        return float(np.degrees(np.arccos(np.clip(a @ b, -1.0, 1.0))))

    errors, unpredicted = {}, []  # (frame, whether the run predicted no motion) of the recheck's tracker
    for recheck in ((1,), ()):
        tr = Tracker(model, seq.rig, replace(s, flip_recheck=recheck), init_pose=flipped_about_long_axis(seq.poses[0]))
        tr._since_search = 0  # as if the search of frame 0 had chosen this start
        run = tr._track_from_pose
        if recheck:
            tr._track_from_pose = lambda *a, **k: (unpredicted.append((tr.frame - 1, tr._previous is None)), run(*a, **k))[1]
        est = [tr.step(o) for o in frames[:3]]
        errors[recheck] = back_axis_error(est[-1].pose, seq.poses[2])
    assert errors[(1,)] < 45.0 and errors[()] > 135.0, errors
    # On the rechecked multiframe (the second) the mirror's runs predict no motion (the last
    # frame's was the un-mirrored hand's) and the usual run predicts as on any frame; the mirror won.
    passes = s.init_judge_passes
    assert [u for f, u in unpredicted if f == 1] == [True] * passes + [False, True], unpredicted
    calls = []
    tr = Tracker(model, seq.rig, replace(s, flip_recheck=(2,), init_particles=32, init_generations=8, init_restarts=1))
    original = tr._track_or_mirror
    tr._track_or_mirror = lambda run: (calls.append(tr.frame - 1), original(run))[1]
    est = [tr.step(o) for o in frames[:5]]
    assert est[0].status == "initialized" and calls == [3], calls  # frame 0 searched; frame 3 rechecked
    # Where the mirror does not win, the frame is tracked as without the recheck, pose for pose.
    plain = Tracker(model, seq.rig, replace(s, flip_recheck=(), init_particles=32, init_generations=8, init_restarts=1))
    for o, e in zip(frames[:5], est):
        np.testing.assert_array_equal(plain.step(o).pose, e.pose)
    with pytest.raises(ValueError, match="flip_recheck"):
        TrackerSettings(flip_recheck=(0,))


def test_thumb_recheck_brings_a_wrong_thumb_back(cpu, model, rgbd_clip):
    """TrackerSettings.thumb_recheck: after a frame's run, the estimate with its thumb redrawn at
    random is scored on the frame's tiles and the best, tracked on the frame, wins under
    thumb_margin of the estimate's E. Started with the thumb curled to its bounds (the truth's
    other 23 parameters): with 16 candidates the thumb tip is back on the first multiframe
    (measured 5.3 mm), without them it stays off (108 mm, 59 mm after four multiframes); bound
    15 mm against 40. Where no candidate wins, the frame's pose is the one it would have been."""

    seq, frames = rgbd_clip
    fs = P.finger_slice("thumb")
    start = seq.poses[0].copy()
    start[fs] = P.UPPER[fs]
    s = TrackerSettings(particles=16, generations=6, seed=0)
    errors, wins = {}, []
    for k in (16, 0):
        tr = Tracker(model, seq.rig, replace(s, thumb_recheck=k), init_pose=start)
        if k:
            original = tr._thumb_recheck
            tr._thumb_recheck = lambda *a: (lambda r: (wins.append(r[1]), r)[1])(original(*a))
        est = [tr.step(o) for o in frames[:4]]
        errors[k] = [float(np.linalg.norm(model.reference_points(e.pose)[0] - model.reference_points(seq.poses[n])[0]))
                     for n, e in enumerate(est)]
    assert max(errors[16]) < 15.0 and min(errors[0]) > 40.0, errors
    assert wins[0] and len(wins) == 4  # every tracked frame rechecked; the first one won
    # A recheck that does not win leaves the frame as it was, pose for pose.
    plain = Tracker(model, seq.rig, replace(s, thumb_recheck=0), init_pose=seq.poses[0])
    checked = Tracker(model, seq.rig, replace(s, thumb_recheck=16, thumb_margin=0.0), init_pose=seq.poses[0])
    for o in frames[:3]:
        np.testing.assert_array_equal(plain.step(o).pose, checked.step(o).pose)
    with pytest.raises(ValueError, match="thumb_recheck"):
        TrackerSettings(thumb_recheck=-1)


def test_depth_views_skip_canny_unless_their_D_reads_edges(cpu, model, rgbd_clip):
    """Tracker.observe computes no edge map for a depth view whose D leaves the edge term out
    (its distance tiles are never read: the default), and Canny's for a view without depth or
    when depth_view_edges > 0."""
    seq, _ = rgbd_clip
    rgb, depth = seq.scene.rgb(seq.poses[3])[0], seq.frame(3).observations[0].depth
    canny = edge_map(rgb)
    assert canny.sum() > 50  # the hand has edges to find
    small = dict(particles=8, generations=2)
    tr = Tracker(model, seq.rig, TrackerSettings(**small), init_pose=seq.poses[0])
    assert tr.observe(images=[rgb], depths=[depth])[0].edges.sum() == 0
    np.testing.assert_array_equal(tr.observe(images=[rgb])[0].edges, canny)
    keep = TrackerSettings(**small, objective=ObjectiveSettings(depth_view_edges=0.5))
    tr = Tracker(model, seq.rig, keep, init_pose=seq.poses[0])
    np.testing.assert_array_equal(tr.observe(images=[rgb], depths=[depth])[0].edges, canny)


def test_a_depth_map_without_measurements_is_a_colour_view(cpu, model, rgbd_clip):
    """A depth map that is all 0 (a sensor that dropped out) makes that frame's view a colour
    view, with Canny's edges, instead of a depth view whose hand is nowhere; tracked so, the hand
    stays found. A float map in metres is refused, naming the unit."""
    from taichand.cues import check_depth

    seq, _ = rgbd_clip
    rgb, depth = seq.scene.rgb(seq.poses[3])[0], seq.frame(3).observations[0].depth
    tr = Tracker(model, seq.rig, TrackerSettings(particles=8, generations=2), init_pose=seq.poses[3])
    o = tr.observe(images=[rgb], depths=[np.zeros(depth.shape, np.uint16)])[0]
    assert o.depth is None
    np.testing.assert_array_equal(o.edges, edge_map(rgb))
    assert tr.observe(images=[rgb], depths=[depth])[0].depth is not None
    est = tr.track(images=[rgb], depths=[np.zeros(depth.shape, np.uint16)])
    assert est.status == "tracking" and est.score is not None
    with pytest.raises(ValueError, match="millimetres; for metres multiply by 1000"):
        check_depth(depth / 1000.0, seq.rig[0])
    assert check_depth(depth.astype(np.float32), seq.rig[0]).max() == pytest.approx(float(depth.max()))


def test_forearm_cast_is_exact():
    """The synthetic forearm against its geometry: a camera 300 mm off the arm's side, looking
    along the thickness axis at a point 100 mm down the arm, sees its surface at 300 - t/2 along
    the central ray, with the normal facing it, and nothing beyond half the width."""
    from taichand.camera import Camera
    from taichand.hand import HandModel
    from taichand.pose import rest_pose
    from taichand.synth import Forearm

    arm = Forearm()
    kp = HandModel().keypoints(rest_pose()[None])[0]
    start, (across, along, thick) = arm.frame(kp)
    assert np.allclose([across @ along, across @ thick, along @ thick], 0, atol=1e-12)
    target = start + 100.0 * along
    cam = Camera.look_at("side", target + 300.0 * thick, target, 65, 65, 40.0, up=along)
    d, n = arm.cast(cam, kp)
    assert cam.project(target[None])[0] == pytest.approx([32.0, 32.0], abs=1e-9)
    assert d[32, 32] == pytest.approx(300.0 - arm.thickness_mm / 2, abs=1e-3)
    assert n[32, 32] == pytest.approx(thick, abs=1e-5)
    # across the image row through the centre the arm spans its width: rays beyond it miss
    half_px = cam.K[0, 0] * (arm.width_mm / 2) / 300.0
    row = np.isfinite(d[32])
    cols = np.nonzero(row)[0] - 32
    assert cols.min() >= -np.ceil(half_px) and cols.max() <= np.ceil(half_px) and row.sum() >= 2 * np.floor(half_px * 0.9)
    assert not np.isfinite(d[32, 0])


def test_depth_settings_forearm_cut_and_margins():
    from taichand.cues import DepthSettings

    assert DepthSettings().forearm_cut == "hypothesis" and DepthSettings().margin_mm == 0.0
    assert DepthSettings(forearm_cut="estimate").margin_mm == 25.0
    assert DepthSettings(forearm_cut="estimate", forearm_margin_mm=5).margin_mm == 5.0
    with pytest.raises(ValueError, match="forearm_cut must be one of hypothesis, estimate, off"):
        DepthSettings(forearm_cut="arm")
    with pytest.raises(ValueError, match="forearm_margin_mm"):
        DepthSettings(forearm_margin_mm=-1.0)


def test_forearm_bends_at_the_wrist(model):
    """Forearm's flexion and deviation turn its axis by those angles about the palm's width axis
    and normal, to the side each names, the palm's axis unchanged."""
    from taichand.synth import Forearm

    kp = model.keypoints(sample_poses(np.random.default_rng(2), 1)[0])
    _, (across, along, back) = Forearm().frame(kp)
    for flex, dev in ((30.0, 0.0), (-25.0, 0.0), (0.0, 15.0), (-25.0, 15.0)):
        start, (a1, l1, b1) = Forearm(flexion_deg=flex, deviation_deg=dev).frame(kp)
        f, d = np.radians(flex), np.radians(dev)
        # flexed towards the palm: the arm leaves to the back; ulnar: to the thumb's side (-across)
        assert l1 @ np.stack([along, back, across]).T == pytest.approx(
            [np.cos(d) * np.cos(f), np.cos(d) * np.sin(f), -np.sin(d)], abs=1e-9)
        assert np.allclose(np.stack([a1, l1, b1]) @ np.stack([a1, l1, b1]).T, np.eye(3), atol=1e-9)
        assert np.linalg.norm(start - (kp[0] - 10.0 * l1)) < 1e-9  # 10 mm inside the palm past the wrist
    with pytest.raises(ValueError, match="deviation_deg"):
        Forearm(deviation_deg=float("nan"))


def test_forearm_in_the_scene_and_cut_from_the_first_frame(cpu, model):
    """SceneRenderer with a forearm adds skin beyond the wrist and its outline to the edges, and
    keeps the hand's pixels where the hand is nearer. A tracker started from a given pose cuts
    the arm from a depth view's hand mask on that very first frame (the pose's wrist is trusted).
    Measured here, cutting at the estimate's wrist ("estimate"): 106 tile pixels of hand without
    the arm, 142 with the arm and the cut off, 122 with the cut (the arm within
    forearm_margin_mm of the wrist stays), so the cut removes 56 % of the arm's pixels; asserted:
    over 30 %. Without the start pose's wrist it removed none on this frame. Cut per hypothesis (the default) the tile keeps the arm and the true
    pose's E is 3.93 against 2.10 without the arm and 14.69 uncut; asserted: within a quarter of
    the way from the armless E to the uncut one."""
    from taichand.cues import DepthSettings
    from taichand.synth import Forearm, kinect_rig

    rig = kinect_rig()
    pose = SyntheticSequence(model, rig, num_frames=1).poses[0]
    plain = SceneRenderer(model, rig)
    armed = SceneRenderer(model, rig, forearm=Forearm())
    o0, o1 = plain.observations(pose)[0], armed.observations(pose)[0]
    hand, with_arm = o0.skin > 0, o1.skin > 0
    assert (with_arm | hand).sum() == with_arm.sum() and with_arm.sum() > 1.5 * hand.sum()
    kept = hand & (armed.render(pose).primitive[0, 0] >= 0)
    assert kept.sum() > 0.9 * hand.sum()  # the arm hides little of the hand from this camera
    assert (o1.edges[with_arm & ~hand] > 0).sum() > 100  # the arm's outline
    sensor = DepthSensor(noise_scale=0.0)
    obs = {}
    for name, scene in (("plain", plain), ("armed", armed)):
        o = scene.observations(pose)[0]
        obs[name] = [o._replace(depth=sensor.measure(scene.last_z[0], np.random.default_rng(0)).astype(np.float32))]

    def tracked(name, cut, margin):
        depth = DepthSettings(forearm_cut=cut, forearm_margin_mm=margin)
        tr = Tracker(model, rig, TrackerSettings(particles=8, generations=2, tile=32, depth=depth), init_pose=pose)
        tr.step(obs[name])
        return tr

    def tile_skin(name, cut, margin=0.0):
        return float(tracked(name, cut, margin).observation_tiles()[0].sum())

    none, cut, uncut = tile_skin("plain", "estimate", 25.0), tile_skin("armed", "estimate", 25.0), tile_skin("armed", "off")
    assert uncut > 1.2 * none, (none, cut, uncut)  # the arm reaches into the tile
    assert cut < uncut - 0.3 * (uncut - none), (none, cut, uncut)
    # Cut per hypothesis, the tile keeps the arm and the true pose's own wrist plane removes it
    # from what that pose must explain: its E is near the armless scene's, far from the uncut one.
    assert tile_skin("armed", "hypothesis") == uncut
    e_plain, e_hyp, e_off = (float(tracked(n, c, 0.0).score_poses(pose[None])[0])
                             for n, c in (("plain", "hypothesis"), ("armed", "hypothesis"), ("armed", "off")))
    assert e_hyp < e_plain + 0.25 * (e_off - e_plain), (e_plain, e_hyp, e_off)


def test_each_end_of_an_arm_blob_gets_a_turned_restart_too(cpu, model, monkeypatch):
    """One depth camera, the hand on a 250 mm forearm: besides the three restarts drawn around the
    rest pose's orientation (the blob's centre and its two ends), each end gets one more, turned
    to lie along the blob there (end_orientation) with the quaternion drawn at
    init_end_quat_sigma; the turn at the hand's end lays the palm's long axis within 25 degrees of
    the true hand's (measured 4.4-4.5 degrees with sensor noise seeds 0-2; the arm's end 177). With
    init_end_quat_sigma = 0 the three restarts alone run, as before."""
    from taichand.synth import Forearm, kinect_rig

    rig = kinect_rig()
    pose = SyntheticSequence(model, rig, num_frames=1).poses[0]
    scene = SceneRenderer(model, rig, forearm=Forearm())
    o = scene.observations(pose)[0]
    obs = [o._replace(depth=DepthSensor().measure(scene.last_z[0], np.random.default_rng(0)).astype(np.float32))]
    runs = []
    optimize = Tracker._optimize

    def record(self, engine, centre, maps, frame, timings, generations, sigma, *a, **k):
        if engine is self._wide:
            runs.append((np.array(centre), float(sigma[3])))
        return optimize(self, engine, centre, maps, frame, timings, generations, sigma, *a, **k)

    monkeypatch.setattr(Tracker, "_optimize", record)
    s = TrackerSettings(particles=8, generations=2, tile=32, init_particles=16, init_generations=2, seed=0)
    true_long = P.quat_to_matrix(pose[3:7] / np.linalg.norm(pose[3:7]))[:, 1]
    for sigma, expected in ((0.3, [1.0, 1.0, 1.0, 0.3, 0.3]), (0.0, [1.0, 1.0, 1.0])):
        runs.clear()
        Tracker(model, rig, replace(s, init_end_quat_sigma=sigma)).step(obs)
        assert [r[1] for r in runs] == pytest.approx(expected), runs
        assert all(np.allclose(r[0][3:7], P.rest_pose()[3:7]) for r in runs[:3])
    runs.clear()
    Tracker(model, rig, s).step(obs)
    np.testing.assert_allclose([r[0][:3] for r in runs[3:]], [r[0][:3] for r in runs[1:3]])  # the same two ends
    hand_end = int(np.argmin([np.linalg.norm(r[0][:3] - pose[:3]) for r in runs[3:]]))
    long_axis = P.quat_to_matrix(runs[3 + hand_end][0][3:7])[:, 1]
    assert long_axis @ true_long > np.cos(np.radians(25.0)), (long_axis, true_long)
    with pytest.raises(ValueError, match="init_end_quat_sigma"):
        TrackerSettings(init_end_quat_sigma=-0.1)


def test_automatic_start_finds_the_hand_behind_an_arm_that_points_at_the_camera(cpu, model):
    """A Kinect-like camera on the elbow's side (azimuth 270 deg, 25 deg up): the forearm comes
    towards the camera, in front of the hand, so most of the skin blob is arm and its median
    depth lies on the arm, 100-150 mm nearer than the hand. Before the restarts took the blob's
    ends in 3-D, each with its own depth band, the hand was outside every restart's band and the
    start went onto the arm (measured at the full budget: 233.9 mm off, E 22.9, then 343 frames
    of 'tracking' 200 mm off). At this small budget, tracker seeds 0-2: palm 4.9 / 13.6 / 8.4 mm
    off on frame 0 (2026-12-25; 14.0 / 19.5 / 8.4 without the turned end restarts,
    init_end_quat_sigma = 0; the code before the 3-D ends 77.1 / 227.4 / 234.0); bound 40 mm,
    twice the worst seen."""
    from taichand.synth import Forearm, kinect_rig

    rig = kinect_rig(azimuth_deg=270.0)
    pose = SyntheticSequence(model, rig, num_frames=1).poses[0]
    scene = SceneRenderer(model, rig, forearm=Forearm())
    o = scene.observations(pose)[0]
    obs = [o._replace(depth=DepthSensor().measure(scene.last_z[0], np.random.default_rng(0)).astype(np.float32))]
    s = TrackerSettings(particles=16, generations=5, tile=32, init_particles=48, init_generations=20, init_restarts=3,
                        seed=0)
    est = Tracker(model, rig, s).step(obs)
    assert est.status == "initialized"
    assert np.linalg.norm(est.pose[:3] - pose[:3]) < 40.0, est.pose[:3]
