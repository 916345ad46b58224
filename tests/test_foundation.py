"""Pose vector, hand model, cameras, backend selection."""
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

import taichand
from taichand import pose as P
from taichand.camera import Camera, CameraRig, square_box
from taichand.hand import NUM_PRIMITIVES, SPHERE, CYLINDER, transform_normals

from .conftest import sample_poses


# ----------------------------------------------------------------------------- pose
def test_pose_layout_and_bounds():
    assert len(P.NAMES) == 27 and P.NAMES[:7] == ("tx", "ty", "tz", "qw", "qx", "qy", "qz")
    assert P.NAMES[7] == "thumb_base_flexion" and P.NAMES[-1] == "little_distal_flexion"
    assert np.all(P.LOWER < P.UPPER)
    rest = P.rest_pose()
    assert np.all(rest >= P.LOWER) and np.all(rest <= P.UPPER)
    assert P.LOWER[P.index("index_middle_flexion")] == 0.0 and P.UPPER[P.index("index_base_flexion")] == 1.6


@pytest.mark.parametrize("bad, match", [
    (np.zeros(26), r"shape \(\.\.\., 27\)"),
    (np.r_[np.zeros(3), np.zeros(4), np.zeros(20)], "quaternion"),
    (np.r_[np.nan, np.zeros(2), 1, 0, 0, 0, np.zeros(20)], "NaN"),
    (np.r_[np.inf, np.zeros(2), 1, 0, 0, 0, np.zeros(20)], "NaN or infinite"),
])
def test_pose_bad_input(bad, match):
    with pytest.raises(ValueError, match=match):
        P.check_poses(bad)


def test_quaternion_normalized_on_decode():
    x = P.rest_pose()
    x[3:7] = [2.0, 0, 0, 0]
    assert np.allclose(P.check_poses(x)[3:7], [1, 0, 0, 0])
    q = P.quat_from_axis_angle([1, 2, 3], 0.7)
    assert np.allclose(P.matrix_to_quat(P.quat_to_matrix(q)), q)


# ----------------------------------------------------------------------------- hand model
def test_model_structure(model):
    kinds = model.primitive_kind
    assert len(kinds) == NUM_PRIMITIVES == 36
    names = model.primitive_names
    palm = [n for n in names if n.startswith("palm")]
    assert len(palm) == 3 and kinds[names.index("palm")] == CYLINDER
    for f, cones, spheres in [("thumb", 2, 3), ("index", 3, 4), ("middle", 3, 4), ("ring", 3, 4), ("little", 3, 4)]:
        fk = [k for n, k in zip(names, kinds) if n.startswith(f + "_")]
        assert fk.count(CYLINDER) == cones and fk.count(SPHERE) == spheres
    # Cones: Eq. 1's e < 1 lives in the last row of Ts.
    cone = model.primitive_shape[names.index("index_cone0")]
    assert 0 < cone[3, 3] < 1


def test_hand_frame_conventions(model):
    kp = model.keypoints(P.rest_pose())
    assert np.allclose(kp[[8, 12, 16, 20], 2], 0, atol=1e-9) and abs(kp[4, 2]) < 10  # flat hand
    assert kp[12, 1] > kp[9, 1] > kp[0, 1]  # middle finger toward +y from the wrist
    assert kp[4, 0] < kp[8, 0] < kp[20, 0]  # thumb toward -x on a right hand
    x = P.rest_pose()
    x[P.index("index_base_flexion")] = 0.5
    assert model.keypoints(x)[8, 2] < -10  # flexion bends toward the palm (-z)
    x = P.rest_pose()
    x[P.index("middle_base_abduction")] = 0.3
    assert model.keypoints(x)[12, 0] < kp[12, 0] - 10  # abduction toward the thumb
    # p_world = t + R(q) p_hand
    x = P.rest_pose([10, 20, 30])
    x[3:7] = P.quat_from_axis_angle([0, 0, 1], np.pi / 2)
    assert np.allclose(model.keypoints(x), kp @ P.quat_to_matrix(x[3:7]).T + [10, 20, 30])


def test_keypoint_order_tips_farthest(model):
    kp = model.keypoints(P.rest_pose())
    assert kp.shape == (21, 3)
    for chain in ([1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], [13, 14, 15, 16], [17, 18, 19, 20]):
        d = np.linalg.norm(kp[chain] - kp[0], axis=1)
        assert np.all(np.diff(d) > 0), chain  # each chain walks away from the wrist, tip last
        assert np.argmax(d) == 3
    ref = model.reference_points(P.rest_pose([1, 2, 3]))
    assert ref.shape == (6, 3) and np.allclose(ref[5], [1, 2, 3]) and np.allclose(ref[:5], model.keypoints(P.rest_pose([1, 2, 3]))[[4, 8, 12, 16, 20]])


