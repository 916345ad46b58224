"""The reported poses' smoothing (taichand.smoothing): host code on the tracker's output, no kernels."""

import numpy as np
import pytest

from taichand.hand import HandModel
from taichand.pose import rest_pose
from taichand.smoothing import PoseSmoother, SmoothingSettings, local_fit, smooth_pose
from taichand.tracker import INITIALIZED, LOST, REINITIALIZED, TRACKING, Estimate

MODEL = HandModel()


def estimate(frame: int, pose, status: str = TRACKING, score: float | None = 1.0) -> Estimate:
    pose = np.asarray(pose, np.float64)
    kp = MODEL.keypoints(pose)
    return Estimate(frame, pose, score, kp, MODEL.reference_points(pose, kp), np.zeros(1), {}, status, [], None)


def run(smoother: PoseSmoother, estimates) -> list[Estimate]:
    out = []
    for e in estimates:
        out += smoother.push(e)
    return out + smoother.flush()


def moving_poses(n: int) -> np.ndarray:
    """A hand translating on a parabola, turning at a constant rate, fingers flexing linearly."""
    t = np.arange(n, dtype=np.float64)
    poses = np.tile(rest_pose(), (n, 1))
    poses[:, 0] = 3.0 * t - 0.05 * t * t
    poses[:, 1] = -2.0 * t
    poses[:, 2] = 500.0 + 0.5 * t
    half = 0.01 * t  # about z, 0.02 rad per frame
    poses[:, 3:7] = np.stack([np.cos(half), 0 * t, 0 * t, np.sin(half)], axis=1)
    for f in range(1, 5):  # index .. little flexing at all three joints, within their bounds
        poses[:, [7 + 4 * f, 9 + 4 * f, 10 + 4 * f]] = 0.2 + 0.005 * t[:, None]
    return poses


def test_off_reports_every_estimate_at_once_unchanged():
    sm = PoseSmoother(MODEL, SmoothingSettings(sigma_frames=0))
    e = estimate(0, rest_pose())
    assert sm.push(e) == [e]
    assert sm.flush() == []


def test_estimates_come_out_in_order_lag_frames_late_and_flush_returns_the_rest():
    sm = PoseSmoother(MODEL, SmoothingSettings(sigma_frames=1.5, lag_frames=3))
    poses = moving_poses(10)
    counts = [len(sm.push(estimate(n, p))) for n, p in enumerate(poses)]
    assert counts == [0, 0, 0] + [1] * 7
    rest = sm.flush()
    assert [r.frame for r in rest] == [7, 8, 9]


def test_trends_of_the_fitted_degrees_pass_unchanged():
    """Parabolic translation, steady rotation and linearly flexing fingers are what the fits
    follow exactly (within the quaternion's second-order term), at the ends of the run too."""
    poses = moving_poses(30)
    out = run(PoseSmoother(MODEL), [estimate(n, p) for n, p in enumerate(poses)])
    got = np.stack([o.pose for o in out])
    assert np.abs(got[:, :3] - poses[:, :3]).max() < 1e-6
    assert np.abs(got[:, 7:] - poses[:, 7:]).max() < 1e-9
    dots = np.abs(np.sum(got[:, 3:7] * poses[:, 3:7], axis=1))
    assert dots.min() > 1 - 1e-6
    assert all(o.smoothed for o in out)


def test_noise_is_reduced_and_keypoints_follow_the_smoothed_pose():
    """Measured over noise seeds 0-4 with the defaults: the angles' error 0.66-0.69 of the noisy
    input's, the translation's 0.65-0.73; asserted at 0.8 and 0.85."""
    rng = np.random.default_rng(0)
    truth = moving_poses(120)
    noisy = truth.copy()
    noisy[:, :3] += rng.normal(0, 2.0, (120, 3))
    noisy[:, 7:] += rng.normal(0, 0.05, (120, 20))
    out = run(PoseSmoother(MODEL), [estimate(n, p) for n, p in enumerate(noisy)])
    got = np.stack([o.pose for o in out])
    raw_err = np.abs(noisy[:, 7:] - truth[:, 7:]).mean()
    assert np.abs(got[:, 7:] - truth[:, 7:]).mean() < 0.8 * raw_err
    assert np.abs(got[:, :3] - truth[:, :3]).mean() < 0.85 * np.abs(noisy[:, :3] - truth[:, :3]).mean()
    o = out[60]
    np.testing.assert_allclose(o.keypoints, MODEL.keypoints(o.pose))
    np.testing.assert_allclose(o.reference_points, MODEL.reference_points(o.pose))


