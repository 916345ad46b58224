"""Inputs: video files through the frame sources, undistortion of distorted cameras, and RGB frames
(skin detection + Canny, no masks) through the tracker."""
import json
import re

import cv2
import numpy as np
import pytest

from taichand.camera import Camera, CameraRig
from taichand.cues import Undistorter, observe
from taichand.io import CaptureSource, Dataset, DatasetError

W, H, FRAMES, FPS = 64, 48, 5, 10.0


def small_rig(n=2, width=W, height=H):
    K = [[60.0, 0, (width - 1) / 2], [0, 60.0, (height - 1) / 2], [0, 0, 1]]
    return CameraRig([Camera(f"cam{i}", width, height, K, t=[0, 0, 500.0]) for i in range(n)])


def frame_rgb(cam: int, n: int, width=W, height=H) -> np.ndarray:
    """Grey background with a camera-specific tint and a saturated red square whose position encodes
    the frame index: the colour order and which frame came back can be read off the decoded image."""
    img = np.empty((height, width, 3), np.uint8)
    img[:] = (60 + 40 * cam, 90, 120)
    x0 = 4 + 8 * n
    img[16:32, x0:x0 + 8] = (230, 20, 20)
    return img


def red_square_x(img: np.ndarray) -> float:
    red = (img[..., 0].astype(int) - img[..., 2].astype(int)) > 100
    ys, xs = np.nonzero(red)
    assert len(xs) > 40, "no red square found in the decoded frame"
    return float(xs.mean())


