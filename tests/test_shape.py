"""Hand shape as data (taichand.shape): hand.json, bounds, the device table builder and FK with
per-particle shapes against the numpy reference, and calibration on a short synthetic clip."""
import json
from dataclasses import replace

import numpy as np
import pytest

from taichand.fk import BatchedKinematics
from taichand.hand import HandModel
from taichand.shape import FINGERS, HandShape, group_indices, search_bounds, valid_bounds

from .conftest import sample_poses
from .reference import shape_ref


def random_shapes(n, seed=0):
    rng = np.random.default_rng(seed)
    return [HandShape.random(rng) for _ in range(n)]


def test_hand_json_round_trip(tmp_path):
    shape = random_shapes(1, seed=3)[0]
    path = shape.save(tmp_path / "hand.json")
    again = HandShape.load(path)
    np.testing.assert_allclose(again.to_vector(), shape.to_vector(), rtol=0, atol=1e-12)
    assert json.loads(path.read_text())["fingers"]["thumb"]["base"] == list(shape.bases[0])
    assert not list(tmp_path.glob("*.part"))


def test_hand_json_partial_file_takes_the_defaults(tmp_path):
    p = tmp_path / "hand.json"
    p.write_text(json.dumps({"scale": 1.1, "fingers": {"index": {"lengths": [45, 26, 21]}}}))
    s = HandShape.load(p)
    assert s.scale == 1.1 and s.lengths[1] == (45.0, 26.0, 21.0)
    assert s.lengths[2] == HandShape().lengths[2] and s.palm == HandShape().palm


@pytest.mark.parametrize("content, field", [
    ({"fingers": {"index": {"lengths": [41, -3, 20]}}}, r"fingers\.index\.lengths\[1\]"),
    ({"fingers": {"thumb": {"base": [-24, -28, 40]}}}, r"fingers\.thumb\.base\[2\]"),
    ({"fingers": {"ring": {"lengths": [41, 20]}}}, r"fingers\.ring\.lengths"),
    ({"fingers": {"little": {"radius_scale": "big"}}}, r"fingers\.little\.radius_scale"),
    ({"palm": {"width": 300}}, r"palm\.width"),
    ({"scale": 0}, r"scale"),
    ({"fingers": {"pinky": {}}}, r"fingers"),
    ({"colour": "blue"}, r"unknown field"),
    ({"format": "other/2"}, r"format"),
])
def test_bad_hand_json_is_rejected_with_the_field_named(tmp_path, content, field):
    p = tmp_path / "hand.json"
    p.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=field):
        HandShape.load(p)


def test_unreadable_hand_json(tmp_path):
    p = tmp_path / "hand.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        HandShape.load(p)
    with pytest.raises(ValueError, match="cannot read"):
        HandShape.load(tmp_path / "missing.json")


def test_random_hands_stay_in_the_documented_ranges():
    base = HandShape()
    for s in random_shapes(50, seed=1):
        L = np.asarray(s.lengths) / np.asarray(base.lengths)
        assert np.all((L >= 0.85 - 1e-9) & (L <= 1.15 + 1e-9))
        d = np.abs(np.asarray(s.bases) - np.asarray(base.bases))
        assert np.all(d[1:, :2] <= 8 + 1e-9) and np.all(d[1:, 2] <= 4 + 1e-9) and np.all(d[0] <= 10 + 1e-9)
        r = np.rad2deg(np.abs(np.asarray(s.base_rotations) - np.asarray(base.base_rotations)))
        assert np.all(r[0] <= 15 + 1e-9) and np.all(r[1:] == 0)
    a, b = random_shapes(2, seed=7)
    assert a == random_shapes(1, seed=7)[0] and a != b


def test_search_bounds_contain_the_random_range_and_respect_validity():
    lo, hi = search_bounds(HandShape())
    vlo, vhi = valid_bounds()
    assert np.all(lo >= vlo) and np.all(hi <= vhi) and np.all(lo <= hi)
    free = group_indices("all")
    assert np.all(hi[free] > lo[free])
    fixed = np.setdiff1d(np.arange(len(lo)), free)
    assert np.all(lo[fixed] == hi[fixed])  # scale and the fingers' base rotations
    for s in random_shapes(20, seed=2):
        x = s.to_vector()
        assert np.all((x >= lo - 1e-9) & (x <= hi + 1e-9))
    assert sorted(np.concatenate([group_indices(g) for g in ("palm",) + FINGERS]).tolist()) == sorted(free.tolist())


def test_host_tables_match_the_reference():
    for s in [HandShape()] + random_shapes(4, seed=5):
        m = HandModel(shape=s)
        jf, C = shape_ref.tables(s)
        np.testing.assert_allclose(m.joint_fixed, jf, atol=1e-9)
        np.testing.assert_allclose(m.primitive_shape, C, atol=1e-9)


def test_scale_and_finger_lengths_fold_into_the_shape():
    m = HandModel(scale=0.9, finger_lengths=(1, 1.1, 1, 1, 1))
    s = m.effective_shape
    assert s.scale == pytest.approx(0.9) and s.lengths[1][0] == pytest.approx(41.0 * 1.1)
    assert HandModel(shape=s).joint_fixed == pytest.approx(m.joint_fixed)


