"""taichand.batch / apps.batch: many datasets, one task each, in process and on a real local Ray.

Three tiny synthetic datasets (apps.synth), one corrupt (a mask frame that is not an image, so
it fails after its first frame): the two good ones finish, with the same poses in process and on
Ray, the corrupt one is reported with its one-line error and the run exits 1 with its summaries;
rerunning skips the finished ones. The Ray tests skip, with the reason, where Ray is not
installed or cannot start.
"""
import csv
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from apps import batch as batch_app
from apps import synth as synth_app
from taichand import batch

RERUN = str(Path(sys.executable).parent / "rerun")
TRACK = ["--arch", "cpu", "--particles", "8", "--generations", "4", "--tile", "32", "--no-progress"]
GOOD, BAD = ("a", "b"), "c_bad"


@pytest.fixture(scope="module")
def data(cpu, tmp_path_factory):
    root = tmp_path_factory.mktemp("batch") / "data"
    for seed, name in enumerate(GOOD + (BAD,)):
        assert synth_app.main([str(root / name), "--views", "2", "--frames", "3", "--image-size", "96", "72", "--arch", "cpu",
                               "--seed", str(seed), "--no-progress"]) == 0
    (root / BAD / "cam0" / "mask" / "000001.png").write_bytes(b"not a png")
    return root


@pytest.fixture(scope="module")
def inproc(data, tmp_path_factory):
    """The in-process run (workers 1) with Ray made unimportable: it must not need it."""
    out = tmp_path_factory.mktemp("batch") / "inproc"
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
        rc = batch_app.main([str(data), "--out", str(out)] + TRACK)
    return rc, out


def poses(path):
    return [(l["frame"], l["pose"], l["score"], l["status"]) for l in map(json.loads, path.read_text().splitlines())]


def rows(out):
    with open(out / "summary.csv") as f:
        return {r["name"]: r for r in csv.DictReader(f)}


def check_batch_outputs(out, log="full"):
    for name in GOOD:
        d = out / name
        assert sorted(p.name for p in d.iterdir()) == sorted(["poses.jsonl", "summary.json"]
                                                             + (["recording.rrd"] if log != "none" else []))
        s = json.loads((d / "summary.json").read_text())
        assert s["result"] == "ok" and s["frames"] == 3 and s["arch"] == "cpu"
        assert sum(s["statuses"].values()) == 3 and s["statuses"]["tracking"] == 3
        assert s["mean_error_mm"] is not None and 0 <= s["mean_error_mm"] < 30  # init from the true first pose
        assert list(s["mean_point_error_mm"]) == ["thumb", "index", "middle", "ring", "little", "palm"]
        assert abs(sum(s["mean_point_error_mm"].values()) / 6 - s["mean_error_mm"]) < 1e-6
        # the written poses' error is the mean of the per-frame ones; the tracked poses' beside it is
        # the same here: with 3 frames every window's parabola passes through its three poses
        assert s["mean_error_mm"] == pytest.approx(sum(s["per_frame"]["error_mm"]) / 3)
        assert s["mean_error_tracked_mm"] == pytest.approx(s["mean_error_mm"], abs=1e-6)
        assert list(s["unseen_frames"]) == ["thumb", "index", "middle", "ring", "little"]
        written = [json.loads(line) for line in (d / "poses.jsonl").read_text().splitlines()]
        assert list(s["unseen_frames"].values()) == [sum(r["part_pixels"][f + 1] == 0 for r in written) for f in range(5)]
        assert s["settings"]["particles"] == 8 and s["settings"]["log"] == log
        assert [p[0] for p in poses(d / "poses.jsonl")] == [0, 1, 2]
    # The corrupt one: reported with its one-line error; nothing of it looks complete.
    bad = out / BAD
    assert not (bad / "summary.json").exists() and not (bad / "poses.jsonl").exists()
    assert (bad / "poses.jsonl.partial").is_file() and "Traceback" in (bad / "error.txt").read_text()
    r = rows(out)
    assert r[BAD]["result"] == "failed" and r[BAD]["error"].startswith("DatasetError: cannot read image")
    assert "\n" not in r[BAD]["error"]
    assert all(r[n]["result"] == "ok" and r[n]["frames"] == "3" for n in GOOD)
    md = (out / "summary.md").read_text()
    assert "## Failed" in md and f"**{BAD}**" in md and "cannot read image" in md