def write_video(path, frames_rgb, fps=FPS):
    h, w = frames_rgb[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write mp4v video (no FFMPEG video I/O)")
    for f in frames_rgb:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def check_frame(images, n, rig):
    assert len(images) == len(rig)
    for v, (img, cam) in enumerate(zip(images, rig)):
        assert img.shape == (cam.height, cam.width, 3) and img.dtype == np.uint8
        want = frame_rgb(v, n)
        # mp4v is lossy: a few grey levels on average, the square's edges worst.
        assert np.abs(img.astype(int) - want).mean() < 8, (v, n)
        assert red_square_x(img) == pytest.approx(red_square_x(want), abs=1.0)  # RGB order, frame n


# ----------------------------------------------------------------------------- video sources
def test_capture_source_reads_video_files_in_lockstep(tmp_path):
    rig = small_rig(2)
    paths = [write_video(tmp_path / f"cam{v}.mp4", [frame_rgb(v, n) for n in range(FRAMES)]) for v in range(2)]
    src = CaptureSource(rig, [str(p) for p in paths])
    assert len(src) == FRAMES and src.fps == pytest.approx(FPS)
    frames = list(src)
    assert [f.index for f in frames] == list(range(FRAMES))
    for f in frames:
        assert f.masks is None and f.edges is None
        check_frame(f.images, f.index, rig)


def test_dataset_reads_rgb_mp4_with_random_access(tmp_path):
    rig = small_rig(2)
    rig.save(tmp_path / "calibration.json")
    for v, cam in enumerate(rig):
        (tmp_path / cam.name).mkdir()
        write_video(tmp_path / cam.name / "rgb.mp4", [frame_rgb(v, n) for n in range(FRAMES)])
    ds = Dataset(tmp_path)
    assert len(ds) == FRAMES and ds.fps == pytest.approx(FPS) and ds.has_rgb
    for n in (3, 1, 4, 0):  # out of order: the reader seeks
        f = ds.frame(n)
        assert f.index == n and f.masks is None
        check_frame(f.images, n, rig)
    assert [f.index for f in ds] == list(range(FRAMES))
    with pytest.raises(IndexError, match="out of range"):
        ds.frame(FRAMES)


def write_png_dataset(root, rig, frames=FRAMES):
    rig.save(root / "calibration.json")
    for v, cam in enumerate(rig):
        (root / cam.name / "rgb").mkdir(parents=True)
        for n in range(frames):
            cv2.imwrite(str(root / cam.name / "rgb" / f"{n:06d}.png"), cv2.cvtColor(frame_rgb(v, n), cv2.COLOR_RGB2BGR))


def test_dataset_reads_ahead_in_order_and_fails_at_the_bad_frame(tmp_path):
    rig = small_rig(2)
    write_png_dataset(tmp_path, rig)
    ds = Dataset(tmp_path)
    for ahead in (0, 1, 3):
        frames = list(ds.frames(ahead=ahead))
        assert [f.index for f in frames] == list(range(FRAMES))
        for f in frames:  # PNG is lossless: the very pixels written
            assert all(np.array_equal(img, frame_rgb(v, f.index)) for v, img in enumerate(f.images))
    assert [f.index for f in ds.frames(start=2, ahead=2)] == list(range(2, FRAMES))
    it = iter(ds)  # stopping early leaves nothing running or queued behind
    assert next(it).index == 0
    it.close()
    # A frame that cannot be read fails where it would be yielded, after every frame before it.
    (tmp_path / "cam1" / "rgb" / "000003.png").write_bytes(b"not a png")
    got = []
    with pytest.raises(DatasetError, match="000003"):
        for f in ds:
            got.append(f.index)
    assert got == [0, 1, 2]
    with pytest.raises(ValueError, match="read-ahead"):
        next(ds.frames(ahead=-1))


def test_capture_source_bad_input(tmp_path):
    rig = small_rig(2)
    good = write_video(tmp_path / "a.mp4", [frame_rgb(0, n) for n in range(FRAMES)])
    short = write_video(tmp_path / "b.mp4", [frame_rgb(1, n) for n in range(FRAMES - 2)])
    big = write_video(tmp_path / "c.mp4", [frame_rgb(1, n, 96, 64) for n in range(FRAMES)])
    garbage = tmp_path / "d.mp4"
    garbage.write_bytes(b"not a video" * 100)
    with pytest.raises(DatasetError, match=r"different frame counts \[5, 3\]"):
        CaptureSource(rig, [str(good), str(short)])
    with pytest.raises(DatasetError, match="cannot open video .*missing.mp4"):
        CaptureSource(rig, [str(good), str(tmp_path / "missing.mp4")])
    with pytest.raises(DatasetError, match="cannot open video .*d.mp4"):
        CaptureSource(rig, [str(good), str(garbage)])
    with pytest.raises(DatasetError, match="1 sources given but the calibration has 2 cameras"):
        CaptureSource(rig, [str(good)])
    src = CaptureSource(rig, [str(good), str(big)])
    with pytest.raises(DatasetError, match="camera 'cam1': frame is 96x64 but calibration says 64x48"):
        next(iter(src))


def test_dataset_video_bad_input(tmp_path):
    rig = small_rig(2)
    rig.save(tmp_path / "calibration.json")
    for v, cam in enumerate(rig):
        (tmp_path / cam.name).mkdir()
        write_video(tmp_path / cam.name / "rgb.mp4", [frame_rgb(v, n) for n in range(FRAMES - v)])
    with pytest.raises(DatasetError, match="camera 'cam1' has 4 frames, others have 5"):
        Dataset(tmp_path)
    (tmp_path / "cam1" / "rgb.mp4").write_bytes(b"\0" * 1000)
    with pytest.raises(DatasetError, match="cannot open video .*cam1.*rgb.mp4"):
        Dataset(tmp_path)
    write_video(tmp_path / "cam1" / "rgb.mp4", [frame_rgb(1, n, 96, 64) for n in range(FRAMES)])
    ds = Dataset(tmp_path)
    with pytest.raises(DatasetError, match="camera 'cam1' frame 0: image is 96x64 but calibration says 64x48"):
        ds.frame(0)


# ----------------------------------------------------------------------------- malformed datasets
def dataset_error(root) -> str:
    """The one-line DatasetError that reading ``root`` raises."""
    with pytest.raises(DatasetError) as e:
        Dataset(root)
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


@pytest.mark.parametrize("folder, files, match", [
    ("depth", [f"{n:06d}.npy" for n in range(6)],
     r"cam1/depth holds 6 \.npy files but no PNGs: depth must be single-channel 16-bit PNGs of millimetres"),
    ("depth", [], r"camera 'cam1': .*cam1/depth is empty: depth must be .*16-bit PNGs"),
    ("depth", [".DS_Store"], r"cam1/depth is empty"),
    ("mask", ["000000.gif", "000001.gif", "notes.txt"], r"cam1/mask holds 2 \.gif files, 1 \.txt file but no images"),
    ("edges", ["000000", "000001"], r"cam1/edges holds 2 files without an extension but no images"),
])
def test_dataset_folder_without_usable_frames_is_an_error(tmp_path, folder, files, match):
    """A depth/ (or mask/, edges/) that holds no frame the reader takes is not silently skipped."""
    write_png_dataset(tmp_path, small_rig(2))
    (tmp_path / "cam1" / folder).mkdir()
    for name in files:
        (tmp_path / "cam1" / folder / name).write_bytes(b"\0" * 16)
    assert re.search(match, dataset_error(tmp_path))


def test_dataset_accepts_empty_mask_folders_and_ignores_hidden_files(tmp_path):
    rig = small_rig(2)
    write_png_dataset(tmp_path, rig)
    for cam in rig:  # what DatasetWriter leaves for frames without masks or edges
        (tmp_path / cam.name / "mask").mkdir()
        (tmp_path / cam.name / "edges").mkdir()
    (tmp_path / "cam0" / "rgb" / ".DS_Store").write_bytes(b"\0")
    ds = Dataset(tmp_path)
    assert len(ds) == FRAMES and ds.frame(0).masks is None and ds.depth_cameras == []


def test_dataset_frames_are_in_numeric_order(tmp_path):
    rig = small_rig(1)
    rig.save(tmp_path / "calibration.json")
    (tmp_path / "cam0" / "rgb").mkdir(parents=True)
    for n in range(12):  # unpadded: as text, 10.png and 11.png would come before 2.png
        cv2.imwrite(str(tmp_path / "cam0" / "rgb" / f"{n}.png"), cv2.cvtColor(frame_rgb(0, n), cv2.COLOR_RGB2BGR))
    ds = Dataset(tmp_path)
    assert [p.name for p in ds.rgb["cam0"]] == [f"{n}.png" for n in range(12)]
    assert np.array_equal(ds.frame(2).images[0], frame_rgb(0, 2))
    # Names with text around the number: the same order.
    for n in range(12):
        (tmp_path / "cam0" / "rgb" / f"{n}.png").rename(tmp_path / "cam0" / "rgb" / f"frame_{n}.png")
    assert [p.name for p in Dataset(tmp_path).rgb["cam0"]] == [f"frame_{n}.png" for n in range(12)]


@pytest.mark.parametrize("extra, match", [
    (["thumbnail.png"], r"cam0/rgb holds frames named by number \(000000.png \.\.\.\) and thumbnail.png, "
                        r"which would be read as a frame: move it out"),
    (["a.jpg", "b.png"], r"and a.jpg, b.png, which would be read as frames: move them out"),
    (["1.png"], r"camera 'cam0': 000001.png and 1.png in .*cam0/rgb are both frame 1"),
    (["000002.jpg"], r"000002.(png|jpg) and 000002.(png|jpg) in .* are both frame 2"),
])
def test_dataset_stray_file_among_numbered_frames_is_an_error(tmp_path, extra, match):
    write_png_dataset(tmp_path, small_rig(1))
    for name in extra:
        cv2.imwrite(str(tmp_path / "cam0" / "rgb" / name), np.zeros((H, W, 3), np.uint8))
    assert re.search(match, dataset_error(tmp_path))


def test_dataset_frames_are_paired_by_number(tmp_path):
    """A frame dropped in one folder, or a camera numbered from elsewhere, is named, not silently
    paired with the next frame by position; unnumbered names are paired by order."""
    rig = small_rig(2)
    write_png_dataset(tmp_path, rig)
    masks = tmp_path / "cam0" / "mask"
    masks.mkdir()
    numbers = [n for n in range(FRAMES + 1) if n != 3]  # frame 3's mask dropped: the counts agree
    for n in numbers:
        cv2.imwrite(str(masks / f"{n:06d}.png"), np.zeros((H, W), np.uint8))
    assert re.search(r"cam0/mask/000004.png is frame 4 where cam0/rgb/000003.png is frame 3: multiframes are "
                     r"paired by frame number", dataset_error(tmp_path))
    for n in numbers:
        (masks / f"{n:06d}.png").unlink()
    cam1 = tmp_path / "cam1" / "rgb"
    for n in reversed(range(FRAMES)):
        (cam1 / f"{n:06d}.png").rename(cam1 / f"{n + 100:06d}.png")
    assert re.search(r"cam1/rgb/000100.png is frame 100 where cam0/rgb/000000.png is frame 0", dataset_error(tmp_path))
    for n in range(FRAMES):
        (cam1 / f"{n + 100:06d}.png").rename(cam1 / f"frame_{chr(97 + n)}.png")
    ds = Dataset(tmp_path)
    assert len(ds) == FRAMES and np.array_equal(ds.frame(2).images[1], frame_rgb(1, 2))


@pytest.mark.parametrize("field, value, match", [
    ("width", None, r"camera 'cam0': width must be a positive integer, got None"),
    ("width", [64], r"camera 'cam0': width must be a positive integer, got \[64\]"),
    ("height", "48", r"camera 'cam0': height must be a positive integer, got '48'"),
    ("height", 47.5, r"camera 'cam0': height must be a positive integer, got 47.5"),
    ("dist", {"k1": 0.1}, r"camera 'cam0': dist must be 4 or 5 numbers \(k1,k2,p1,p2\[,k3\]\), got \{'k1': 0.1\}"),
    ("dist", ["a", "b", "c", "d"], r"camera 'cam0': dist must be 4 or 5 numbers"),
    ("dist", [[0, 0], [0]], r"camera 'cam0': dist must be 4 or 5 numbers"),
    ("dist", None, r"camera 'cam0': dist must be 4 or 5 numbers"),
    ("K", [[60, 0, "a"], [0, 60, 23.5], [0, 0, 1]], r"camera 'cam0': K must be numeric with shape \(3, 3\)"),
    ("R", [["1", 0, 0], [0, 1, 0], [0, 0, 1]], r"camera 'cam0': R must be numeric with shape \(3, 3\)"),
    ("t", ["0", "0", "500"], r"camera 'cam0': t must be numeric with shape \(3,\)"),
])
def test_calibration_field_of_the_wrong_type_is_a_one_line_error(tmp_path, field, value, match):
    write_png_dataset(tmp_path, small_rig(2))
    d = json.loads((tmp_path / "calibration.json").read_text())
    d["cameras"][0][field] = value
    (tmp_path / "calibration.json").write_text(json.dumps(d))
    assert re.search(match, dataset_error(tmp_path))


def test_rotation_printed_with_few_decimals_is_made_orthonormal():
    cam = Camera.look_at("c", [300, -400, 200], [0, 0, 0], W, H)
    assert np.abs(cam.R @ cam.R.T - np.eye(3)).max() < 1e-12
    assert np.array_equal(Camera("c", W, H, cam.K, cam.R, cam.t).R, cam.R)  # an exact one is kept bit for bit
    rounded = np.round(cam.R, 4)
    assert np.abs(rounded @ rounded.T - np.eye(3)).max() > 1e-6  # what atol=1e-6 rejected
    R = Camera("c", W, H, cam.K, rounded, cam.t).R
    assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12 and np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(R - cam.R).max() < 1e-4
    for bad in (1.1 * cam.R, np.diag([1.0, 1.0, -1.0]) @ cam.R, 1.001 * rounded):
        with pytest.raises(ValueError, match="camera 'c': R is not a rotation matrix"):
            Camera("c", W, H, cam.K, bad, cam.t)


def test_calibration_in_metres_without_units_is_an_error(tmp_path):
    write_png_dataset(tmp_path, small_rig(3))
    metres = CameraRig([Camera.look_at(f"cam{i}", [0.6 * np.cos(a), 0.6 * np.sin(a), 0.2], [0, 0, 0], W, H)
                        for i, a in enumerate((0.0, 2.0, 4.0))])
    d = metres.to_dict()
    del d["units"]
    (tmp_path / "calibration.json").write_text(json.dumps(d))
    assert re.search(r"calibration.json: the cameras' centres are all within 1.0\d mm of each other, which looks like "
                     r"t in metres: give t in millimetres and add \"units\": \"mm\"", dataset_error(tmp_path))
    d["units"] = "mm"  # said so: taken as given
    (tmp_path / "calibration.json").write_text(json.dumps(d))
    assert len(Dataset(tmp_path).rig) == 3
    millimetres = CameraRig([Camera(c.name, W, H, c.K, c.R, 1000 * c.t) for c in metres]).to_dict()
    del millimetres["units"]  # no units, but centres a metre apart: read as mm
    (tmp_path / "calibration.json").write_text(json.dumps(millimetres))
    assert len(Dataset(tmp_path).rig) == 3


@pytest.mark.parametrize("name, content, match", [
    ("init_pose.json", {"pose": {"a": 1}}, r"init_pose.json: 'pose' must be a list of 27 numbers, got \{'a': 1\}"),
    ("init_pose.json", {"pose": "abc"}, r"init_pose.json: 'pose' must be a list of 27 numbers, got 'abc'"),
    ("init_pose.json", {"pose": [[0.0] * 20, [0.0] * 7]}, r"init_pose.json: 'pose' must be a list of 27 numbers"),
    ("init_pose.json", {"pose": [0.0] * 26 + [None]}, r"init_pose.json: 'pose' must be a list of 27 numbers"),
    ("init_pose.json", [0.0] * 27, r"init_pose.json: expected \{\"pose\": \[27 numbers\]\}, got a JSON list"),
    ("init_pose.json", {"Pose": [0.0] * 27}, r"init_pose.json: expected \{\"pose\": \[27 numbers\]\}, got no 'pose'"),
    ("groundtruth.json", [[0.0] * 27] * FRAMES, r"groundtruth.json: expected an object with 'poses' .*, got a JSON list"),
    ("groundtruth.json", 3, r"groundtruth.json: expected an object .*, got a JSON number"),
    ("groundtruth.json", {"poses": {"a": 1}}, r"groundtruth.json: 'poses' is not an array of numbers"),
    ("groundtruth.json", {"poses": [["0"] * 27] * FRAMES}, r"groundtruth.json: 'poses' is not an array of numbers"),
])
def test_malformed_pose_files_are_one_line_errors(tmp_path, name, content, match):
    write_png_dataset(tmp_path, small_rig(1))
    (tmp_path / name).write_text(json.dumps(content))
    assert re.search(match, dataset_error(tmp_path))


# ----------------------------------------------------------------------------- undistortion
DIST = np.array([-0.28, 0.09, 0.0015, -0.001, 0.0])


def distorted_camera(dist=DIST):
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    return Camera("d", 320, 240, K, dist=dist)


IDEAL_PX = np.array([[40.0, 30.0], [283.3, 41.7], [57.2, 211.4], [270.0, 200.5], [159.5, 119.5], [105.6, 150.2]])


def projections(cam):
    """Ideal-pinhole pixels IDEAL_PX and where the distorted camera sees the same rays (cv2.projectPoints)."""
    K = cam.K
    rays = np.c_[(IDEAL_PX - K[:2, 2]) / np.diag(K)[:2], np.ones(len(IDEAL_PX))]  # camera frame, z = 1
    zero = np.zeros(3)
    ideal = cv2.projectPoints(rays, zero, zero, K, np.zeros(5))[0].reshape(-1, 2)
    dist = cv2.projectPoints(rays, zero, zero, K, cam.dist)[0].reshape(-1, 2)
    assert np.allclose(ideal, IDEAL_PX, atol=1e-6)
    assert np.allclose(cam.project(rays), dist, atol=1e-6)  # the project's model is OpenCV's
    return ideal, dist


def gaussian_dot(shape, centre, sigma=1.2):
    yy, xx = np.mgrid[:shape[0], :shape[1]]
    return np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * sigma * sigma)).astype(np.float32)


