"""The tracker end to end on short synthetic excerpts (small budgets; full runs live in apps/)."""
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from taichand import pose as P
from taichand.cues import Observation
from taichand.metrics import summarize
from taichand.objective import Objective
from taichand.render import TileRenderer
from taichand.synth import SyntheticSequence, default_rig, motion, view_subset
from taichand.tracker import LOST, REINITIALIZED, TRACKING, Tracker, TrackerSettings, triangulate

SMALL = dict(particles=24, generations=12, tile=40, init_particles=64, init_generations=25, init_restarts=2)


@pytest.fixture(scope="module")
def seq(cpu, model):
    return SyntheticSequence(model, default_rig(4, 160, 120), num_frames=360)


def test_tracks_excerpt_from_true_start(seq, model):
    from taichand.cues import make_tiles

    tr = Tracker(model, seq.rig, TrackerSettings(**SMALL), init_pose=seq.poses[0])
    assert tr.observation_tiles() is None
    with pytest.raises(RuntimeError, match="step"):
        tr.score_poses(seq.poses[0])
    est = [tr.step(seq.frame(n).observations) for n in range(25)]
    # Scoring the estimate again on the last step's tiles gives its own E back (same tiles, same pose).
    E = tr.score_poses(np.stack([est[-1].pose, seq.poses[24]]))
    assert abs(E[0] - est[-1].score) <= 1e-5 * max(1.0, abs(est[-1].score)) and np.isfinite(E[1]), (E, est[-1].score)
    # The tiles the last step compared against, read back from the device: the boxes the
    # estimate reports, and the host path's tiles from the same maps up to OpenCV's 1/32 px weights.
    tiles = tr.observation_tiles()
    V, S = len(seq.rig), SMALL["tile"]
    assert tiles.skin.shape == tiles.dist.shape == (V, S, S) and tiles.boxes == est[-1].boxes and tiles.in_view.all()
    assert [c.width for c in tiles.cameras] == [S] * V
    host = make_tiles(tr.ideal, seq.frame(24).observations, est[-1].boxes, S, tr.settings.objective.dist_clamp)
    assert (tiles.skin != host.skin).mean() < 0.01 and np.abs(tiles.dist - host.dist).max() < 0.1
    assert tiles.skin.sum() > 0.1 * V * S * S  # the hand fills its boxes
    err = summarize(np.array([e.reference_points for e in est]), model.reference_points(seq.poses[:25]))
    # Measured 2.04, 1.93, 2.04, 1.67 mm for seeds 0-3 at this budget (commit 926f0c6, fingers held;
    # 2.05, 2.37, 1.87, 1.96 with hold_tolerance=-1); 4 mm is 2x the worst of them.
    assert err.mean_mm < 4.0, err.mean_mm
    assert all(e.status == TRACKING for e in est)
    e = est[-1]
    assert e.pose.shape == (27,) and e.keypoints.shape == (21, 3) and e.reference_points.shape == (6, 3)
    assert len(e.generation_scores) == 12 and np.all(np.diff(e.generation_scores) <= 0)
    # The swarm's best, or a pose with fingers held at their previous angles within the tolerance.
    assert e.score <= e.generation_scores[-1] * (1 + tr.settings.hold_tolerance) + 1e-6
    # The reported score is E of the reported pose: scored again, alone, against the same tiles
    # (catches a global best whose position and score come from different particles).
    r = TileRenderer(model, 1, V, S)
    r.set_views(tiles.cameras)
    obj = Objective(r, tr.settings.objective)
    obj.set_observation(tiles.skin, tiles.dist, tiles.in_view.astype(np.float32))
    r.set_poses(e.pose[None])
    obj.evaluate()
    assert obj.scores()[0] == pytest.approx(e.score, rel=2e-3, abs=1e-3)
    assert {"roi", "optimize", "total"} <= set(e.timings)
    assert np.isclose(np.linalg.norm(e.pose[3:7]), 1.0)


