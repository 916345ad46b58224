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

RERUN = str(Path(sys.executable).parent / "rerun")
TRACK = ["--arch", "cpu", "--particles", "8", "--generations", "4", "--tile", "32", "--no-progress"]


@pytest.fixture(scope="module")
def dataset(cpu, tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "synth"
    assert synth_app.main([str(out), "--views", "2", "--frames", "4", "--image-size", "96", "72", "--arch", "cpu",
                           "--no-progress"]) == 0
    return out


def entity_paths(rrd: Path) -> set:
    text = subprocess.run([RERUN, "rrd", "print", str(rrd)], capture_output=True, text=True, check=True).stdout
    return set(re.findall(r" - (/\S+) - data columns", text))


def test_synth_writes_the_format(dataset):
    assert (dataset / "calibration.json").is_file() and (dataset / "groundtruth.json").is_file()
    for cam in ("cam0", "cam5"):
        for sub in ("rgb", "mask", "edges"):
            assert len(list((dataset / cam / sub).glob("*.png"))) == 4
    mask = cv2.imread(str(dataset / "cam0" / "mask" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    assert set(np.unique(mask)) <= {0, 255} and mask.max() == 255
    assert len(json.loads((dataset / "init_pose.json").read_text())["pose"]) == 27


def test_track_dataset_writes_poses_and_a_valid_recording(dataset, tmp_path):
    rrd, poses = tmp_path / "run.rrd", tmp_path / "poses.jsonl"
    assert track_app.main([str(dataset), "--save", str(rrd), "--out", str(poses)] + TRACK) == 0
    lines = [json.loads(l) for l in poses.read_text().splitlines()]
    assert [l["frame"] for l in lines] == [0, 1, 2, 3]
    for l in lines:
        assert set(l) == {"frame", "pose", "score", "keypoints", "reference_points", "status"}
        assert len(l["pose"]) == 27 and np.array(l["keypoints"]).shape == (21, 3) and np.array(l["reference_points"]).shape == (6, 3)
    assert subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True).returncode == 0
    paths = entity_paths(rrd)
    expected = {"/world/cameras/cam0", "/world/cameras/cam0/image", "/world/cameras/cam0/image/estimate",
                "/world/hand/estimate/skeleton", "/world/hand/estimate/primitives", "/world/hand/truth/skeleton",
                "/tiles/cam0/observed", "/tiles/cam0/rendered", "/metrics/E", "/metrics/error_mm", "/metrics/fps",
                "/metrics/E_per_generation", "/timings/optimize_ms"}
    assert expected <= paths, expected - paths


@pytest.mark.parametrize("case, match", [
    ("missing", "dataset folder not found|source not found"),
    ("no_calibration", "no calibration"),
    ("fewer_frames", "same frame count|has 3 frames"),
    ("wrong_size", "calibration says 96x72"),
    ("unreadable", "cannot read image"),
    ("bad_init", "need 27"),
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
    lines = [json.loads(l) for l in rrd.with_suffix(".jsonl").read_text().splitlines()]
    assert lines[0]["status"] == "initialized" and len(lines) == 2


def test_help_explains_options():
    out = subprocess.run([sys.executable, "-m", "apps.track", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0
    for opt in ("--arch", "--particles", "--generations", "--tile", "--seed", "--init", "--save", "--connect", "--serve",
                "--out", "--realtime", "--live"):
        assert opt in out.stdout, opt