def test_model_size_settings():
    small = taichand.HandModel(scale=0.8)
    base = taichand.HandModel()
    assert np.allclose(small.keypoints(P.rest_pose()), 0.8 * base.keypoints(P.rest_pose()))
    long_index = taichand.HandModel(finger_lengths=(1, 1.2, 1, 1, 1))
    kp0, kp1 = base.keypoints(P.rest_pose()), long_index.keypoints(P.rest_pose())
    assert np.linalg.norm(kp1[8] - kp1[5]) == pytest.approx(1.2 * np.linalg.norm(kp0[8] - kp0[5]))
    assert np.allclose(kp1[12], kp0[12])
    with pytest.raises(ValueError, match="scale"):
        taichand.HandModel(scale=0)
    with pytest.raises(ValueError, match="finger_lengths"):
        taichand.HandModel(finger_lengths=(1, 1, 1))


def test_primitives_and_normals(model):
    prims = model.primitives(P.rest_pose())
    assert len(prims) == 36 and prims[0].name == "palm" and prims[0].transform.shape == (4, 4)
    # Normals under T via (T^-T)_3x3: an ellipsoid's normal matches its implicit gradient.
    T = model.primitive_transforms(P.rest_pose())[model.primitive_names.index("palm_cap_wrist")]
    n_unit = np.array([0.3, -0.5, 0.81])
    n_unit /= np.linalg.norm(n_unit)
    p_world = T @ np.append(n_unit, 1)
    Ti = np.linalg.inv(T)
    grad = (Ti[:3, :3].T @ (Ti @ p_world)[:3])
    assert np.allclose(transform_normals(T, n_unit), grad / np.linalg.norm(grad))
    with pytest.raises(ValueError, match="shape"):
        model.primitives(np.stack([P.rest_pose()] * 2))