@pytest.mark.parametrize("particles", [24, 32])  # each finger and all five; every set of fingers
def test_hold_fingers(seq, model, particles):
    """A finger goes back to its previous angles when that scores no worse (within the tolerance)
    than the swarm's best, never when it scores worse; the largest such set wins."""
    tr = Tracker(model, seq.rig, TrackerSettings(**{**SMALL, "particles": particles}), init_pose=seq.poses[0])
    tr.step(seq.frame(0).observations)  # the tiles of frame 0 stay on the device
    engine = tr.engine
    E_of = engine.score_poses
    truth = seq.poses[0].copy()
    worse = truth.copy()
    worse[P.finger_slice("index")] += [0.5, 0.1, 0.5, 0.4]
    e_true, e_worse = E_of([truth, worse])
    assert e_worse > e_true * 1.01  # the index finger is seen: the bent one fits worse
    x, s = engine.hold_fingers(truth, e_true, worse, 1e-3)
    np.testing.assert_array_equal(x, truth)
    assert s == e_true
    x, s = engine.hold_fingers(worse, e_worse, truth, 1e-3)  # the previous index finger fits better: taken
    np.testing.assert_allclose(x, truth, atol=1e-6)
    assert s < e_worse and s == pytest.approx(E_of([x])[0], rel=1e-5)
    x, s = engine.hold_fingers(truth, e_true, worse, 1e9)  # everything within tolerance: all five held
    np.testing.assert_allclose(x, worse, atol=1e-6)
    assert s == pytest.approx(e_worse, rel=1e-5)


def test_no_finger_prior_in_colour_views(seq, model, monkeypatch):
    """The finger prior counts seeing depth views only (in colour views it held fingers wrong):
    on this colour rig its weight stays 0, at the start and after it."""
    t = Tracker(model, seq.rig, TrackerSettings(**SMALL, finger_prior=0.1))
    weights = []
    monkeypatch.setattr(t.engine.objective, "set_prior", lambda a, w: weights.append(w))
    for n in range(2):
        t.step(seq.frame(n).observations)
    assert len(weights) >= 3 and set(weights) == {0.0}


def test_reproducible_for_a_seed(seq, model):
    runs = []
    for _ in range(2):
        tr = Tracker(model, seq.rig, TrackerSettings(**SMALL, seed=5), init_pose=seq.poses[0])
        runs.append([tr.step(seq.frame(n).observations).pose for n in range(3)])
    assert np.array_equal(np.array(runs[0]), np.array(runs[1]))


def test_automatic_initialization(seq, model):
    tr = Tracker(model, seq.rig, TrackerSettings(**SMALL))
    est = [tr.step(seq.frame(n).observations) for n in range(3)]
    assert est[0].status == "initialized" and est[1].status == TRACKING
    err = np.linalg.norm(est[-1].reference_points - model.reference_points(seq.poses[2]), axis=-1).mean()
    assert err < 25.0, err  # measured 7.9 mm at this budget


def test_part_pixels_count_what_the_estimate_shows_of_each_part(seq, model):
    """Estimate.part_pixels: per part (palm, thumb .. little), the tile pixels where the estimate
    shows it in front, summed over the views: the same as rendering the estimate afresh on the
    frame's tile cameras and counting its primitive ids by part; every part shows in some of the
    four ring views; None where nothing was scored (no skin in any view)."""
    from taichand.pose import PARTS

    tr = Tracker(model, seq.rig, TrackerSettings(**SMALL), init_pose=seq.poses[0])
    e = tr.step(seq.frame(0).observations)
    cams = tr.observation_tiles().cameras
    r = TileRenderer(model, 1, len(cams), SMALL["tile"])
    r.set_views(cams)
    r.set_poses(e.pose[None])
    r.render()
    prim = r.to_numpy().primitive[0]
    expected = [int(np.isin(prim, np.flatnonzero(model.primitive_part == k)).sum()) for k in range(len(PARTS))]
    assert e.part_pixels.tolist() == expected
    assert min(expected) > 0, expected
    empty = [Observation(np.zeros_like(o.skin), np.zeros_like(o.edges), np.full(o.dist.shape, 300, np.float32))
             for o in seq.frame(1).observations]
    assert tr.step(empty).part_pixels is None


def test_loss_and_reinitialization(seq, model):
    tr = Tracker(model, seq.rig, TrackerSettings(**SMALL), init_pose=seq.poses[0])
    tr.step(seq.frame(0).observations)
    empty = [Observation(np.zeros_like(o.skin), np.zeros_like(o.edges), np.full(o.dist.shape, 300, np.float32))
             for o in seq.frame(1).observations]
    e = tr.step(empty)
    assert e.status == LOST and e.score is None and np.all(np.isfinite(e.pose))
    assert tr.observation_tiles() is None  # nothing was scored
    e = tr.step(seq.frame(2).observations)
    assert e.status == REINITIALIZED
    assert np.linalg.norm(e.reference_points - model.reference_points(seq.poses[2]), axis=-1).mean() < 25.0