def centroid(img, near, r=6):
    x0, y0 = int(round(near[0])), int(round(near[1]))
    win = img[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1].astype(np.float64)
    yy, xx = np.mgrid[y0 - r:y0 + r + 1, x0 - r:x0 + r + 1]
    assert win.sum() > 0, f"nothing near {near}"
    return np.array([(win * xx).sum(), (win * yy).sum()]) / win.sum()


def test_undistorter_moves_distorted_points_to_the_ideal_pinhole():
    cam = distorted_camera()
    ideal, dist = projections(cam)
    shift = np.linalg.norm(dist - ideal, axis=1)
    assert shift[[0, 1, 2, 3]].min() > 8  # the corners move a lot (centre barely): the check has teeth
    und = Undistorter(cam)
    for p_ideal, p_dist, s in zip(ideal, dist, shift):
        out = und(gaussian_dot((cam.height, cam.width), p_dist))
        got = centroid(out, p_ideal)
        # Measured at most 0.04 px over these points (bilinear remap of a smooth dot); shifts 0-13 px.
        assert np.linalg.norm(got - p_ideal) < 0.25, (p_ideal, p_dist, got)
        if s > 8:
            assert out[int(round(p_dist[1])), int(round(p_dist[0]))] < 0.05  # nothing left where it was