def test_in_process_batch_without_ray(inproc):
    rc, out = inproc
    assert rc == 1  # one sequence failed
    check_batch_outputs(out)
    s = json.loads((out / "a" / "summary.json").read_text())
    assert s["worker"]["pid"] == os.getpid()
    assert subprocess.run([RERUN, "rrd", "verify", str(out / "a" / "recording.rrd")], capture_output=True).returncode == 0


def test_rerun_skips_finished_and_redoes_changed_settings(inproc, data, tmp_path):
    _, first = inproc
    out = tmp_path / "again"
    shutil.copytree(first, out)
    before = {n: (out / n / "summary.json").read_text() for n in GOOD}
    assert batch_app.main([str(data), "--out", str(out)] + TRACK) == 1
    r = rows(out)
    assert [r[n]["result"] for n in GOOD] == ["skipped", "skipped"] and r[BAD]["result"] == "failed"
    assert {n: (out / n / "summary.json").read_text() for n in GOOD} == before
    # Other settings: redone, and the new summary records them.
    assert batch_app.main([str(data / "a"), "--out", str(out), "--frames", "2", "--log", "none"] + TRACK) == 0
    s = json.loads((out / "a" / "summary.json").read_text())
    assert s["frames"] == 2 and s["settings"]["frames"] == 2 and not (out / "a" / "recording.rrd").exists()
    from taichand.smoothing import SmoothingSettings  # the written poses' smoothing, the library's defaults

    assert (s["settings"]["smooth"], s["settings"]["smooth_lag"]) == (SmoothingSettings().sigma_frames,
                                                                     SmoothingSettings().lag_frames)
    # the same tracking of the first two (the smoothed poses differ: their windows end sooner)
    tracked = [(f, e, st) for f, _, e, st in poses(out / "a" / "poses.jsonl")]
    assert tracked == [(f, e, st) for f, _, e, st in poses(first / "a" / "poses.jsonl")[:2]]


def test_workers_without_ray_fall_back_to_in_process(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)
    r = batch.Runner(workers=2, progress=False)
    assert not r.use_ray and "Ray is not installed" in capsys.readouterr().err
    got = list(r.run([batch.Task("four", "math:sqrt", 16.0), batch.Task("neg", "math:sqrt", -1.0)]))
    assert [(g.name, g.ok, g.value) for g in got] == [("four", True, 4.0), ("neg", False, None)]
    assert got[1].error == "ValueError: math domain error"
    with pytest.raises(RuntimeError, match="needs Ray"):
        batch.Runner(address="auto")