def test_bad_input(seq, model):
    tr = Tracker(model, seq.rig, TrackerSettings(**SMALL), init_pose=seq.poses[0])
    obs = seq.frame(0).observations
    with pytest.raises(ValueError, match="expected 4 observations"):
        tr.step(obs[:3])
    small = [Observation(o.skin[:50], o.edges[:50], o.dist[:50]) for o in obs]
    with pytest.raises(ValueError, match="calibration says 160x120"):
        tr.step(small)
    with pytest.raises(ValueError, match="27 numbers"):
        Tracker(model, seq.rig, TrackerSettings(**SMALL), init_pose=np.zeros((2, 27)) + P.rest_pose())
    with pytest.raises(ValueError, match="particles must be a positive integer"):
        TrackerSettings(particles=0)
    for bad, match in ((dict(seed=-1), "seed must be a whole number >= 0"), (dict(seed=1.5), "seed"),
                       (dict(tile=4096), "tile must be at most 256"), (dict(sigma=None), "sigma must be 27"),
                       (dict(sigma=(0.1,) * 5), "sigma must be 27")):
        with pytest.raises(ValueError, match=match):
            TrackerSettings(**bad)
    # images instead of observations, and float colour in 0..1 / 16-bit colour, are named
    with pytest.raises(TypeError, match="expected Observations"):
        tr.step([np.zeros((120, 160, 3), np.uint8)] * 4)
    rgb = [np.full((120, 160, 3), 128, np.uint8)] * 4
    with pytest.raises(ValueError, match=r"within 0\.\.1: colour must be 0\.\.255"):
        tr.track(images=[im / 255.0 for im in rgb])
    with pytest.raises(ValueError, match="colour must be 8-bit"):
        tr.track(images=[im.astype(np.uint16) << 8 for im in rgb])
    assert tr.track(images=[im.astype(np.float32) for im in rgb]).status == "lost"  # 0..255 floats: read (no skin)


def test_a_tracker_needs_taichand_init_first(model, monkeypatch):
    """Building a tracker before taichand.init() says so, instead of Taichi's own error from deep
    inside an allocation."""
    from taichand import backend
    from taichand.synth import default_rig

    monkeypatch.setattr(backend, "_current", None)
    with pytest.raises(RuntimeError, match=r"call taichand.init\(\) before building a Tracker"):
        Tracker(model, default_rig(1), TrackerSettings(**SMALL))


def test_blob_ends_lie_half_a_hand_inside_each_end_in_3d():
    """An arm seen end-on: a bar of surface points 300 mm long in depth (its image is short) with a
    hand-sized block at the far end. The ends are found along the 3-D axis, inward_mm inside the
    outermost points, never past the centroid; the points come back to the world through the
    camera (blob_points), those outside the band left out."""
    from taichand.camera import Camera
    from taichand.tracker import blob_ends, blob_points

    arm = np.stack([np.zeros(300), np.linspace(-300.0, 0.0, 300), np.zeros(300)], 1)
    hand = np.stack([np.repeat(np.linspace(-40, 40, 9), 9), np.tile(np.linspace(0, 100, 9), 9), np.zeros(81)], 1)
    (a, _), (b, _) = blob_ends(np.r_[arm, hand], inward_mm=80.0)
    far, near = (a, b) if a[1] > b[1] else (b, a)
    assert abs(far[1] - (100.0 - 80.0)) < 6 and abs(near[1] - (-300.0 + 80.0)) < 6
    assert abs(far[0]) < 45 and abs(near[0]) < 1
    small = np.stack([np.linspace(-20, 20, 50), np.zeros(50), np.zeros(50)], 1)  # shorter than 2 x inward
    assert all(np.linalg.norm(e) < 1e-6 for e, _ in blob_ends(small, inward_mm=80.0))
    assert blob_ends(np.zeros((5, 3)), 80.0) == []

    cam = Camera.look_at("c", (0.0, -600.0, 300.0), (0.0, 0.0, 0.0), 64, 48)
    depth = np.zeros((48, 64), np.float32)
    depth[10:20, 30:34] = 500.0
    depth[30, 5] = 4000.0  # outside the band
    mask = depth > 0
    pts = blob_points(cam, depth, mask, (100.0, 1000.0))
    assert pts.shape == (40, 3)
    in_cam = pts @ cam.R.T + cam.t
    np.testing.assert_allclose(in_cam[:, 2], 500.0, atol=1e-6)
    u = cam.K[0, 0] * in_cam[:, 0] / in_cam[:, 2] + cam.K[0, 2]
    assert u.min() > 29.5 and u.max() < 33.5


