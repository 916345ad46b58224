"""apps.synth -> dataset on disk -> apps.track -> pose file + rerun recording, read back with rerun's tools."""
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from apps import synth as synth_app
from apps import track as track_app
from taichand.io import read_poses

from .conftest import synth_dataset

RERUN = str(Path(sys.executable).parent / "rerun")
TRACK = ["--arch", "cpu", "--particles", "8", "--generations", "4", "--tile", "32", "--no-progress"]


@pytest.fixture(scope="module")
def dataset(cpu, tmp_path_factory):
    return synth_dataset(tmp_path_factory, "data")


def entity_paths(rrd: Path) -> set:
    text = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, check=True).stdout
    return set(re.findall(r" - (/\S+) - data columns", text))


def test_camera_names_with_spaces_and_slashes_are_one_entity_each(tmp_path_factory, tmp_path):
    """Camera names are escaped in the recording's entity paths: "left cam" and "rig/b" each stay
    one camera entity (a raw "/" nested the second under a "rig" entity)."""
    d = synth_dataset(tmp_path_factory, "names", frames=2)
    calib = json.loads((d / "calibration.json").read_text())
    for cam, new in zip(calib["cameras"], ("left cam", "rig/b")):
        (d / cam["name"]).rename(d / new.replace("/", "_"))
        cam["name"] = new
    (d / "calibration.json").write_text(json.dumps(calib))
    # the dataset reader looks for a camera's folder by name; "rig/b" is a folder rig/b
    (d / "rig").mkdir()
    (d / "rig_b").rename(d / "rig" / "b")
    rrd = tmp_path / "r.rrd"
    assert track_app.main([str(d), "--save", str(rrd), "--out", str(tmp_path / "p.jsonl")] + TRACK) == 0
    text = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, check=True).stdout
    assert "/world/cameras/left\\ cam/image" in text and "/world/cameras/rig\\/b/image" in text, text
    assert "/world/cameras/rig/" not in text and "/world/cameras/left cam" not in text


def test_a_start_pose_no_camera_sees_is_refused(tmp_path_factory, tmp_path, capsys):
    """Cameras turned to look away from the hand (each rotated 180 degrees about its own y axis,
    centres kept): the dataset's start pose is in front of no camera, which apps.track refuses
    with one line naming the pose and the calibration (it used to track nonsense as a fit)."""
    d = synth_dataset(tmp_path_factory, "away", frames=2)
    calib = json.loads((d / "calibration.json").read_text())
    flip = np.diag([-1.0, 1.0, -1.0])
    for cam in calib["cameras"]:
        cam["R"] = (flip @ np.asarray(cam["R"])).tolist()
        cam["t"] = (flip @ np.asarray(cam["t"])).tolist()
    (d / "calibration.json").write_text(json.dumps(calib))
    with pytest.raises(SystemExit) as e:
        track_app.main([str(d), "--out", str(tmp_path / "p.jsonl")] + TRACK)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "the start pose (init_pose.json) puts the palm at" in err and "R and t" in err, err
    assert len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("app, argv", [
    ("synth", lambda out: [out, "--frames", "1"]),
    ("batch", lambda out: ["nowhere", "--out", out]),
    ("experiments", lambda out: ["--quick", "--out", out]),
    ("observability", lambda out: ["--out", out]),
    ("shape_study", lambda out: ["--out", out]),
])
def test_an_output_path_that_is_a_file_is_refused(tmp_path, capsys, app, argv):
    """Every app that writes a folder refuses an existing file there, with one line and exit
    status 2, before any work (they used to fail with a traceback, some after minutes)."""
    import importlib

    f = tmp_path / "a_file"
    f.write_text("keep me")
    try:
        code = importlib.import_module(f"apps.{app}").main(argv(str(f)))
    except SystemExit as e:
        code = e.code
    err = capsys.readouterr().err
    assert code == 2 and "is a file" in err and len(err.strip().splitlines()) == 1, err
    assert f.read_text() == "keep me"


def test_synth_warns_of_a_camera_that_never_shows_the_hand(tmp_path, capsys):
    """A Kinect-like camera placed 100 m away sees the hand as nothing: apps.synth still writes
    the dataset, and says which camera never showed the hand."""
    assert synth_app.main([str(tmp_path / "far"), "--rig", "kinect", "--camera", "100000", "0", "25", "--frames", "1",
                           "--arch", "cpu", "--no-progress"]) == 0
    assert "camera 'cam0' never shows the hand" in capsys.readouterr().err


def test_negative_seeds_are_refused(capsys):
    """A negative seed is refused by every app with one line naming it (numpy's seeds must be
    >= 0: it used to fail deep inside a run)."""
    from apps import experiments as exp_app

    for main, argv in ((synth_app.main, ["unused", "--seed", "-1"]), (exp_app.main, ["--quick", "--seed", "-2"]),
                       (track_app.main, ["--seed", "-3"])):
        try:
            code = main(argv)
        except SystemExit as e:
            code = e.code
        err = capsys.readouterr().err
        assert code == 2 and "--seed" in err and ">= 0" in err, (argv, err)