def test_manifests(tmp_path, data, capsys):
    (tmp_path / "m.json").write_text(json.dumps({"datasets": [
        {"path": str(data / "a"), "name": "first", "particles": 16, "init": "auto"}, str(data / "b")]}))
    (tmp_path / "m.csv").write_text(f"path,name,generations,frames\n{data / 'a'},x,7,\n{data / 'b'},,,2\n")
    e = batch.find_datasets([tmp_path / "m.json"])
    assert [(x.name, x.overrides) for x in e] == [("first", {"particles": 16, "init": "auto"}), ("b", {})]
    specs = batch.plan(e, tmp_path / "out", batch.SequenceSettings(particles=8, generations=4), "cpu")
    assert (specs[0].settings.particles, specs[0].settings.init, specs[1].settings.particles) == (16, "auto", 8)
    assert specs[0].out_dir == str((tmp_path / "out" / "first").resolve())
    e = batch.find_datasets([tmp_path / "m.csv"])
    assert [(x.name, x.overrides) for x in e] == [("x", {"generations": 7}), ("b", {"frames": 2})]
    # A parent folder gives every subfolder, the broken one included, but not the output folder
    # nor hidden / underscore ones.
    assert [x.name for x in batch.find_datasets([data])] == list(GOOD) + [BAD]
    parent = tmp_path / "parent"
    for sub in ("out", "_tmp", ".cache", "empty"):
        (parent / sub).mkdir(parents=True)
    (parent / "a").symlink_to(data / "a")
    assert [x.name for x in batch.find_datasets([parent], exclude=[parent / "out"])] == ["a", "empty"]
    with pytest.raises(batch.BatchInputError, match="same name"):
        batch.find_datasets([data / "a", tmp_path / "m.json", data / "a"])
    (tmp_path / "bad.json").write_text(json.dumps([{"path": "a", "particls": 3}]))
    with pytest.raises(batch.BatchInputError, match="unknown setting 'particls'"):
        batch.find_datasets([tmp_path / "bad.json"])
    (tmp_path / "badpath.json").write_text(json.dumps([{"path": 5}]))
    with pytest.raises(batch.BatchInputError, match="'path' must be a folder name"):
        batch.find_datasets([tmp_path / "badpath.json"])
    # What spreadsheets save: a byte-order mark ("CSV UTF-8"), ';' between cells (a decimal-comma
    # locale), tabs; and a file that is not UTF-8 is named.
    for name, text in (("bom.csv", f"\ufeffpath,generations\n{data / 'a'},7\n"),
                       ("semi.csv", f"path;generations\n{data / 'a'};7\n"),
                       ("tab.csv", f"path\tgenerations\n{data / 'a'}\t7\n"),
                       ("bom.json", "\ufeff" + json.dumps([{"path": str(data / "a"), "generations": 7}]))):
        (tmp_path / name).write_text(text, encoding="utf-8")
        assert [(x.name, x.overrides) for x in batch.find_datasets([tmp_path / name])] == [("a", {"generations": 7})]
    (tmp_path / "latin1.csv").write_bytes("path,name\na,Jos\xe9\n".encode("latin-1"))
    with pytest.raises(batch.BatchInputError, match="latin1.csv: not UTF-8 text .*: save it as UTF-8"):
        batch.find_datasets([tmp_path / "latin1.csv"])
    (tmp_path / "bad.csv").write_text("path,particles\na,many\n")
    with pytest.raises(batch.BatchInputError, match="particles must be an integer"):
        batch.find_datasets([tmp_path / "bad.csv"])
    with pytest.raises(batch.BatchInputError, match="particles must be an integer >= 1"):
        batch.plan([batch.DatasetEntry("a", str(data / "a"), {"particles": 0})], tmp_path, batch.SequenceSettings())
    # A depth-only segmentation reaches the tracker's settings; a misspelt one is refused.
    (spec,) = batch.plan([batch.DatasetEntry("a", str(data / "a"), {"segment": "depth"})], tmp_path, batch.SequenceSettings())
    assert spec.settings.tracker_settings().depth.segment == "depth"
    assert batch.SequenceSettings().tracker_settings().depth.segment == "auto"
    with pytest.raises(batch.BatchInputError, match="segment must be one of"):
        batch.plan([batch.DatasetEntry("a", str(data / "a"), {"segment": "colour"})], tmp_path, batch.SequenceSettings())
    # Depth erosion and registration per sequence: a CSV cell "DX DY", a JSON [dx, dy]; bad ones
    # refused with the setting named; left at their defaults they stay out of the summary's key.
    (tmp_path / "d.csv").write_text(f"path,depth_erode,depth_offset\n{data / 'a'},2,3 -1\n")
    (tmp_path / "d.json").write_text(json.dumps([{"path": str(data / "b"), "depth_offset": [1, 0]}]))
    e = batch.find_datasets([tmp_path / "d.csv", tmp_path / "d.json"])
    a, b = batch.plan(e, tmp_path, batch.SequenceSettings())
    assert (a.settings.depth_erode, a.settings.depth_offset, b.settings.depth_offset) == (2, (3, -1), (1, 0))
    assert a.settings.tracker_settings().depth.depth_erode_px == 2 and a.key()["depth_offset"] == [3, -1]
    plain = batch.plan([batch.DatasetEntry("a", str(data / "a"))], tmp_path, batch.SequenceSettings())[0].key()
    assert "depth_offset" not in plain and "depth_erode" not in plain
    for bad, says in (({"depth_offset": "3"}, "depth_offset must be two integers"),
                      ({"depth_offset": [1.5, 0]}, "depth_offset must be two integers"),
                      ({"depth_erode": -1}, "depth_erode must be an integer >= 0")):
        with pytest.raises(batch.BatchInputError, match=says):
            batch.plan([batch.DatasetEntry("a", str(data / "a"), bad)], tmp_path, batch.SequenceSettings())
    # The hand's side per sequence, likewise.
    (spec,) = batch.plan([batch.DatasetEntry("a", str(data / "a"), {"side": "left"})], tmp_path, batch.SequenceSettings())
    assert spec.settings.side == "left" and batch.SequenceSettings().side == "right"
    with pytest.raises(batch.BatchInputError, match="side must be one of"):
        batch.plan([batch.DatasetEntry("a", str(data / "a"), {"side": "both"})], tmp_path, batch.SequenceSettings())
    with pytest.raises(SystemExit) as ex:
        batch_app.main([str(tmp_path / "missing"), "--out", str(tmp_path / "o")])
    assert ex.value.code == 2
    # A pose file named in a manifest is found beside it; --dry-run lists and runs nothing.
    (tmp_path / "start.json").write_text(json.dumps({"pose": [0.0] * 27}))
    (tmp_path / "m2.json").write_text(json.dumps([{"path": str(data / "a"), "init": "start.json"}]))
    assert batch.find_datasets([tmp_path / "m2.json"])[0].overrides["init"] == str((tmp_path / "start.json").resolve())
    assert batch_app.main([str(tmp_path / "m.json"), "--out", str(tmp_path / "o"), "--dry-run"]) == 0
    assert "first\t" in capsys.readouterr().out and not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------- on a real local Ray