def test_end_orientation_lays_the_hand_along_the_blob_at_its_end():
    """A hand-like slab (90 x 180 mm, 20 mm thick) on the end of an arm, the whole turned 30
    degrees about world z and 40 about x: the start at the slab's end gets the hand frame's +y
    along the slab towards that end and +z through its thin side; (start, outward) pairs come
    from blob_ends; too few points or a degenerate patch give None."""
    from taichand.tracker import blob_ends, end_orientation

    rng = np.random.default_rng(0)
    arm = np.c_[rng.uniform(-25, 25, 3000), rng.uniform(-300, 0, 3000), rng.uniform(-25, 25, 3000)]
    slab = np.c_[rng.uniform(-45, 45, 3000), rng.uniform(0, 180, 3000), rng.uniform(-10, 10, 3000)]
    turn = P.quat_to_matrix(P.quat_multiply(P.quat_from_axis_angle((0, 0, 1), np.radians(30)),
                                            P.quat_from_axis_angle((1, 0, 0), np.radians(40))))
    pts = np.r_[arm, slab] @ turn.T + (10.0, -20.0, 600.0)
    (a, out_a), (b, out_b) = blob_ends(pts, inward_mm=90.0)
    start, out = (a, out_a) if (a - b) @ turn[:, 1] > 0 else (b, out_b)
    assert out @ turn[:, 1] > 0.99 and abs(np.linalg.norm(out) - 1) < 1e-9
    q = end_orientation(pts, start, out, 180.0)
    R = P.quat_to_matrix(q)
    assert R[:, 1] @ turn[:, 1] > 0.98  # along the slab, towards its end
    assert abs(R[:, 2] @ turn[:, 2]) > 0.95  # through its thin side (either sign: the mirror's job)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) > 0
    assert end_orientation(pts, start + 5000.0, out, 180.0) is None  # no points near
    assert end_orientation(np.repeat(start[None], 50, 0), start, out, 180.0) is None  # one point repeated


def test_triangulate(model):
    rig = default_rig(3)
    X = np.array([12.0, -30.0, 45.0])
    assert np.allclose(triangulate(list(rig), [c.project(X) for c in rig]), X, atol=1e-6)


def test_synthetic_protocol():
    m = motion(360)
    assert m.shape == (360, 27) and np.all(m >= P.LOWER) and np.all(m <= P.UPPER)
    step = np.abs(np.diff(m[:, 7:], axis=0)).max()
    assert step < 0.1  # smooth enough to track frame to frame
    assert np.array_equal(motion(50, seed=3), motion(50, seed=3)) and not np.array_equal(motion(50, 3), motion(50, 4))
    assert view_subset(2) == [0, 5] and view_subset(8) == list(range(8))


def test_motion_prefix_and_ping_pong():
    full = motion(360)
    assert np.allclose(motion(20), full[:20])
    assert np.allclose(motion(400)[360], full[358])


def test_loss_from_the_score_history(cpu, model):
    """A hand that jumps 80 mm beyond the swarm's reach leaves E per view at 11-15, below the
    fixed threshold (25) but above 3x the good frames' median (about 3): measured, the tracker
    says lost on the third such frame and re-initializes; with lost_ratio=0 it says tracking
    throughout."""
    from taichand.synth import SyntheticSequence

    rig = default_rig(2)
    seq = SyntheticSequence(model, rig, num_frames=20)
    jumped = seq.poses.copy()
    jumped[:, 0] += 70.0
    jumped[:, 1] -= 40.0
    statuses = {}
    for ratio in (3.0, 0.0):
        s = TrackerSettings(particles=16, generations=10, lost_ratio=ratio, init_particles=32, init_generations=10,
                            init_restarts=1, seed=0)
        tr = Tracker(model, rig, s, init_pose=seq.poses[0])
        statuses[ratio] = [tr.step(seq.scene.observations(seq.poses[n] if n < 14 else jumped[n])).status for n in range(19)]
    assert statuses[3.0][:14] == ["tracking"] * 14
    assert "lost" in statuses[3.0][14:18] and "reinitialized" in statuses[3.0][15:]
    assert statuses[0.0] == ["tracking"] * 19