def test_bounding_spheres_enclose(model, rng):
    x = sample_poses(rng, 3)
    c, r = model.bounding_spheres(x)
    T = model.primitive_transforms(x)
    for k, kind in enumerate(model.primitive_kind):
        u = rng.normal(size=(200, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        if kind == CYLINDER:
            u = np.concatenate([u[:, :2] / np.linalg.norm(u[:, :2], axis=1, keepdims=True), rng.uniform(0, 1, (200, 1))], 1)
        h = np.einsum("pij,nj->pni", T[:, k], np.c_[u, np.ones(200)])
        pts = h[..., :3] / h[..., 3:]
        assert np.all(np.linalg.norm(pts - c[:, k, None], axis=-1) <= r[k])


# ----------------------------------------------------------------------------- Taichi FK
def test_fk_numpy_vs_taichi(arch, model, rng):
    from taichand.fk import BatchedKinematics

    x = sample_poses(rng, 32, sigma_scale=5.0)
    x[:, :3] = rng.uniform(-300, 300, (32, 3))
    kin = BatchedKinematics(model, 32)
    kin.set_poses(x)
    kin.run()
    T = kin.primitive_transforms()
    ref = model.primitive_transforms(x)
    # Compare the images of the unit primitive's points, in mm.
    pts = np.array([[0, 0, 0, 1], [1, 0, 0, 1], [0, 1, 0, 1], [0, 0, 1, 1], [1, 0, 1, 1]], float)
    a = np.einsum("pkij,nj->pkni", T.astype(np.float64), pts)
    b = np.einsum("pkij,nj->pkni", ref, pts)
    a = a[..., :3] / a[..., 3:]
    b = b[..., :3] / b[..., 3:]
    assert np.abs(a - b).max() < 1e-4 * 1000  # see test below for the per-point bound in mm
    rel = np.abs(a - b).max() / np.abs(b).max()
    assert rel < 1e-6


def test_fk_taichi_keypoint_accuracy_mm(arch, model, rng):
    """Joint origins agree to 1e-4 mm near the origin (f32 has ~6e-5 mm resolution at 500 mm)."""
    from taichand.fk import BatchedKinematics

    x = sample_poses(rng, 16, sigma_scale=5.0)
    x[:, :3] = rng.uniform(-20, 20, (16, 3))
    kin = BatchedKinematics(model, 16)
    kin.set_poses(x)
    kin.run()
    J = kin.joints.to_numpy()[..., :3, 3]
    ref = model.joint_transforms(x)[..., :3, 3]
    assert np.abs(J - ref).max() < 1e-4


# ----------------------------------------------------------------------------- cameras
def _distorted_camera():
    cam = Camera.look_at("c", [400, -300, 250], [0, 0, 0], 640, 480, 50)
    return Camera("c", 640, 480, cam.K, cam.R, cam.t, [-0.21, 0.08, 0.001, -0.002, -0.01])


def test_project_matches_opencv(rng):
    cam = _distorted_camera()
    pts = rng.uniform(-100, 100, (500, 3))
    rvec, _ = cv2.Rodrigues(cam.R)
    ref, _ = cv2.projectPoints(pts, rvec, cam.t, cam.K, cam.dist)
    assert np.abs(cam.project(pts) - ref[:, 0]).max() < 1e-3
    assert np.all(np.isnan(cam.project(cam.centre + 0 * pts[:1])))


def test_calibration_round_trip(tmp_path):
    rig = CameraRig.ring(8)
    rig = CameraRig(rig.cameras[:-1] + [_distorted_camera()])
    path = tmp_path / "calibration.json"
    rig.save(path)
    back = CameraRig.load(path)
    for a, b in zip(rig, back):
        assert a.name == b.name and a.width == b.width and a.height == b.height
        for f in ("K", "R", "t", "dist"):
            assert np.array_equal(getattr(a, f), getattr(b, f))
    assert json.load(open(path))["units"] == "mm"


def test_ring_looks_at_target():
    rig = CameraRig.ring(8, radius=600, target=(10, 20, 30), width=320, height=240)
    assert len(rig) == 8
    for c in rig:
        uv = c.project(np.array([10.0, 20, 30]))
        assert np.allclose(uv, [(320 - 1) / 2, (240 - 1) / 2], atol=1e-6)
        assert np.linalg.norm(c.centre - [10, 20, 30]) == pytest.approx(600)


def test_zoom_maps_box_to_tile(rng):
    cam = Camera.look_at("c", [0, -500, 100], [0, 0, 0], 320, 240, 45)
    pts = rng.uniform(-60, 60, (50, 3))
    box = square_box(cam.project(pts), margin=0.1)
    tile = cam.zoom(box, 64)
    A = Camera.zoom_affine(box, 64)
    uv = cam.project(pts)
    assert np.allclose(tile.project(pts), uv @ A[:, :2].T + A[:, 2], atol=1e-6)
    t = tile.project(pts)
    assert t.min() > -0.5 and t.max() < 63.5  # the points fit in the tile
    # the zoomed camera skips the constructor's checks: it must still pass them
    again = Camera(tile.name, tile.width, tile.height, tile.K, tile.R, tile.t, tile.dist)
    assert np.array_equal(again.K, tile.K) and not tile.has_distortion


def test_roi_boxes_match_one_camera_at_a_time(rng):
    """roi_boxes projects all views at once; the same boxes as roi_box per camera, None for a
    camera that sees every point behind it, and the per-camera path for distorted cameras."""
    from taichand.cues import roi_box, roi_boxes

    pts = rng.uniform(-60, 60, (80, 3))
    front = [Camera.look_at(f"c{k}", [400 * np.cos(a), 400 * np.sin(a), 80], [0, 0, 0], 320, 240, 50)
             for k, a in enumerate(np.linspace(0, 2, 3))]
    behind = Camera("behind", 320, 240, front[0].K, front[0].R, front[0].t - [0, 0, 2000])
    distorted = Camera("d", 320, 240, front[1].K, front[1].R, front[1].t, [0.1, 0, 0, 0, 0])
    for cams in (front + [behind], front + [distorted]):
        got, ref = roi_boxes(cams, pts, 0.15), [roi_box(c, pts, 0.15) for c in cams]
        for g, r in zip(got, ref):
            assert (g is None and r is None) or np.allclose(g, r, rtol=0, atol=1e-9)
    assert roi_boxes(front + [behind], pts)[-1] is None


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["cameras"][0].pop("K"), "missing key"),
    (lambda d: d["cameras"][0].update(R=[[1, 0, 0], [0, 2, 0], [0, 0, 1]]), "not a rotation"),
    (lambda d: d["cameras"][0].update(t=[0, float("nan"), 0]), "NaN"),
    (lambda d: d["cameras"][0].update(width=0), "width"),
    (lambda d: d.pop("cameras"), "cameras"),
    (lambda d: d["cameras"][0].update(K=[[1, 0], [0, 1]]), r"K must have shape"),
])
def test_calibration_bad_input(tmp_path, edit, match):
    d = CameraRig.ring(2).to_dict()
    edit(d)
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match=match):
        CameraRig.load(path)


def test_calibration_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="calibration"):
        CameraRig.load(tmp_path / "nope.json")