def test_ray_batch_equals_in_process_and_rerun_skips(ray_local, inproc, data, tmp_path):
    _, ref = inproc
    out = tmp_path / "ray"
    scalars = tmp_path / "scalars.rrd"
    args = [str(data), "--out", str(out), "--workers", "2", "--log", "scalars", "--rerun-scalars", str(scalars)] + TRACK
    assert batch_app.main(args) == 1
    check_batch_outputs(out, log="scalars")
    for name in GOOD:  # the same seed and backend: the same poses, bit for bit
        assert poses(out / name / "poses.jsonl") == poses(ref / name / "poses.jsonl")
    pids = {json.loads((out / n / "summary.json").read_text())["worker"]["pid"] for n in GOOD}
    assert os.getpid() not in pids
    assert subprocess.run([RERUN, "rrd", "verify", str(scalars)], capture_output=True).returncode == 0
    text = subprocess.run([RERUN, "rrd", "print", str(scalars)], capture_output=True, text=True).stdout
    for name in GOOD:
        for ent in ("error_mm", "E", "fps"):
            assert f"/sequences/{name}/{ent}" in text

    before = {n: (out / n / "summary.json").read_text() for n in GOOD}
    assert batch_app.main(args) == 1
    r = rows(out)
    assert [r[n]["result"] for n in GOOD] == ["skipped", "skipped"] and r[BAD]["result"] == "failed"
    assert {n: (out / n / "summary.json").read_text() for n in GOOD} == before
    text = subprocess.run([RERUN, "rrd", "print", str(scalars)], capture_output=True, text=True).stdout
    assert "/sequences/a/error_mm" in text  # skipped sequences' scalars come from their summary.json


def test_ray_worker_killed_is_reported_and_others_finish(ray_local):
    tasks = [batch.Task("dies", "os:_exit", 3), batch.Task("four", "math:sqrt", 16.0),
             batch.Task("raises", "math:sqrt", -1.0), batch.Task("three", "math:sqrt", 9.0)]
    # Tasks that need Taichi: each worker process initializes it once, for its first such task.
    tasks += [batch.Task(f"taichi{i}", "taichand.batch:ensure_backend", "cpu", arch="cpu") for i in range(4)]
    with batch.Runner(workers=2, progress=False) as r:
        got = {g.name: g for g in r.run(tasks)}
        assert r.stats["workers_started"] == 3  # the dead worker was replaced
    assert not got["dies"].ok and got["dies"].error.startswith("worker died")
    assert got["raises"].error == "ValueError: math domain error"
    assert (got["four"].value, got["three"].value) == (4.0, 3.0)
    assert all(math.isfinite(g.timings["total_s"]) for g in got.values())
    ti = [got[f"taichi{i}"] for i in range(4)]
    assert all(g.ok and g.value == 0.0 for g in ti)  # the backend was already up when the task ran
    pids = {g.worker["pid"] for g in ti}
    assert os.getpid() not in pids
    for pid in pids:  # one init per worker process
        assert sum(g.timings["init_s"] > 0 for g in ti if g.worker["pid"] == pid) == 1