def test_reinitialization_also_tracks_from_the_pose_before_the_loss(cpu, model, monkeypatch):
    """A re-initialization tracks the frame from the wide search's starts and from the pose
    before the loss, and the lowest E wins: with every start the true hand turned 180 degrees
    in the palm's plane (fingers pointing where the wrist is, as the forearm re-initialization
    of docs/design.md section 4; the wide search replaced by one that returns only those), the
    re-initialized frame lands where the hand was tracked (measured 3.9 mm; 87.5 before the
    pose before the loss was a start); a first initialization, which has no pose before, lands
    on the wrong start (87.5 mm)."""
    rig = default_rig(2)
    seq = SyntheticSequence(model, rig, num_frames=5)
    s = TrackerSettings(particles=16, generations=8, tile=32, init_flip=False)

    def wrong_starts(self, *args):
        off = seq.poses[3].copy()
        off[3:7] = P.matrix_to_quat(P.quat_to_matrix(off[3:7] / np.linalg.norm(off[3:7])) @ np.diag([-1.0, -1.0, 1.0]))
        return [off, off.copy()]

    monkeypatch.setattr(Tracker, "_initialize", wrong_starts)
    tr = Tracker(model, rig, s, init_pose=seq.poses[0])
    for n in range(3):
        assert tr.step(seq.frame(n).observations).status == TRACKING
    tr._bad = s.lost_frames  # as after lost_frames bad frames in a row
    e = tr.step(seq.frame(3).observations)
    truth = model.reference_points(seq.poses[3][None])[0]
    assert e.status == REINITIALIZED
    assert np.linalg.norm(e.reference_points - truth, axis=-1).mean() < 10.0
    fresh = Tracker(model, rig, s)  # no pose before: only the wrong starts
    fresh.frame = 3
    e = fresh.step(seq.frame(3).observations)
    assert e.status == "initialized" and np.linalg.norm(e.reference_points - truth, axis=-1).mean() > 50.0