def test_no_window_crosses_a_restart_or_a_lost_frame():
    a, b = rest_pose(), rest_pose()
    b[0] += 100.0
    ests = ([estimate(n, a, INITIALIZED if n == 0 else TRACKING) for n in range(5)]
            + [estimate(5, a, LOST)]
            + [estimate(n, b, REINITIALIZED if n == 6 else TRACKING) for n in range(6, 12)])
    out = run(PoseSmoother(MODEL), ests)
    assert [o.frame for o in out] == list(range(12))
    for o in out[:5]:
        np.testing.assert_allclose(o.pose[:3], a[:3], atol=1e-9)
    assert out[5] is ests[5]  # the lost frame as tracked
    for o in out[6:]:
        np.testing.assert_allclose(o.pose[:3], b[:3], atol=1e-9)


def test_an_unscored_frame_is_reported_as_tracked():
    ests = [estimate(n, rest_pose(), score=None if n == 2 else 1.0) for n in range(5)]
    out = run(PoseSmoother(MODEL), ests)
    assert out[2] is ests[2]


def test_quaternion_signs_are_aligned_before_the_fit():
    p = moving_poses(9)
    flipped = p.copy()
    flipped[1::2, 3:7] *= -1  # the same rotations
    a = smooth_pose(p, np.arange(9) - 4.0, 4, SmoothingSettings())
    b = smooth_pose(flipped, np.arange(9) - 4.0, 4, SmoothingSettings())
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_local_fit_lowers_its_degree_to_what_the_frames_determine():
    vals = np.array([[1.0], [3.0]])
    assert local_fit(vals, np.array([-1.0, 0.0]), np.ones(2), degree=2)[0] == pytest.approx(3.0)
    assert local_fit(vals[:1], np.array([0.0]), np.ones(1), degree=2)[0] == pytest.approx(1.0)


def test_the_model_can_change_mid_run():
    from taichand.shape import HandShape

    big = HandModel(shape=HandShape(scale=1.2))
    sm = PoseSmoother(MODEL, SmoothingSettings(lag_frames=2))
    poses = moving_poses(6)
    out = [o for n, p in enumerate(poses[:3]) for o in sm.push(estimate(n, p))]
    sm.set_model(big)
    out += [o for n, p in enumerate(poses[3:], 3) for o in sm.push(estimate(n, p))] + sm.flush()
    np.testing.assert_allclose(out[-1].keypoints, big.keypoints(out[-1].pose))


@pytest.mark.parametrize("kwargs, name", [({"sigma_frames": -1}, "sigma_frames"), ({"sigma_frames": float("nan")}, "sigma_frames"),
                                          ({"lag_frames": -1}, "lag_frames"), ({"lag_frames": 1.5}, "lag_frames"),
                                          ({"angle_degree": 4}, "angle_degree"), ({"global_degree": True}, "global_degree")])
def test_bad_settings_are_refused_by_name(kwargs, name):
    with pytest.raises(ValueError, match=name):
        SmoothingSettings(**kwargs)


def test_window_offsets_are_source_frames():
    """A real-time run drops frames: the window weighs each pose by its source frame's distance.
    A linear trend sampled at uneven source frames still passes unchanged; numbered as if
    consecutive it would not."""
    frames = [0, 1, 2, 5, 6, 9, 10, 11, 14, 15]
    t = np.array(frames, np.float64)
    poses = np.tile(rest_pose(), (len(t), 1))
    poses[:, 0] = 0.2 * t * t  # a parabola in source time
    ests = [estimate(k, p) for k, p in enumerate(poses)]  # the tracker's count: 0..9
    sm = PoseSmoother(MODEL)
    out = [o for e, f in zip(ests, frames) for o in sm.push(e, f)] + sm.flush()
    np.testing.assert_allclose([o.pose[0] for o in out], poses[:, 0], atol=1e-6)
    naive = run(PoseSmoother(MODEL), ests)
    assert np.abs(np.array([o.pose[0] for o in naive]) - poses[:, 0]).max() > 0.5