def test_a_left_hand_batched_as_a_right_one_is_flagged(cpu, tmp_path, capsys):
    """A left hand batched with the default side: the summary records that its first multiframe
    fits the left model better (and the batch warns, naming the setting); with --side left it
    does not, and the right hands of the other tests' batches record no such fit."""
    data = tmp_path / "data" / "lefty"
    assert synth_app.main([str(data), "--views", "2", "--frames", "2", "--image-size", "96", "72", "--arch", "cpu",
                           "--left-hand", "--no-progress"]) == 0
    got = {}
    for side in ("right", "left"):
        out = tmp_path / side
        assert batch_app.main([str(data), "--out", str(out), "--log", "none", "--side", side] + TRACK) == 0
        got[side] = json.loads((out / "lefty" / "summary.json").read_text())["hand_side"]
    err = capsys.readouterr().err
    assert got["right"]["other"] == "left" and got["right"]["other_fits_better"], got
    assert got["left"]["other"] == "right" and not got["left"]["other_fits_better"], got
    assert "lefty: the first multiframe fits a left hand better" in err and "set side left" in err, err


def test_right_hands_are_not_flagged(inproc):
    _, out = inproc
    for name in GOOD:
        side = json.loads((out / name / "summary.json").read_text())["hand_side"]
        assert side["other"] == "left" and not side["other_fits_better"], side


def test_one_depth_camera_calibrates_by_default_where_long_enough(cpu, tmp_path, capsys):
    """A sequence of one depth camera: with calibrate asked for (--calibrate 2) the batch fits its
    hand, writes hand.json beside the poses and records the fit in summary.json; by default a
    sequence shorter than the default clip (3 x calibrate.AUTO_CALIBRATE_FRAMES) is tracked with
    the average hand and the summary says why; calibrate 1 is refused before anything runs."""
    from taichand.shape import HandShape

    data = tmp_path / "data" / "one"
    assert synth_app.main([str(data), "--views", "1", "--depth", "--frames", "4", "--image-size", "96", "72", "--arch",
                           "cpu", "--hand", "random", "--seed", "3", "--no-progress"]) == 0
    out = tmp_path / "out"
    assert batch_app.main([str(data), "--out", str(out), "--log", "none"] + TRACK) == 0
    s = json.loads((out / "one" / "summary.json").read_text())
    assert "fewer than the 30 the default calibration takes" in s["calibration"]["skipped"], s["calibration"]
    assert not (out / "one" / "hand.json").exists() and "calibrate" not in s["settings"]
    assert batch_app.main([str(data), "--out", str(out), "--log", "none", "--calibrate", "2"] + TRACK) == 0
    s = json.loads((out / "one" / "summary.json").read_text())
    assert s["calibration"]["frames"] == [0, 3] and s["calibration"]["asked"] and s["settings"]["calibrate"] == 2
    assert HandShape.load(out / "one" / "hand.json") != HandShape()
    assert len((out / "one" / "poses.jsonl").read_text().splitlines()) == 4
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        batch_app.main([str(data), "--out", str(out), "--calibrate", "1"] + TRACK)
    assert e.value.code == 2 and "calibrate must be an integer >= 2 (or 0: never), got 1" in capsys.readouterr().err


def test_sequence_settings_smooth_as_the_library():
    """SequenceSettings spells the smoothing defaults out (taichand.batch avoids importing Taichi):
    they must be SmoothingSettings' own."""
    from taichand.smoothing import SmoothingSettings

    s = batch.SequenceSettings()
    assert (s.smooth, s.smooth_lag) == (SmoothingSettings().sigma_frames, SmoothingSettings().lag_frames)
    with pytest.raises(ValueError, match="smooth_lag"):
        batch.SequenceSettings(smooth_lag=-1)
    with pytest.raises(ValueError, match="smooth "):
        batch.SequenceSettings(smooth=-1.0)