def test_synth_writes_the_format(dataset):
    assert (dataset / "calibration.json").is_file() and (dataset / "groundtruth.json").is_file()
    for cam in ("cam0", "cam5"):
        for sub in ("rgb", "mask", "edges"):
            assert len(list((dataset / cam / sub).glob("*.png"))) == 4
    mask = cv2.imread(str(dataset / "cam0" / "mask" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    assert set(np.unique(mask)) <= {0, 255} and mask.max() == 255
    assert len(json.loads((dataset / "init_pose.json").read_text())["pose"]) == 27


def test_synth_overwrite_leaves_nothing_of_the_old_dataset(tmp_path):
    """--overwrite replaces a dataset whole: a 3-frame one with masks, depth and a random hand,
    overwritten by a 2-frame colour-only one, reads back as the new one (no stale mask/, depth/,
    frames or hand_true.json, which once made a mixed dataset), and a file of the user's stays."""
    from taichand.io import Dataset

    d = tmp_path / "d"
    base = ["--views", "2", "--image-size", "96", "72", "--arch", "cpu", "--no-progress"]
    assert synth_app.main([str(d), "--frames", "3", "--depth", "--hand", "random"] + base) == 0
    (d / "notes.txt").write_text("mine")
    assert synth_app.main([str(d), "--frames", "2", "--rgb-only", "--overwrite"] + base) == 0
    ds = Dataset(d)
    assert len(ds) == 2 and ds.frame(0).masks is None and ds.frame(0).depths is None
    assert not (d / "hand_true.json").exists() and (d / "notes.txt").read_text() == "mine"
    assert not (d / "cam0" / "depth").exists() and not list((d / "cam0" / "mask").glob("*.png"))
    assert len(list((d / "cam0" / "rgb").glob("*.png"))) == 2


def test_track_dataset_writes_poses_and_a_valid_recording(dataset, tmp_path):
    rrd, poses = tmp_path / "run.rrd", tmp_path / "poses.jsonl"
    assert track_app.main([str(dataset), "--save", str(rrd), "--out", str(poses)] + TRACK) == 0
    lines = read_poses(poses)
    assert [l["frame"] for l in lines] == [0, 1, 2, 3]
    for l in lines:
        assert set(l) == {"frame", "pose", "score", "keypoints", "reference_points", "status", "part_pixels", "smoothed"}
        assert l["smoothed"]  # a recorded source's poses are smoothed by default
        assert len(l["pose"]) == 27 and np.array(l["keypoints"]).shape == (21, 3) and np.array(l["reference_points"]).shape == (6, 3)
        assert len(l["part_pixels"]) == 6 and l["part_pixels"][0] > 0  # palm first
    assert subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
    paths = entity_paths(rrd)
    expected = {"/world/cameras/cam0", "/world/cameras/cam0/image", "/world/cameras/cam0/image/estimate",
                "/world/hand/estimate/skeleton", "/world/hand/estimate/primitives", "/world/hand/truth/skeleton",
                "/tiles/cam0/observed", "/tiles/cam0/rendered", "/metrics/E", "/metrics/error_mm", "/metrics/fps",
                "/metrics/E_per_generation", "/timings/optimize_ms", "/metrics/part_pixels/palm",
                "/metrics/part_pixels/thumb", "/world/hand/smoothed/skeleton", "/metrics/error_smoothed_mm"}
    assert expected <= paths, expected - paths
    # --smooth 0 writes the poses as tracked: the same run, and the smoothed ones lie close to them
    raw = tmp_path / "raw.jsonl"
    assert track_app.main([str(dataset), "--headless", "--smooth", "0", "--out", str(raw)] + TRACK) == 0
    tracked = read_poses(raw)
    assert not any(l["smoothed"] for l in tracked)
    assert [(l["frame"], l["status"], l["score"]) for l in tracked] == [(l["frame"], l["status"], l["score"]) for l in lines]
    moved = np.array([np.subtract(a["reference_points"], b["reference_points"]) for a, b in zip(lines, tracked)])
    assert np.abs(moved).max() > 0 and np.linalg.norm(moved, axis=-1).max() < 20.0


@pytest.mark.parametrize("case, match", [
    ("missing", "dataset folder not found|source not found"),
    ("no_calibration", "no calibration"),
    ("fewer_frames", "same frame count|has 3 frames"),
    ("wrong_size", "calibration says 96x72"),
    ("unreadable", "cannot read image"),
    ("bad_init", "need 27"),
    ("bad_forearm_margin", "--forearm-margin must be a number >= 0"),
    ("bad_band_margin", "--band-margin must be a number >= 0"),
    ("bad_occlusion_margin", "--occlusion-margin must be a number >= 0, got -3"),
    ("segment_depth_without_depth", "--segment depth needs a camera with depth"),
    ("bad_roi_margin", "--roi-margin must be a number in"),
    ("bad_finger_prior", "--finger-prior must be a finite number >= 0, got -0.5"),
    ("bad_depth_erode", "--depth-erode must be a whole number >= 0, got -1"),
    ("bad_smooth", "--smooth / --smooth-lag: smoothing sigma_frames must be a number >= 0, got -1"),
    ("bad_smooth_lag", "--smooth / --smooth-lag: smoothing lag_frames must be an integer >= 0, got -2"),
])
def test_bad_input_is_one_line_and_nonzero(dataset, tmp_path, capsys, case, match):
    d = tmp_path / "ds"
    shutil.copytree(dataset, d)
    extra = []
    if case == "missing":
        d = tmp_path / "nope"
    elif case == "no_calibration":
        (d / "calibration.json").unlink()
    elif case == "fewer_frames":
        for sub in ("rgb", "mask", "edges"):
            (d / "cam5" / sub / "000003.png").unlink()
    elif case == "wrong_size":
        cv2.imwrite(str(d / "cam0" / "rgb" / "000000.png"), np.zeros((10, 10, 3), np.uint8))
    elif case == "unreadable":
        (d / "cam0" / "mask" / "000000.png").write_bytes(b"not a png")
    elif case == "bad_init":
        f = tmp_path / "init.json"
        f.write_text(json.dumps({"pose": [0.0] * 26}))
        extra = ["--init", str(f)]
    elif case == "bad_forearm_margin":
        extra = ["--forearm-cut", "estimate", "--forearm-margin", "-5"]
    elif case == "bad_band_margin":
        extra = ["--band-margin", "inf"]
    elif case == "bad_occlusion_margin":
        extra = ["--occlusion-margin", "-3"]
    elif case == "segment_depth_without_depth":
        extra = ["--segment", "depth"]
    elif case == "bad_roi_margin":
        extra = ["--roi-margin", "nan"]
    elif case == "bad_finger_prior":
        extra = ["--finger-prior", "-0.5"]
    elif case == "bad_depth_erode":
        extra = ["--depth-erode", "-1"]
    elif case == "bad_smooth":
        extra = ["--smooth", "-1"]
    elif case == "bad_smooth_lag":
        extra = ["--smooth-lag", "-2"]
    with pytest.raises(SystemExit) as e:
        track_app.main([str(d), "--save", str(tmp_path / "r.rrd")] + TRACK + extra)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and re.search(match, err[0]), err


def test_failure_mid_run_keeps_what_was_written(dataset, tmp_path, capsys):
    d = tmp_path / "ds"
    shutil.copytree(dataset, d)
    (d / "cam5" / "rgb" / "000002.png").write_bytes(b"broken")
    rrd, poses = tmp_path / "r.rrd", tmp_path / "p.jsonl"
    with pytest.raises(SystemExit):
        track_app.main([str(d), "--save", str(rrd), "--out", str(poses)] + TRACK)
    assert "cannot read image" in capsys.readouterr().err
    assert [json.loads(l)["frame"] for l in poses.read_text().splitlines()] == [0, 1]
    assert subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True).returncode == 0


def test_synthetic_default_source_and_auto_init(cpu, tmp_path):
    rrd = tmp_path / "s.rrd"
    assert track_app.main(["--frames", "2", "--views", "2", "--image-size", "96", "72", "--init", "auto", "--save", str(rrd)]
                          + TRACK) == 0
    lines = read_poses(rrd.with_suffix(".jsonl"))
    assert lines[0]["status"] == "initialized" and len(lines) == 2


def test_help_explains_options():
    out = subprocess.run([sys.executable, "-m", "apps.track", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0
    for opt in ("--arch", "--particles", "--generations", "--tile", "--seed", "--init", "--save", "--connect", "--serve",
                "--out", "--realtime", "--live"):
        assert opt in out.stdout, opt


# ----------------------------------------------------------------------------- --live cameras
class StandInCapture:
    """What --live opens instead of cv2.VideoCapture(index): serves a dataset's frames (BGR, as
    a camera would) and then ends, read() -> (False, None), like an unplugged camera."""

    def __init__(self, source, frames, opened):
        opened.append(source)
        self.queue = list(frames[source]) if isinstance(source, int) and source in frames else None

    def isOpened(self):
        return self.queue is not None

    def get(self, prop):
        return 30.0 if prop == cv2.CAP_PROP_FPS else -1.0  # live cameras report no frame count

    def read(self):
        return (True, self.queue.pop(0)) if self.queue else (False, None)

    def release(self):
        self.queue = None


def live_frames(dataset, n):
    names = [c["name"] for c in json.loads((dataset / "calibration.json").read_text())["cameras"]]
    return {i: [cv2.imread(str(dataset / name / "rgb" / f"{k:06d}.png")) for k in range(n)] for i, name in enumerate(names)}


def test_track_live_over_a_stand_in_capture(dataset, tmp_path, monkeypatch):
    # Three live multiframes, then the cameras stop: the run ends there and keeps every pose. The
    # same RGB frames read as a dataset (masks and edge maps removed, so skin detection and Canny
    # run on both paths) give the same poses: the live source feeds the tracker what files do.
    live = 3
    opened = []
    frames = live_frames(dataset, live)
    monkeypatch.setattr(cv2, "VideoCapture", lambda source, *a: StandInCapture(source, frames, opened))
    poses = tmp_path / "live.jsonl"
    assert track_app.main(["--live", "0", "1", "--calibration", str(dataset / "calibration.json"),
                           "--init", str(dataset / "init_pose.json"), "--save", str(tmp_path / "live.rrd"),
                           "--out", str(poses)] + TRACK) == 0
    assert opened == [0, 1]
    lines = read_poses(poses)
    assert [l["frame"] for l in lines] == list(range(live))
    assert all(l["status"] == "tracking" and l["score"] is not None for l in lines), [l["status"] for l in lines]
    assert subprocess.run([RERUN, "rrd", "verify", str(tmp_path / "live.rrd")], capture_output=True).returncode == 0

    rgb_only = tmp_path / "rgb_only"
    shutil.copytree(dataset, rgb_only, ignore=shutil.ignore_patterns("mask", "edges"))
    files = tmp_path / "files.jsonl"
    # (a recorded source's poses are smoothed by default, live ones are not: compared as tracked)
    assert track_app.main([str(rgb_only), "--frames", str(live), "--save", str(tmp_path / "files.rrd"), "--out", str(files),
                           "--smooth", "0"] + TRACK) == 0
    assert not any(l["smoothed"] for l in lines)
    assert [l["pose"] for l in lines] == [json.loads(l)["pose"] for l in files.read_text().splitlines()]


@pytest.mark.parametrize("case, match", [
    ("no_calibration", "--live needs --calibration"),
    ("unopened", "cannot open camera 7"),
    ("too_few", "1 sources given but the calibration has 2 cameras"),
    ("wrong_size", "frame is 48x32 but calibration says 96x72"),
])
def test_live_bad_input(dataset, tmp_path, monkeypatch, capsys, case, match):
    frames = live_frames(dataset, 1)
    if case == "wrong_size":
        frames[1] = [cv2.resize(frames[1][0], (48, 32))]
    monkeypatch.setattr(cv2, "VideoCapture", lambda source, *a: StandInCapture(source, frames, []))
    argv = {"no_calibration": ["--live", "0", "1"], "unopened": ["--live", "0", "7"], "too_few": ["--live", "0"],
            "wrong_size": ["--live", "0", "1"]}[case]
    if case != "no_calibration":
        argv += ["--calibration", str(dataset / "calibration.json")]
    with pytest.raises(SystemExit) as e:
        track_app.main(argv + ["--save", str(tmp_path / "r.rrd")] + TRACK)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and match in err[0], err


# ----------------------------------------------------------------------------- --stdout
def test_stdout_carries_only_the_recording(tmp_path):
    rrd_help = subprocess.run([RERUN, "rrd", "--help"], capture_output=True, text=True)
    if rrd_help.returncode != 0 or "verify" not in rrd_help.stdout:
        pytest.skip("this rerun CLI has no `rrd verify`")
    rrd, poses = tmp_path / "stdout.rrd", tmp_path / "poses.jsonl"
    with open(rrd, "wb") as out:
        run = subprocess.run([sys.executable, "-m", "apps.track", "--frames", "2", "--views", "2", "--image-size", "96", "72",
                              "--out", str(poses), "--stdout"] + TRACK,
                             stdout=out, stderr=subprocess.PIPE, text=True, timeout=600, cwd=Path(__file__).parents[1])
    assert run.returncode == 0, run.stderr
    assert rrd.read_bytes()[:4] == b"RRF2", rrd.read_bytes()[:80]  # nothing printed ahead of the stream (Taichi's banner was)
    verify = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    # verify exits 0 on text after the stream (the closing summary was printed there) and only logs
    # "trailing bytes in rrd stream" as an ERROR: check its log too.
    assert verify.returncode == 0 and "ERROR" not in verify.stdout + verify.stderr, verify.stdout + verify.stderr
    assert b"multiframes in" not in rrd.read_bytes()
    assert {"/metrics/E", "/world/hand/estimate/skeleton"} <= entity_paths(rrd)
    # The human-readable lines went to stderr.
    assert "2 multiframes in" in run.stderr and f"poses: {poses}" in run.stderr, run.stderr
    assert [json.loads(l)["frame"] for l in poses.read_text().splitlines()] == [0, 1]


@pytest.fixture(scope="module")
def depth_dataset(cpu, tmp_path_factory):
    """A mixed rig: cam0 colour only, cam5 RGB-D (the sensor model's depth)."""
    return synth_dataset(tmp_path_factory, "rgbd", "--depth", "--depth-views", "1", "--rgb-only", frames=3)


def test_synth_depth_and_tracking_a_mixed_rig(depth_dataset, tmp_path):
    assert not (depth_dataset / "cam0" / "depth").exists()
    z = cv2.imread(str(depth_dataset / "cam5" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert z.dtype == np.uint16 and z.shape == (72, 96)
    assert 400 < np.median(z[z > 0]) < 1200 and (z == 0).any()  # mm at the ring's 650 mm, some holes
    rrd, poses = tmp_path / "run.rrd", tmp_path / "poses.jsonl"
    assert track_app.main([str(depth_dataset), "--save", str(rrd), "--out", str(poses)] + TRACK) == 0
    assert len(poses.read_text().splitlines()) == 3
    paths = entity_paths(rrd)
    expected = {"/world/cameras/cam5/depth", "/tiles/cam5/depth/observed", "/tiles/cam5/depth/rendered",
                "/tiles/cam5/depth/residual", "/world/hand/observed_points"}
    assert expected <= paths, expected - paths
    assert "/world/cameras/cam0/depth" not in paths and "/tiles/cam0/depth/observed" not in paths


def test_colour_frames_without_skin_get_the_masks_hint(tmp_path_factory, tmp_path, capsys, monkeypatch):
    """Two colour cameras whose frames show no skin (grey): every frame is lost, and after
    NO_SKIN_HINT_FRAMES (2 here) apps.track says once that the hand's colour may lie outside the
    skin box and masks would find it (no depth camera to suggest --segment depth for)."""
    monkeypatch.setattr(track_app, "NO_SKIN_HINT_FRAMES", 2)
    d = synth_dataset(tmp_path_factory, "grey2", "--rgb-only", frames=3)
    for f in d.glob("*/rgb/*.png"):
        cv2.imwrite(str(f), np.full((72, 96, 3), 128, np.uint8))
    poses = tmp_path / "p.jsonl"
    assert track_app.main([str(d), "--save", str(tmp_path / "r.rrd"), "--out", str(poses)] + TRACK) == 0
    assert {json.loads(l)["status"] for l in poses.read_text().splitlines()} == {"lost"}
    out, err = capsys.readouterr()
    assert err.count("outside the skin box") == 1 and "mask/ folders" in err and "--segment depth" not in err, err
    # the summary counts the lost frames (their error is the held start pose's) and says the hand was never found
    assert "lost on 3 of 3 (their error is the last pose's)" in out and "the hand was never found" in err, (out, err)


def test_a_misregistered_depth_camera_is_reported_and_corrected(tmp_path_factory, tmp_path, capsys):
    """apps.synth --depth-shift 3 0 writes depth 3 px right of its colour: apps.track says so on
    the first frame and names the --depth-offset that moves it back; with that option given it
    moves the maps back (the first frame's cam5 depth then matches the unshifted dataset's, as
    the recording's tracker sees it) and says nothing; apps.batch --depth-offset tracks it pose
    for pose as apps.track does."""
    shifted = synth_dataset(tmp_path_factory, "misreg", "--depth", "--depth-views", "1", "--rgb-only",
                            "--depth-shift", "3", "0", frames=2)
    argv = [str(shifted), "--save", str(tmp_path / "a.rrd"), "--out", str(tmp_path / "a.jsonl")] + TRACK
    assert track_app.main(argv) == 0
    err = capsys.readouterr().err
    assert "camera 'cam5': its depth looks 3, 0 px off" in err and "--depth-offset 3 0" in err, err
    from taichand.io import Dataset

    frames = list(track_app.registered(iter([Dataset(shifted).frame(0)]), 3, 0))
    z = cv2.imread(str(shifted / "cam5" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(frames[0].depths[1][:, :-3], z[:, 3:])
    assert (frames[0].depths[1][:, -3:] == 0).all() and frames[0].depths[0] is None
    argv = [str(shifted), "--save", str(tmp_path / "b.rrd"), "--out", str(tmp_path / "b.jsonl"),
            "--depth-offset", "3", "0"] + TRACK
    assert track_app.main(argv) == 0
    assert "px off its colour" not in capsys.readouterr().err
    # apps.batch --depth-offset moves the maps back the same way: the same poses as apps.track's.
    from apps import batch as batch_app

    assert batch_app.main([str(shifted), "--out", str(tmp_path / "batch"), "--log", "none", "--depth-offset", "3", "0"]
                          + TRACK) == 0
    poses = [json.loads(l)["pose"] for l in (tmp_path / "batch" / shifted.name / "poses.jsonl").read_text().splitlines()]
    assert poses == [json.loads(l)["pose"] for l in (tmp_path / "b.jsonl").read_text().splitlines()]
    summary = json.loads((tmp_path / "batch" / shifted.name / "summary.json").read_text())
    assert summary["settings"]["depth_offset"] == [3, 0] and "depth_erode" not in summary["settings"]


def test_a_depth_frame_without_measurements_is_said_and_tracked_in_colour(tmp_path_factory, tmp_path, capsys):
    """A depth PNG that is all 0 (the sensor dropped out): apps.track says so once, names the
    camera, tracks that frame with the view as a colour view (not lost) and counts such frames
    in its summary."""
    d = synth_dataset(tmp_path_factory, "zerodepth", "--depth", "--depth-views", "1", "--rgb-only", frames=3)
    (f,) = list(d.glob("*/depth/000001.png"))
    cv2.imwrite(str(f), np.zeros((72, 96), np.uint16))
    poses = tmp_path / "p.jsonl"
    assert track_app.main([str(d), "--save", str(tmp_path / "r.rrd"), "--out", str(poses)] + TRACK) == 0
    out, err = capsys.readouterr()
    cam = f.parent.parent.name
    assert err.count("has no measurement (all 0)") == 1 and f"camera {cam!r}: frame 1's" in err, err
    assert f"depth maps without a measurement: {cam} 1" in out and "lost on" not in out, out
    assert [json.loads(l)["status"] for l in poses.read_text().splitlines()][1] == "tracking"


def test_depth_in_another_unit_is_reported_and_converted(tmp_path_factory, tmp_path, capsys):
    """Depth stored in tenths of a millimetre (every map x 10): apps.track says on the first frame
    that the hand measures about ten times its size at that depth and names --depth-scale 0.1;
    with that option it tracks pose for pose as on the millimetre maps and says nothing;
    apps.batch --depth-scale does the same; a scale <= 0 is refused."""
    mm = synth_dataset(tmp_path_factory, "units", "--depth", "--depth-views", "1", "--rgb-only", frames=2)
    tenths = tmp_path / "tenths"
    shutil.copytree(mm, tenths)
    for f in tenths.glob("*/depth/*.png"):
        z = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        assert z.dtype == np.uint16 and z.max() * 10 < 65536
        cv2.imwrite(str(f), z * np.uint16(10))

    def track(data, name, *extra):
        out = tmp_path / f"{name}.jsonl"
        assert track_app.main([str(data), "--save", str(tmp_path / f"{name}.rrd"), "--out", str(out), *extra] + TRACK) == 0
        return [json.loads(l)["pose"] for l in out.read_text().splitlines()], capsys.readouterr().err

    want, err = track(mm, "mm")
    assert "a hand's size" not in err, err
    _, err = track(tenths, "tenths")
    ratio = float(re.search(r"measures ([0-9.]+) times a hand's size", err).group(1))
    assert 5 < ratio < 20 and "camera 'cam5'" in err and "--depth-scale 0.1 converts it" in err, err
    got, err = track(tenths, "converted", "--depth-scale", "0.1")
    assert got == want and "a hand's size" not in err, err
    # a scale that does not fit is still reported, with the scale that would (the two combined) ...
    _, err = track(mm, "wrong", "--depth-scale", "10")
    assert "after --depth-scale 10" in err and "--depth-scale 1 converts it" in err, err
    # ... and one that puts the scene beyond 16-bit millimetres is refused, naming it
    with pytest.raises(SystemExit) as e:
        track_app.main([str(mm), "--out", str(tmp_path / "far.jsonl"), "--depth-scale", "200"] + TRACK)
    assert e.value.code == 2 and "times 200 puts most measurements beyond 65535 mm" in capsys.readouterr().err
    from apps import batch as batch_app

    assert batch_app.main([str(tenths), "--out", str(tmp_path / "batch"), "--log", "none", "--depth-scale", "0.1"]
                          + TRACK) == 0
    poses = [json.loads(l)["pose"] for l in (tmp_path / "batch" / "tenths" / "poses.jsonl").read_text().splitlines()]
    assert poses == want
    summary = json.loads((tmp_path / "batch" / "tenths" / "summary.json").read_text())
    assert summary["settings"]["depth_scale"] == 0.1
    with pytest.raises(SystemExit):
        track_app.main([str(tenths), "--depth-scale", "0", "--headless"] + TRACK)
    assert "--depth-scale must be a number > 0, got 0.0" in capsys.readouterr().err


def test_segment_by_depth_tracks_a_depth_camera_whose_colour_shows_no_skin(cpu, tmp_path_factory, tmp_path, capsys,
                                                                          monkeypatch):
    """One RGB-D camera whose colour frames are grey (no skin anywhere), from the dataset's first
    pose: by skin every frame is lost, and apps.track suggests --segment depth (after
    NO_SKIN_HINT_FRAMES such frames, 2 here); ``--segment depth`` tracks them, and so does the
    default, ``auto``, saying that it segments by depth alone."""
    monkeypatch.setattr(track_app, "NO_SKIN_HINT_FRAMES", 2)
    d = synth_dataset(tmp_path_factory, "rgbd1", "--views", "1", "--depth", "--rgb-only", frames=3)
    (cam,) = [c for c in d.iterdir() if c.is_dir()]
    for f in (cam / "rgb").glob("*.png"):
        cv2.imwrite(str(f), np.full((72, 96, 3), 128, np.uint8))
    for segment, expected in (("skin", {"lost"}), ("depth", {"tracking"}), (None, {"tracking"})):
        poses = tmp_path / f"{segment}.jsonl"
        argv = [str(d), "--save", str(tmp_path / f"{segment}.rrd"), "--out", str(poses)]
        assert track_app.main(argv + (["--segment", segment] if segment else []) + TRACK) == 0
        assert {json.loads(l)["status"] for l in poses.read_text().splitlines()} == expected, segment
        err = capsys.readouterr().err
        assert ("try --segment depth" in err) == (segment == "skin")
        assert ("segmenting by depth alone" in err) == (segment is None), err


@pytest.mark.parametrize("case, match", [
    ("eight_bit", "single-channel 16-bit"),
    ("wrong_size", "depth image is 10x10 but calibration says 96x72"),
    ("fewer_frames", "depth has 2 frames but rgb has 3"),
])
def test_bad_depth_is_one_line_and_nonzero(depth_dataset, tmp_path, capsys, case, match):
    d = tmp_path / "ds"
    shutil.copytree(depth_dataset, d)
    f = d / "cam5" / "depth" / "000000.png"
    if case == "eight_bit":
        cv2.imwrite(str(f), np.full((72, 96), 100, np.uint8))
    elif case == "wrong_size":
        cv2.imwrite(str(f), np.full((10, 10), 600, np.uint16))
    elif case == "fewer_frames":
        (d / "cam5" / "depth" / "000002.png").unlink()
    rrd, poses = tmp_path / "r.rrd", tmp_path / "p.jsonl"
    with pytest.raises(SystemExit) as e:
        track_app.main([str(d), "--save", str(rrd), "--out", str(poses)] + TRACK)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and re.search(match, err[0]), err


def test_depth_views_counts_the_sources_depth_cameras(depth_dataset):
    """No --tile means the tracker's 64 for every rig (docs/results.md, "Tile size for one depth camera");
    the count of depth cameras (what --segment depth needs) comes from the source: dataset
    folders, the synthetic sequence's --depth, a RealSense."""
    from taichand.io import Dataset
    from taichand.synth import DepthSensor, SyntheticSequence, default_rig
    from taichand.tracker import TrackerSettings

    assert TrackerSettings().tile == 64
    args = track_app.build_parser().parse_args([])
    assert args.tile is None
    ds = Dataset(depth_dataset)
    assert track_app.depth_views(args, ds) == len(ds.depth_cameras) >= 1
    rig = default_rig(2)
    assert track_app.depth_views(args, SyntheticSequence(None, rig, num_frames=2)) == 0
    assert track_app.depth_views(args, SyntheticSequence(None, rig, num_frames=2, depth=DepthSensor())) == 2
    assert track_app.depth_views(args, SyntheticSequence(None, rig, num_frames=2, depth=DepthSensor(),
                                                         depth_views=(1,))) == 1
    rs = track_app.build_parser().parse_args(["--realsense-bag", "x.bag"])
    assert track_app.depth_views(rs, None) == 1


def test_synth_rig_presets_and_files(cpu, tmp_path):
    from taichand import synth
    from taichand.camera import CameraRig

    assert tuple(synth_app.RIG_PRESETS) == synth.RIG_PRESETS
    assert synth_app.RENDERERS == synth.RENDERERS
    from apps import experiments
    from taichand.metrics import POINT_NAMES

    assert experiments.POINT_NAMES == POINT_NAMES
    pair = tmp_path / "pair"
    assert synth_app.main([str(pair), "--rig", "pair", "--depth", "--frames", "1", "--arch", "cpu", "--no-progress"]) == 0
    rig = CameraRig.load(pair / "calibration.json")
    assert len(rig) == 2 and np.linalg.norm(rig[0].centre - rig[1].centre) == pytest.approx(120.0)
    # both face the back of the hand (+z at rest): parallel axes pointing down -z
    for cam in rig:
        assert cam.R[2] == pytest.approx([0.0, 0.0, -1.0], abs=1e-12)
        depth = cv2.imread(str(pair / cam.name / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
        hand = cv2.imread(str(pair / cam.name / "mask" / "000000.png"), cv2.IMREAD_GRAYSCALE) > 0
        assert depth.dtype == np.uint16 and 500 < np.median(depth[hand & (depth > 0)]) < 620
    kinect = tmp_path / "kinect"
    assert synth_app.main([str(kinect), "--rig", "kinect", "--frames", "1", "--arch", "cpu", "--no-progress"]) == 0
    cam, = CameraRig.load(kinect / "calibration.json")
    assert cam.size == (640, 480) and cam.K[0, 0] == cam.K[1, 1] == 525.0
    assert cv2.imread(str(kinect / "cam0" / "rgb" / "000000.png")).shape == (480, 640, 3)
    # --camera places it: from the elbow's side (-y, the forearm's direction), 1 m away, 30 deg up
    elbow = tmp_path / "elbow"
    assert synth_app.main([str(elbow), "--rig", "kinect", "--camera", "1000", "270", "30", "--frames", "1",
                           "--arch", "cpu", "--no-progress"]) == 0
    cam, = CameraRig.load(elbow / "calibration.json")
    assert cam.centre == pytest.approx([0.0, -1000.0 * np.cos(np.radians(30)), 500.0], abs=1e-6)
    assert cam.R[2] == pytest.approx(-cam.centre / 1000.0, abs=1e-9)  # looking at the palm centre
    # any calibration.json: here the pair's, at its own size
    again = tmp_path / "again"
    assert synth_app.main([str(again), "--rig", str(pair / "calibration.json"), "--frames", "1", "--arch", "cpu",
                           "--no-progress"]) == 0
    assert CameraRig.load(again / "calibration.json").to_dict() == rig.to_dict()


def test_track_forearm_cut_choices_are_the_settings():
    """apps.track lists the cuts itself (its --help imports no Taichi); they must be DepthSettings'."""
    from taichand.cues import FOREARM_CUTS

    action = next(a for a in track_app.build_parser()._actions if a.dest == "forearm_cut")
    assert tuple(action.choices) == FOREARM_CUTS


@pytest.mark.parametrize("args, match", [
    (["--rig", "pair", "--views", "2"], "--views chooses cameras of the ring"),
    (["--rig", "kinect", "--image-size", "320", "240"], "--image-size applies"),
    (["--rig", "nowhere.json"], "no such file: nowhere.json"),
    (["--camera", "650", "0", "25"], "--camera places the --rig kinect camera"),
    (["--rig", "kinect", "--camera", "650", "0", "90"], "-90 < EL < 90"),
    (["--rig", "kinect", "--camera", "50", "0", "25"], "DIST >= 100 mm"),
    (["--rig", "pair", "--depth", "--depth-views", "2"], "indices in 0..1"),
    (["--forearm-bend", "20", "0"], "--forearm-bend needs --forearm"),
    (["--forearm", "--forearm-bend", "95", "0"], "Forearm.flexion_deg must be a finite angle within +-80"),
    (["--forearm-length", "600"], "--forearm-length needs --forearm"),
    (["--forearm", "--forearm-length", "-5"], "Forearm.length_mm must be a finite number > 0"),
    (["--hand", "missing_hand.json"], "missing_hand.json: cannot read"),
    (["--skin-tone", "monk11"], "hand colour must be one of default, monk1"),
    (["--depth-flying", "0.5"], "--depth-flying and --depth-shift need --depth"),
    (["--depth", "--depth-flying", "2"], "DepthSensor.flying must be in [0, 1], got 2.0"),
    (["--depth", "--depth-fattening", "-1"], "DepthSensor.fattening_px must be a whole number >= 0"),
    (["--rgb-noise", "-1"], "RGB noise sigma must be a finite number >= 0"),
    (["--speed", "0"], "--speed must be a whole number >= 1, got 0"),
    (["--sweep", "100", "1"], "--sweep needs MM >= 0 and PERIOD >= 2 frames, got 100 1"),
    (["--rgb-jpeg", "0"], "JPEG quality must be in 1..100, got 0"),
    (["--skin-tone", "200,300,100"], "R,G,B with each in 0..255, got '200,300,100'"),
])
def test_synth_bad_rig_is_one_line_and_nonzero(tmp_path, capsys, args, match):
    assert synth_app.main([str(tmp_path / "out"), "--frames", "1", "--arch", "cpu"] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and match in err[0], err
    assert not (tmp_path / "out").exists(), "a rejected command must not leave a half-made dataset"


def test_synth_skin_tone_colours_the_hand_and_nothing_else(tmp_path):
    """--skin-tone paints the hand (a Monk swatch or R,G,B) over the same background, and the
    masks stay the silhouette: the darkest swatch's hand pixels are its colour shaded (never
    brighter than the swatch), the background pixels identical to the default tone's."""
    from taichand.io import Dataset
    from taichand.synth import skin_colour

    out = {}
    for tone in ("default", "monk10", "40,200,90"):
        d = tmp_path / tone.replace(",", "_")
        assert synth_app.main([str(d), "--views", "1", "--frames", "1", "--image-size", "96", "72", "--arch", "cpu",
                               "--no-progress", "--skin-tone", tone]) == 0
        f = Dataset(d).frame(0)
        out[tone] = (f.images[0].astype(int), f.masks[0] > 0)
    (img0, m0), (img10, m10), (img3, m3) = out["default"], out["monk10"], out["40,200,90"]
    np.testing.assert_array_equal(m0, m10)
    assert m0.sum() > 100
    np.testing.assert_array_equal(img0[~m0], img10[~m10])
    assert (img10[m10] <= skin_colour("monk10") + 0.5).all() and (img0[m0] > img10[m10]).mean() > 0.9
    assert (img3[m3][:, 1] > img3[m3][:, 0]).all()  # green over red: the R,G,B given


def test_degrade_rgb_adds_the_noise_and_compression_asked_for():
    """synth.degrade_rgb: the noise's spread is the sigma asked for (clipped at 0 and 255 only
    where the frame is near them), the same seed gives the same frame, JPEG at quality 10 moves
    pixels several times more than at 100 (whose 4:2:0 chroma still moves a few), and with
    neither the frame comes back unchanged."""
    from taichand.synth import degrade_rgb

    img = np.full((64, 64, 3), 128, np.uint8)
    noisy = degrade_rgb(img, np.random.default_rng(0), noise_sigma=6.0)
    assert 5.7 < (noisy.astype(float) - 128).std() < 6.3
    np.testing.assert_array_equal(noisy, degrade_rgb(img, np.random.default_rng(0), noise_sigma=6.0))
    np.testing.assert_array_equal(degrade_rgb(img, np.random.default_rng(0)), img)
    y, x = np.mgrid[:64, :64]  # a smooth frame with a square in it (measured: 9.5 / 1.5 grey levels)
    scene = np.stack([2 * x + 40, 3 * y + 20, np.where((abs(x - 32) < 12) & (abs(y - 28) < 12), 220, 60)], -1)
    scene = scene.astype(np.uint8)
    low = degrade_rgb(scene, np.random.default_rng(0), jpeg_quality=10).astype(float)
    high = degrade_rgb(scene, np.random.default_rng(0), jpeg_quality=100).astype(float)
    assert np.abs(low - scene).mean() > 3 * np.abs(high - scene).mean() and np.abs(high - scene).mean() < 3.0


def test_synthetic_speed_and_sweep():
    """SyntheticSequence.speed plays every K-th pose of the motion; .sweep adds the figure of
    eight (x: amplitude sin, z: half of it at twice the frequency) and nothing else; bad values
    are refused with the field named."""
    from taichand.synth import SyntheticSequence, default_rig, motion

    rig = default_rig(1)
    np.testing.assert_array_equal(SyntheticSequence(None, rig, num_frames=50, speed=3).poses, motion(150)[::3])
    plain = SyntheticSequence(None, rig, num_frames=40).poses
    swept = SyntheticSequence(None, rig, num_frames=40, sweep=(100.0, 20)).poses
    n = np.arange(40)
    np.testing.assert_allclose(swept[:, 0] - plain[:, 0], 100.0 * np.sin(2 * np.pi * n / 20), atol=1e-9)
    np.testing.assert_allclose(swept[:, 2] - plain[:, 2], 50.0 * np.sin(4 * np.pi * n / 20), atol=1e-9)
    np.testing.assert_array_equal(swept[:, [1] + list(range(3, 27))], plain[:, [1] + list(range(3, 27))])
    with pytest.raises(ValueError, match="speed"):
        SyntheticSequence(None, rig, num_frames=5, speed=0)
    with pytest.raises(ValueError, match="sweep"):
        SyntheticSequence(None, rig, num_frames=5, sweep=(100.0, 1))


def test_left_hand_dataset_is_tracked_with_the_left_model(tmp_path_factory, tmp_path, capsys):
    """apps.synth --left-hand writes a left hand (its truth as points: the poses alone would mean
    a right hand's); apps.track --left-hand tracks it with the mirrored model from the true first
    pose. Measured at this tiny budget (2 views, 96 x 72, 4 frames, 8 x 4): 1.58 mm with the
    left model, 61.35 with the right one; asserted: under 5 mm, and under a third of the right
    model's. Tracked as a right hand, apps.track says the first multiframe fits a left one better."""
    data = synth_dataset(tmp_path_factory, "left", "--left-hand")
    truth = json.loads((data / "groundtruth.json").read_text())
    assert {"poses", "keypoints", "reference_points"} <= set(truth)
    errs = {}
    for name, extra in (("left", ["--left-hand"]), ("right", [])):
        assert track_app.main([str(data), "--headless", "--out", str(tmp_path / f"{name}.jsonl")] + extra + TRACK) == 0
        out, err = capsys.readouterr()
        errs[name] = float(re.search(r"mean error ([0-9.]+) mm", out).group(1))
        # tracked as a right hand, the first multiframe fits the left model better, which it says
        assert ("fits a left hand better than the right one" in err and "run with --left-hand" in err) == (name == "right"), err
        # each point's own mean follows, and they average to the whole (to the printed digits)
        per_point = re.search(r"\(fingertips \+ palm centre: thumb ([0-9.]+), index ([0-9.]+), middle ([0-9.]+), "
                              r"ring ([0-9.]+), little ([0-9.]+), palm ([0-9.]+)\)", out)
        assert per_point, out
        assert abs(np.mean([float(x) for x in per_point.groups()]) - errs[name]) < 0.06
    assert errs["left"] < 5.0 and errs["left"] < errs["right"] / 3, errs


def test_lens_distortion_inverts_opencvs_projection():
    """synth.LensDistortion: every pixel's ideal point, distorted by cv2.projectPoints, lands back
    on that pixel (within 0.01 px), for barrel, pincushion and tangential coefficients; a folding
    lens marks the pixels nothing reaches (and records nothing there)."""
    from taichand.camera import Camera
    from taichand.synth import LensDistortion

    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    for dist in ([-0.25, 0.08, 0, 0, 0], [0.2, -0.1, 0.001, -0.002, 0.01], [0.2, -0.5, 0, 0, 0]):
        cam = Camera("c", 160, 120, K, np.eye(3), np.zeros(3), dist)
        lens = LensDistortion(cam)
        ok = ~lens.folded
        ideal = np.stack([(lens.map_x[ok] - K[0, 2]) / K[0, 0], (lens.map_y[ok] - K[1, 2]) / K[1, 1],
                          np.ones(ok.sum())], -1)
        back, _ = cv2.projectPoints(ideal, np.zeros(3), np.zeros(3), K, np.asarray(dist, np.float64))
        v, u = np.nonzero(ok)
        assert np.abs(back[:, 0] - np.stack([u, v], -1)).max() < 0.01
        assert lens.folded_share == 1 - ok.mean() and lens.folded_share < 0.05
        assert (lens.map_x[lens.folded] == -1).all()  # outside the ideal image: nothing recorded
    wide = Camera("c", 640, 480, np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]), np.eye(3), np.zeros(3),
                  [0.2, -0.5, 0, 0, 0])
    assert 0 < LensDistortion(wide).folded_share < 0.01  # this polynomial folds in the corners only
    with pytest.raises(ValueError, match="fold"):
        LensDistortion(Camera("c", 160, 120, K, np.eye(3), np.zeros(3), [-3.0, 0, 0, 0, 0]))


def test_synth_lens_distortion_is_what_the_tracker_undistorts(tmp_path_factory, tmp_path, capsys):
    """apps.synth --lens-distortion writes the coefficients and distorted frames; the tracker's
    Undistorter maps them back onto the ideal dataset's (mask IoU 0.996 measured, bound 0.99,
    against 0.978 for the frames left distorted), and the wider view of the barrel lens is
    rendered, not left black; bad coefficients are one-line errors."""
    from taichand.cues import Undistorter
    from taichand.io import Dataset

    where = ("--image-size", "160", "120", "--sweep", "120", "4")  # frame 1: the hand 120 mm off the centre
    ideal = synth_dataset(tmp_path_factory, "ideal", *where)
    bent = synth_dataset(tmp_path_factory, "bent", *where, "--lens-distortion", "-0.25", "0.08")
    a, b = Dataset(bent), Dataset(ideal)
    assert a.rig[0].dist.tolist() == [-0.25, 0.08, 0, 0, 0] and not b.rig[0].has_distortion
    m_bent = np.stack(a.frame(1).masks) > 0  # both views, one with the hand off its image centre
    m_ideal = np.stack(b.frame(1).masks) > 0
    m_back = np.stack([Undistorter(cam)(m, nearest=True) for cam, m in zip(a.rig, a.frame(1).masks)]) > 0
    iou = lambda x, y: (x & y).sum() / (x | y).sum()  # noqa: E731
    assert iou(m_back, m_ideal) > 0.99 and iou(m_back, m_ideal) > iou(m_bent, m_ideal) + 0.01, \
        (iou(m_back, m_ideal), iou(m_bent, m_ideal))
    # The barrel lens sees beyond the ideal pinhole's frame, and that was rendered too: no pixel
    # of the recorded frame is left empty (black).
    assert all((img.sum(axis=-1) > 0).all() for img in a.frame(1).images)
    for bad, says in ((["--lens-distortion", "0.1"], "2 to 5 finite numbers"),
                      (["--lens-distortion", "-3", "0"], "fold")):
        assert synth_app.main([str(tmp_path / "bad"), "--frames", "1", "--arch", "cpu", "--no-progress"] + bad) == 2
        assert says in capsys.readouterr().err and not (tmp_path / "bad").exists()


def test_init_study_scores_cold_starts_per_variant(cpu, tmp_path_factory, tmp_path, capsys):
    """apps.init_study: each frame x seed x variant is one cold start (status initialized, errors
    against the truth), the summary counts them, the JSON holds the rows; bad input is one line."""
    from apps import init_study

    d = synth_dataset(tmp_path_factory, "init1", "--views", "1", "--depth", frames=2)
    out = tmp_path / "init.json"
    small = '{"init_particles": 16, "init_generations": 4, "init_restarts": 1}'
    assert init_study.main([str(d), "--frames", "0", "1", "--particles", "8", "--generations", "3", "--settings", small,
                            "--variant", 'rest:{"init_end_quat_sigma": 0}', "--json", str(out), "--arch", "cpu"]) == 0
    data = json.loads(out.read_text())
    assert [(r["variant"], r["frame"]) for r in data["rows"]] == [("default", 0), ("rest", 0), ("default", 1), ("rest", 1)]
    assert all(r["status"] in ("initialized", "lost") and np.isfinite(r["palm_mm"]) and r["mean_mm"] >= 0
               for r in data["rows"])
    assert {k: v["starts"] for k, v in data["summary"].items()} == {"default": 2, "rest": 2}
    assert "of 2 starts more than 50 mm off" in capsys.readouterr().out
    for argv, match in (([str(d), "--variant", "nojson"], "NAME:JSON"), ([str(d), "--frames", "7"], "out of range"),
                        ([str(d), "--settings", '{"init_particles": 0}'], "settings"),
                        ([str(tmp_path)], "no calibration")):
        assert init_study.main(argv + ["--arch", "cpu"]) == 2
        err = capsys.readouterr().err
        assert match in err and len(err.strip().splitlines()) == 1, (argv, err)


def test_search_budget_by_source():
    """Without --particles / --generations a recorded source gets BMVC 2011's 64 x 25 (the
    TrackerSettings defaults, as apps.batch), live capture 32 x 20; what is asked for is kept."""
    from taichand.batch import SequenceSettings
    from taichand.tracker import TrackerSettings

    parse = track_app.build_parser().parse_args
    assert track_app.RECORDED_BUDGET == (TrackerSettings.particles, TrackerSettings.generations)
    assert track_app.RECORDED_BUDGET == (SequenceSettings.particles, SequenceSettings.generations)
    assert track_app.search_budget(parse(["data/seq"])) == (64, 25)
    assert track_app.search_budget(parse([])) == (64, 25)  # the synthetic sequence
    for live in (["--live", "0"], ["--realsense"], ["data/seq", "--realtime"]):
        assert track_app.search_budget(parse(live)) == track_app.LIVE_BUDGET == (32, 20), live
    assert track_app.search_budget(parse(["data/seq", "--particles", "16"])) == (16, 25)
    assert track_app.search_budget(parse(["--live", "0", "--generations", "9"])) == (32, 9)