def test_observe_undistorts_masks_of_distorted_cameras():
    cam = distorted_camera()
    ideal, dist = projections(cam)
    mask = np.zeros((cam.height, cam.width), np.uint8)
    for p in dist:  # discs of radius 3 at sub-pixel centres (fixed point, 4 fractional bits)
        cv2.circle(mask, tuple(int(c) for c in np.round(p * 16)), 3 * 16, 255, -1, cv2.LINE_8, 4)
    obs = observe(cam, mask=mask, edges=np.zeros_like(mask))
    assert set(np.unique(obs.skin)) == {0, 1}
    for p in ideal:  # nearest-neighbour resampling of the discs: measured at most 0.3 px off
        assert np.linalg.norm(centroid(obs.skin, p) - p) < 1.0, p


def test_zero_distortion_gives_the_image_back():
    cam = distorted_camera(np.zeros(5))
    assert not cam.has_distortion
    img = np.random.default_rng(0).integers(0, 256, (cam.height, cam.width, 3)).astype(np.uint8)
    und = Undistorter(cam)
    assert np.array_equal(und(img), img) and np.array_equal(und(img[..., 0], nearest=True), img[..., 0])
    mask = (img[..., 0] > 128).astype(np.uint8)
    assert np.array_equal(observe(cam, mask=mask, edges=mask).skin, mask)