def test_device_tables_and_kinematics_per_particle_shape(arch):
    """Four shapes, eight poses (pose p with shape p mod 4): the device-built tables and the
    posed primitives against the reference."""
    model = HandModel()
    shapes = random_shapes(4, seed=11)
    poses = sample_poses(np.random.default_rng(12), 8, sigma_scale=2.0)
    kin = BatchedKinematics(model, 8, num_shapes=4)
    kin.set_shapes(np.stack([s.to_vector() for s in shapes]))
    jf, ps = kin.tables.joint_fixed.to_numpy(), kin.tables.prim_shape.to_numpy()
    for i, s in enumerate(shapes):
        rjf, rC = shape_ref.tables(s)
        np.testing.assert_allclose(jf[i], rjf, atol=2e-5)
        np.testing.assert_allclose(ps[i, :, 0], rC, atol=2e-5)
        np.testing.assert_allclose(ps[i, :, 1] @ ps[i, :, 0], np.broadcast_to(np.eye(4), (36, 4, 4)), atol=2e-5)
    kin.set_poses(poses)
    kin.run()
    T = kin.primitive_transforms()
    for p in range(8):
        np.testing.assert_allclose(T[p], shape_ref.primitive_transforms(shapes[p % 4], model, poses[p]), atol=2e-3)


def test_set_shapes_rejects_bad_arrays(cpu):
    kin = BatchedKinematics(HandModel(), 4, num_shapes=2)
    with pytest.raises(ValueError, match="shapes must be"):
        kin.set_shapes(np.zeros((3, 54)))
    with pytest.raises(ValueError, match="num_shapes"):
        BatchedKinematics(HandModel(), 2, num_shapes=3)


def test_left_hand_is_the_right_hands_mirror_image(arch):
    """HandModel(side="left"): its posed primitives, on the host and from the device tables
    (also per-particle shapes), are the reference's definition, the right hand built in the hand
    frame and mirrored there (x -> -x), then placed by the pose; the angles keep their meaning,
    so the thumb of a left hand at rest lies on the hand frame's +x side."""
    from taichand import pose as P

    left, right = HandModel(side="left"), HandModel()
    poses = sample_poses(np.random.default_rng(3), 6, sigma_scale=2.0)
    for p in poses:
        np.testing.assert_allclose(left.primitive_transforms(p), shape_ref.primitive_transforms(HandShape(), left, p, "left"),
                                   atol=1e-9)
    kp = left.keypoints(P.rest_pose())
    assert kp[4, 0] > 20.0 and right.keypoints(P.rest_pose())[4, 0] < -20.0  # thumb tips on either side
    shapes = random_shapes(2, seed=4)
    kin = BatchedKinematics(left, 6, num_shapes=2)
    kin.set_shapes(np.stack([s.to_vector() for s in shapes]))
    kin.set_poses(poses)
    kin.run()
    T = kin.primitive_transforms()
    for i, p in enumerate(poses):
        np.testing.assert_allclose(T[i], shape_ref.primitive_transforms(shapes[i % 2], left, p, "left"), atol=2e-3)
    with pytest.raises(ValueError, match="side"):
        HandModel(side="both")


def test_left_hand_renders_as_the_mirror_of_the_right(cpu):
    """The renderer with a left hand's mirrored tables: the left hand at the mirrored pose, seen
    by the mirrored camera, is the right hand's image flipped left to right (silhouette and
    depth): what a mirror shows is what a left hand looks like."""
    from taichand import pose as P
    from taichand.camera import Camera, CameraRig
    from taichand.synth import SceneRenderer, SyntheticSequence, kinect_rig

    S = np.diag([-1.0, 1.0, 1.0])
    cam = kinect_rig(azimuth_deg=40.0).cameras[0]
    K = cam.K.copy()
    K[0, 2] = cam.width - 1 - K[0, 2]
    mirrored = Camera(cam.name, cam.width, cam.height, K, S @ cam.R @ S, S @ cam.t)
    for n in (0, 150):
        pose = SyntheticSequence(HandModel(), CameraRig([cam]), num_frames=n + 1).poses[n]
        pm = pose.copy()
        pm[:3] = S @ pose[:3]
        pm[3:7] = P.matrix_to_quat(S @ P.quat_to_matrix(pose[3:7]) @ S)
        right, left = SceneRenderer(HandModel(), CameraRig([cam])), SceneRenderer(HandModel(side="left"), CameraRig([mirrored]))
        a = right.observations(pose)[0].skin > 0
        b = left.observations(pm)[0].skin > 0
        assert a.sum() > 2000
        assert (np.fliplr(a) != b).sum() <= 0.002 * a.sum(), (np.fliplr(a) != b).sum()
        za, zb = np.fliplr(right.last_z[0]), left.last_z[0]
        both = np.isfinite(za) & np.isfinite(zb)
        assert np.abs(za[both] - zb[both]).max() < 0.05
