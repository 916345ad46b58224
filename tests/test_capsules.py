"""The second hand renderer (taichand.capsules): its ray cast against marching, its geometry on
the keypoints, and its frames beside the tracker's own renderer."""
import numpy as np
import pytest

from taichand.capsules import CapsuleHand, _cast_capsule
from taichand import pose as P
from taichand.hand import HandModel
from tests.reference.capsule_ref import march_capsule


def test_capsule_ray_cast_matches_marching():
    """Closed-form hits (body and both caps, from every side, grazing rays and misses) against a
    ray marched in 0.02 mm steps: the same rays hit, at the same distance within a step, with
    the same normal."""
    rng = np.random.default_rng(3)
    origin = np.array([5.0, -3.0, -400.0])
    for _ in range(6):
        a = rng.uniform(-30, 30, 3)
        b = a + rng.normal(size=3) * rng.uniform(5, 40)
        r = rng.uniform(4, 14)
        targets = (a + rng.uniform(-0.3, 1.3, (60, 1)) * (b - a)) + rng.normal(scale=r, size=(60, 3))
        dirs = targets - origin
        axis = (b - a) / np.linalg.norm(b - a)  # a ray along the axis meets only an end sphere
        dirs = np.r_[dirs, [axis if axis @ (a - origin) > 0 else -axis]]
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        on_axis = a - 300.0 * dirs[-1]  # its own origin: 300 mm before the capsule, on the axis
        t, n = _cast_capsule(origin, dirs[:-1], a, b, r)
        t_ref, n_ref = march_capsule(origin, dirs[:-1], a, b, r, t_max=520.0)
        t_axis, _ = _cast_capsule(on_axis, dirs[-1:], a, b, r)
        t_axis_ref, _ = march_capsule(on_axis, dirs[-1:], a, b, r, t_max=400.0)
        assert np.isfinite(t_axis[0]) and abs(t_axis[0] - t_axis_ref[0]) < 0.0201
        hit, hit_ref = np.isfinite(t), np.isfinite(t_ref)
        assert 10 < hit.sum() < 60  # both hits and misses in every draw
        # a ray grazing the surface within a step may go either way; none does here
        np.testing.assert_array_equal(hit, hit_ref)
        assert np.all((t_ref[hit] - t[hit] > -1e-6) & (t_ref[hit] - t[hit] < 0.0201))  # marching stops a step late at most
        assert np.all(np.sum(n[hit] * n_ref[hit], axis=1) > 0.99)


def test_capsule_hand_sits_on_the_keypoints():
    """Every finger's flesh ends at its tip keypoint (the tracker's convention), the phalanges
    run joint to joint, the palm's capsules stay between the wrist and the knuckles."""
    model = HandModel()
    rng = np.random.default_rng(0)
    for pose in (P.rest_pose(), P.rest_pose() + np.r_[np.zeros(7), rng.uniform(0, 0.8, 20)]):
        kp = model.keypoints(pose[None])[0]
        a, b, r = CapsuleHand().capsules(kp)
        for tip in (4, 8, 12, 16, 20):
            ends = b + r[:, None] * (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
            assert np.min(np.linalg.norm(ends - kp[tip], axis=1)) < 1e-9
        span = np.linalg.norm(kp[[5, 9, 13, 17]] - kp[0], axis=1).max()
        palm = 4 + CapsuleHand().palm_fan  # the wrist bar, three knuckle bars, the fan
        assert np.all(np.linalg.norm(np.r_[a[:palm], b[:palm]] - kp[0], axis=1) <= span + 1e-9)
    with pytest.raises(ValueError, match="palm_radius_mm"):
        CapsuleHand(palm_radius_mm=0)
    with pytest.raises(ValueError, match=r"\(21, 3\)"):
        CapsuleHand().capsules(np.zeros((20, 3)))


def test_capsule_frames_beside_the_tracker_renderer(cpu):
    """The same pose drawn both ways: a hand in the same place and of about the same size, but
    not the same pixels (another geometry); depth only where the silhouette is, edges on it,
    the background untouched by the shading."""
    from taichand.synth import SyntheticSequence, backgrounds, default_rig

    model, rig = HandModel(), default_rig(2, 128, 96)
    frames = {}
    for renderer in ("quadrics", "capsules"):
        seq = SyntheticSequence(model, rig, num_frames=200, renderer=renderer)
        f = seq.frame(150)
        frames[renderer] = (f, [z.copy() for z in seq.scene.last_z], seq.scene.rgb(seq.poses[150], backgrounds(rig)))
    for v in range(2):
        q, c = frames["quadrics"][0].observations[v].skin > 0, frames["capsules"][0].observations[v].skin > 0
        iou = (q & c).sum() / (q | c).sum()
        assert 0.6 < iou < 0.95, iou  # measured 0.79-0.92 over the motion, 0.89 here
        z, edges = frames["capsules"][1][v], frames["capsules"][0].observations[v].edges > 0
        np.testing.assert_array_equal(np.isfinite(z), c)
        assert edges.any() and not (edges & ~c).any()
        img_q, img_c = frames["quadrics"][2][v], frames["capsules"][2][v]
        np.testing.assert_array_equal(img_q[~q & ~c], img_c[~q & ~c])
    with pytest.raises(ValueError, match="renderer"):
        SyntheticSequence(model, rig, renderer="mesh")


def test_tracking_a_hand_the_tracker_did_not_draw(cpu):
    """One RGB-D camera on the capsule hand, true first pose, 12 frames at 24 x 12: measured
    3.80 / 4.20 / 5.28 mm over seeds 0-2 (the same clip drawn by the tracker's quadrics 1.50 /
    1.95 / 1.49), the thumb tip 13-24 mm of it, the palm centre 1.1-1.5; bounds 8 mm (2.1x seed
    0's) and 4 mm (2.7x; seed 0 runs here)."""
    from taichand.metrics import summarize
    from taichand.synth import DepthSensor, SyntheticSequence, default_rig
    from taichand.tracker import Tracker, TrackerSettings

    model = HandModel()
    seq = SyntheticSequence(model, default_rig(1), num_frames=12, depth=DepthSensor(), renderer="capsules")
    tr = Tracker(model, seq.rig, TrackerSettings(particles=24, generations=12, seed=0), init_pose=seq.poses[0])
    est = [tr.step(seq.frame(n).observations) for n in range(12)]
    s = summarize(np.array([e.reference_points for e in est]), model.reference_points(seq.poses))
    assert all(e.status == "tracking" for e in est)
    assert s.mean_mm < 8.0, s.per_frame_mm
    assert s.per_point_mm[:, 5].mean() < 4.0


def test_synth_renderer_capsules_writes_the_truth_as_points(tmp_path):
    """apps.synth --renderer capsules: the true keypoints and reference points go to
    groundtruth.json (the poses alone would mean the tracker's own geometry), and the dataset
    reads back with a silhouette in every view."""
    import json

    from apps import synth as synth_app
    from taichand.io import Dataset

    d = tmp_path / "caps"
    assert synth_app.main([str(d), "--views", "2", "--frames", "2", "--image-size", "96", "72", "--arch", "cpu",
                           "--no-progress", "--renderer", "capsules"]) == 0
    gt = json.loads((d / "groundtruth.json").read_text())
    kp = np.array(gt["keypoints"])
    assert kp.shape == (2, 21, 3) and np.array(gt["reference_points"]).shape == (2, 6, 3)
    np.testing.assert_allclose(kp, HandModel().keypoints(np.array(gt["poses"])), atol=1e-3)  # written to 4 decimals
    f = Dataset(d).frame(1)
    assert all(m.sum() > 50 for m in f.masks)