# ----------------------------------------------------------------------------- RGB frames -> tracker
# An excerpt where the hand moves fast (about 5-6 mm per frame at the reference points), so that
# standing still at the first pose would be far off by its end.
RGB_START, RGB_FRAMES = 96, 6


@pytest.fixture(scope="module")
def rgb_sequence(cpu, model):
    from taichand.synth import SyntheticSequence, default_rig

    seq = SyntheticSequence(model, default_rig(4, 160, 120), num_frames=360)
    return seq, [seq.scene.rgb(seq.poses[RGB_START + n]) for n in range(RGB_FRAMES)]


def test_tracker_tracks_rgb_frames(rgb_sequence, model):
    """Tracker.track(images=...): skin detection and Canny on shaded synthetic frames over textured
    backgrounds, no masks, at a small budget from the true first pose."""
    from taichand.cues import skin_map
    from taichand.tracker import TRACKING, Tracker, TrackerSettings

    seq, frames = rgb_sequence
    truth = seq.poses[RGB_START:RGB_START + RGB_FRAMES]
    for img, cam in zip(frames[0], seq.rig):
        assert img.shape == (cam.height, cam.width, 3) and skin_map(img).sum() > 200  # the skin box finds the hand
    tr = Tracker(model, seq.rig, TrackerSettings(particles=16, generations=8, tile=32), init_pose=truth[0])
    est = [tr.track(images=f) for f in frames]
    assert [e.status for e in est] == [TRACKING] * RGB_FRAMES
    assert all(e.score is not None and np.isfinite(e.score) and "observe" in e.timings for e in est)
    ref = model.reference_points(truth)
    err = np.array([np.linalg.norm(e.reference_points - r, axis=-1).mean() for e, r in zip(est, ref)])
    hold = np.linalg.norm(ref - ref[0], axis=-1).mean(axis=1)  # error of never moving off the first pose
    # Measured (mm, frames 96-101): seed 0 (this test) 0.4 3.4 4.7 5.1 6.6 4.5; seeds 0-2 at most 7.9;
    # standing still 0 4.8 10.2 16.1 22.4 28.8. The bound is about 2x the worst seed and half of
    # standing still at the end, so a tracker that does not follow the frames fails it.
    assert err.max() < 15.0, err
    assert err[-1] < 0.5 * hold[-1], (err, hold)