@pytest.mark.parametrize("searches", [0, 2])
def test_a_search_is_judged_by_the_good_frames_before_it(cpu, model, monkeypatch, searches):
    """The good frames' history outlives a re-initialization (TrackerSettings.lost_searches): a
    search whose result scores above lost_search_ratio x the median of the good frames before
    the loss, and the frames tracked from it, are bad, so the third such frame is lost and the
    next searches again; the search after lost_searches such ones in a row drops the history
    and takes its result (re-initialized, then tracking). With lost_searches=0, the rule
    before, the first search's result is taken at once. The history is set here to a tenth of
    what the good frames scored, so every result (each finds the hand: checked) is bad by it."""
    rig = default_rig(2)
    seq = SyntheticSequence(model, rig, num_frames=12)
    s = TrackerSettings(particles=16, generations=8, tile=32, init_particles=32, init_generations=8, init_restarts=1,
                        lost_searches=searches)
    searched, initialize = [], Tracker._initialize

    def counted(self, *args, **kwargs):
        searched.append(self.frame - 1)
        return initialize(self, *args, **kwargs)

    monkeypatch.setattr(Tracker, "_initialize", counted)
    tr = Tracker(model, rig, s, init_pose=seq.poses[0])
    for frame in range(2):
        assert tr.step(seq.frame(frame).observations).status == TRACKING
    good = float(np.median(tr._good_scores))
    tr._good_scores = [0.1 * good] * s.lost_min_history
    tr._bad = s.lost_frames  # as after lost_frames bad frames in a row
    statuses = []
    for frame in range(2, 4 + s.lost_frames * searches):
        e = tr.step(seq.frame(frame).observations)
        statuses.append(e.status)
        truth = model.reference_points(seq.poses[frame][None])[0]
        assert np.linalg.norm(e.reference_points - truth, axis=-1).mean() < 25.0
    assert statuses == [REINITIALIZED, TRACKING, LOST] * searches + [REINITIALIZED, TRACKING]
    assert sorted(set(searched)) == [2 + s.lost_frames * k for k in range(searches + 1)]
    assert len(tr._good_scores) == 2  # the last search's frame and the next: the old history went
    for bad in ({"lost_searches": -1}, {"lost_searches": 1.5}, {"lost_search_ratio": 0.5}, {"lost_search_ratio": np.nan}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            TrackerSettings(**bad)


def test_curl_jumps_by_swarm_size():
    """jump_particles=None: 10 jumps from 64 particles up, 2 below (default_jumps); an explicit
    count wins. Each jump is the base pose with one finger's three flexions redrawn, inside its
    bounds, in the wide half's last rows, one finger after another."""
    from types import SimpleNamespace

    from taichand.tracker import default_jumps

    base = P.clip_to_bounds(np.r_[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, np.full(20, 0.2)])
    sigma = np.asarray(TrackerSettings().sigma)
    for particles, jump_particles, want in ((64, None, 10), (128, None, 10), (63, None, 2), (24, None, 2), (64, 3, 3),
                                            (64, 0, 0)):
        host = SimpleNamespace(settings=TrackerSettings(particles=particles, jump_particles=jump_particles))
        split, _, jumps = Tracker._search_additions(host, particles, base, sigma, frame=3, salt=0)
        if want == 0:
            assert jumps is None
            continue
        rows, values = jumps
        assert list(rows) == list(range(split - want, split)) and len(values) == want
        for j, x in enumerate(values):
            finger = P.FINGERS[(3 * want + j) % 5]
            fs = P.finger_slice(finger)
            changed = np.flatnonzero(x != base)
            assert set(changed) <= set(np.arange(fs.start, fs.stop)[[0, 2, 3]]), (finger, changed)
            assert np.all(x >= P.LOWER) and np.all(x <= P.UPPER)
    assert default_jumps(64) == 10 and default_jumps(16) == 2
    with pytest.raises(ValueError, match="jump_particles"):
        TrackerSettings(jump_particles=-1)


def test_the_judge_scores_each_start_after_its_second_pass(cpu, model, monkeypatch):
    """init_judge_passes: each (re)initialization candidate is tracked that many times on the
    frame, each pass from the last one's result, and judged by the last pass's E, because each
    pass scores against tiles cut around its own start (a start on the arm scored E 8.8 per view
    on its first pass, 16.1 on its second, while a start 10 mm off went 10.7 -> 8.0). Tracking
    is replaced by a table: start a scores 1.0 and moves to a2, which scores 9.0; start b
    scores 2.0, then 1.5 from b2. One pass picks a, two pick b, and the winner's last pass runs
    again from its own start (b2), so its tiles are the ones left on the device."""
    a, b = (P.rest_pose(np.r_[x, 0.0, 500.0]) for x in (0.0, 40.0))
    a2, b2, b3 = (P.rest_pose(np.r_[x, 0.0, 500.0]) for x in (5.0, 45.0, 46.0))
    table = [(a, a2, 1.0), (a2, a2, 9.0), (b, b2, 2.0), (b2, b3, 1.5)]
    starts = []

    def track_from_pose(self, *run, prior=True):
        starts.append(self.pose[0])
        for start, result, e in table:
            if np.array_equal(self.pose, start):
                return result, e, np.zeros(1), [None], np.ones(1)
        raise AssertionError(f"unexpected start {self.pose[:3]}")

    monkeypatch.setattr(Tracker, "_track_from_pose", track_from_pose)
    monkeypatch.setattr(Tracker, "_sees_hand", lambda self: True)
    rig = default_rig(1)
    for passes, winner, runs in ((1, a2, [0.0, 40.0, 0.0]), (2, b3, [0.0, 5.0, 40.0, 45.0])):
        starts.clear()
        tr = Tracker(model, rig, TrackerSettings(particles=8, generations=2, tile=16, init_flip=False,
                                                 init_retry_ratio=0.0, init_judge_passes=passes))
        result = tr._track_from_starts([a, b], run=())
        assert np.array_equal(result[0], winner), passes
        assert starts == runs, (passes, starts)
    with pytest.raises(ValueError, match="init_judge_passes"):
        TrackerSettings(init_judge_passes=0)


def test_a_close_call_between_far_apart_starts_searches_again(cpu, model, monkeypatch):
    """init_retry_ratio / init_retry_mm: when the two best re-initialization candidates put the
    palm far apart at nearly the same E, the wide search runs once more before one is chosen.
    The search is replaced: its first call returns the hand moved 25 mm to either side (two
    misses that track to E 4.97 and 4.96, palms 45 mm apart), its second the truth. With the
    retry the frame lands on the hand (measured 6.3 mm) and the search ran twice; without (ratio
    0) it lands on a miss (20.9 mm) after one search; a first search whose two best agree is not
    repeated (6.3 mm)."""
    rig = default_rig(2)
    seq = SyntheticSequence(model, rig, num_frames=2)
    truth = seq.poses[1]
    calls = []

    def search(self, observations, edges, depth, with_depth, frame, timings, salt=100):
        calls.append(salt)
        if first[0] and len(calls) == 1:
            return [truth + np.r_[25.0, np.zeros(26)], truth - np.r_[25.0, np.zeros(26)]]
        return [truth.copy(), truth + np.r_[3.0, np.zeros(26)]]

    monkeypatch.setattr(Tracker, "_initialize", search)
    ref = model.reference_points(truth[None])[0]
    # 20 mm instead of the default 50: at this small budget each miss is pulled half-way back;
    # one judging pass, since a second pulls the misses closer still (off: 14.6 mm with two)
    s = TrackerSettings(particles=16, generations=8, tile=32, init_flip=False, init_retry_mm=20.0,
                        init_judge_passes=1)
    out = {}
    for name, settings, misses in (("retry", s, True), ("off", replace(s, init_retry_ratio=0.0), True),
                                   ("agree", s, False)):
        calls.clear()
        first = [misses]
        tr = Tracker(model, rig, settings)
        tr.frame = 1
        e = tr.step(seq.frame(1).observations)
        out[name] = (list(calls), float(np.linalg.norm(e.reference_points - ref, axis=-1).mean()))
    assert out["retry"][0] == [100, 200] and out["retry"][1] < 10.0, out
    assert out["off"][0] == [100] and out["off"][1] > 15.0, out
    assert out["agree"][0] == [100] and out["agree"][1] < 10.0, out
    with pytest.raises(ValueError, match="init_retry_ratio"):
        TrackerSettings(init_retry_ratio=-1.0)


def test_unseen_fingers_note_names_the_fingers_and_their_errors():
    """apps.track's closing note: fingers unseen on at least 5 % of the scored frames, with their
    tip's mean error there and elsewhere; None when every finger showed."""
    from taichand.metrics import unseen_fingers_note

    unseen = np.zeros((20, 5), bool)
    assert unseen_fingers_note(unseen) is None
    unseen[:4, 0] = True  # the thumb on 4 of 20
    unseen[0, 4] = True  # the little finger on 1 of 20, 5 %: listed
    errors = np.full((20, 5), 2.0)
    errors[:4, 0] = 30.0
    note = unseen_fingers_note(unseen, errors)
    assert note == ("fingers no camera saw (their angles carried over): thumb on 4 (tip 30.0 mm off there, 2.0 "
                    "elsewhere), little on 1 (tip 2.0 mm off there, 2.0 elsewhere) of 20 scored multiframes")
    assert unseen_fingers_note(unseen, min_share=0.1) == ("fingers no camera saw (their angles carried over): "
                                                          "thumb on 4 of 20 scored multiframes")


def test_pose_only_ground_truth_is_the_average_hands_whatever_model_tracks():
    """A dataset's poses without reference points are the average hand's (the dataset format), so
    a run tracked with a calibrated model is scored against the average hand's points, not its
    own model's: once found by comparing a calibrated run's closing line with its pose file."""
    from taichand.hand import HandModel
    from taichand.metrics import frame_point_errors
    from taichand.pose import rest_pose
    from taichand.shape import HandShape

    pose = rest_pose((10.0, -20.0, 500.0))
    pose[7 + 4:] = 0.3
    truth = {"poses": np.array([pose])}
    avg, big = HandModel(), HandModel(shape=HandShape(scale=1.15))
    as_avg = SimpleNamespace(reference_points=avg.reference_points(pose))
    as_big = SimpleNamespace(reference_points=big.reference_points(pose))
    kp, err, names = frame_point_errors(big, as_avg, truth, 0)
    assert np.abs(err).max() < 1e-9 and len(names) == 6
    np.testing.assert_allclose(kp, avg.keypoints(pose))
    _, err_big, _ = frame_point_errors(big, as_big, truth, 0)
    assert err_big[:5].min() > 5.0  # a 15 % larger hand's fingertips lie centimetres away