# ----------------------------------------------------------------------------- backend
def test_backend_names():
    with pytest.raises(ValueError, match="valid names are auto, cpu, vulkan, cuda"):
        taichand.init("opengl-es")


def test_backend_init_twice_is_harmless(cpu):
    import taichi as ti

    f = ti.field(ti.f32, 4)
    f.fill(3.0)
    assert taichand.init("cpu") == "cpu"
    assert f.to_numpy().sum() == 12.0


def test_backend_missing_raises(cpu):
    if taichand.backend.available("cuda"):
        try:
            taichand.init("cuda")
            pytest.skip("CUDA exists on this machine: no missing backend to test")
        except taichand.BackendUnavailable:
            pass
        finally:
            taichand.init("cpu")
    else:
        with pytest.raises(taichand.BackendUnavailable, match="cuda"):
            taichand.init("cuda")


def test_source_position_memo_is_taichis_own_text(cpu):
    """init memoizes Taichi's per-node source excerpts (a warm start's main cost): every string it
    hands back while tracing is the one Taichi's own formatter builds, and a compile error still
    points at the line with Taichi's caret."""
    import taichi as ti
    from taichi.lang.ast import ast_transformer_utils as tu

    memo = tu.ASTTransformerContext.get_pos_info
    assert getattr(memo, "_taichand_memo", False), "taichand.init did not install the memo"
    checks = []

    def checking(self, node):
        got = memo(self, node)
        checks.append(got == memo._taichand_original(self, node))
        return got

    @ti.func
    def twice(x):
        return 2.0 * x

    @ti.kernel
    def traced(a: ti.types.ndarray(ti.f32, ndim=1)):
        for i in a:
            for t in ti.static(range(3)):
                a[i] += twice(a[i]) + t

    @ti.kernel
    def broken(a: ti.types.ndarray(ti.f32, ndim=1)):
        for i in a:
            a[i] = undefined_name  # noqa: F821

    a = ti.ndarray(ti.f32, 4)
    a.fill(1.0)
    tu.ASTTransformerContext.get_pos_info = checking
    try:
        traced(a)
        n_traced = len(checks)
        with pytest.raises(ti.TaichiCompilationError) as err:
            broken(a)
    finally:
        tu.ASTTransformerContext.get_pos_info = memo
    assert n_traced > 20 and all(checks), f"{checks.count(False)} of {len(checks)} excerpts differ"
    assert np.allclose(a.to_numpy(), 32.0)  # a += 2a + t for t = 0, 1, 2: 1 -> 3 -> 10 -> 32
    message = str(err.value)
    assert "undefined_name" in message and "^" in message


def test_backend_env_override_and_no_init_at_import():
    code = ("import taichi.lang.impl as impl, taichand; "
            "assert impl.get_runtime().prog is None, 'imported taichand initialized Taichi'; "
            "print(taichand.init())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "TAICHAND_ARCH": "cpu"}, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "cpu"


def test_ndarrays_of_a_replaced_program_never_free_the_next_programs(cpu):
    """backend.reset / taichand.init retire the live ndarrays of the program they replace (backend._retire_ndarrays):
    their __del__ must not ask the new program to delete an array that happens to sit at the
    same address. New arrays are not retired and stay usable after the old ones are collected."""
    import gc

    import taichi as ti

    import taichand

    from taichand import backend

    old = [ti.ndarray(ti.f32, (4,)) for _ in range(8)]
    taichand.init("cpu")  # the same arch again: nothing is replaced, nothing retired
    assert not any(a.__dict__.get("_taichand_retired") for a in old)
    backend.reset()
    taichand.init("cpu")
    assert all(a.__dict__.get("_taichand_retired") for a in old)
    new = [ti.ndarray(ti.f32, (4,)) for _ in range(8)]
    for b in new:
        b.fill(2.0)
    assert not any(b.__dict__.get("_taichand_retired") for b in new)
    del old
    gc.collect()
    assert all(np.all(b.to_numpy() == 2.0) for b in new)
    from taichi.lang._ndarray import ScalarNdarray

    assert getattr(ScalarNdarray.__del__, "_taichand_retire", False)


def test_importing_without_home_does_not_abort():
    """Taichi aborts the process at import when $HOME is unset; taichand gives it the account's
    home first, so a service or a stripped environment can import and initialize it."""
    env = {k: v for k, v in os.environ.items() if k != "HOME"}
    r = subprocess.run([sys.executable, "-c", "import os, taichand; taichand.init('cpu'); print('HOME', os.environ['HOME'])"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "HOME /" in r.stdout, r.stderr[-2000:]