def test_observe_finds_edges_in_the_undistorted_image():
    """A distorted camera's RGB frame is undistorted before Canny: the edges of a square drawn
    through the ideal pinhole and distorted by synth.LensDistortion (pincushion, so every
    recorded pixel shows the ideal frame) come back as the ideal frame's edges (measured: all of
    them within 1 px, 0.50 px mean distance back, 900 edge pixels as in the ideal frame), where
    Canny on the distorted frame, then its map undistorted pixel by pixel, leaves gaps (measured
    88 % within 1 px, 747 edge pixels); and no edge is found along the border of the ideal
    image's empty corners (Undistorter.valid). Bounds 98 % and 0.6 px."""
    from taichand.cues import distance_transform, edge_map
    from taichand.synth import LensDistortion

    cam = distorted_camera(np.array([0.25, 0.0, 0.0, 0.0, 0.0]))
    ideal = np.full((cam.height, cam.width, 3), 60, np.uint8)
    cv2.rectangle(ideal, (30, 25), (290, 215), (230, 180, 150), -1)  # near the corners, where the lens bends most
    seen = LensDistortion(cam)(ideal)
    truth = edge_map(ideal) > 0
    und = Undistorter(cam)
    assert und.valid.mean() < 0.9  # the corners of the ideal image have no data here
    got = observe(cam, rgb=seen).edges > 0
    old = und(edge_map(seen), nearest=True) > 0  # Canny first, then the map undistorted

    def agreement(edges):
        return (distance_transform(edges)[truth] <= 1.0).mean(), distance_transform(truth)[edges].mean()

    cover, back = agreement(got)
    assert cover > 0.98 and back < 0.6, (cover, back)
    assert agreement(old)[0] < cover - 0.05  # what the order changed
