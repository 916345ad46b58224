"""Calibration (taichand.calibrate) on a short synthetic clip of a hand with a known perturbation,
and the apps' --hand / --calibrate / apps.synth --hand."""
import json
import re
from dataclasses import replace

import numpy as np
import pytest

from apps import synth as synth_app
from apps import track as track_app
from taichand.calibrate import AUTO_CALIBRATE_FRAMES, CalibrationSettings, Calibrator
from taichand.hand import HandModel
from taichand.shape import HandShape
from taichand.synth import SyntheticSequence, default_rig
from taichand.tracker import TrackerSettings

from .conftest import synth_dataset
from .test_apps import TRACK, entity_paths


def _longer_fingers():
    """(the default shape, the true bone lengths (5, 3) mm, the true shape): index to little 12 % longer."""
    d = HandShape()
    L = np.asarray(d.lengths)
    L[1:] *= 1.12
    return d, L, replace(d, lengths=L)


def test_calibration_recovers_longer_fingers(cpu):
    """Index to little 12 % longer than the default (3.38 mm per bone on average). Measured on
    this machine (cpu, 3 views, 12 frames of which 4 are used, tile 48, 2 rounds of 16 x 8 with 4
    local candidates, no wide ones: nothing here starts in a wrong configuration): mean bone
    error 2.10 mm after calibration and the summed E falls from 44.1 to 39.5 (with the default 3
    wide candidates of 4 it is 2.80 mm, with 1 of 4 2.61: they take the local ones' places).
    Bound: 2.54 mm (0.75 x the default's error), a 0.44 mm margin."""
    d, L, true = _longer_fingers()
    rig = default_rig(3)
    seq = SyntheticSequence(HandModel(shape=true), rig, num_frames=12)
    clip = [seq.frame(n).observations for n in range(12)]
    cal = Calibrator(rig, TrackerSettings(particles=32, generations=15, tile=48),
                     CalibrationSettings(rounds=2, particles=16, generations=8, candidates=4, wide_candidates=0,
                                         thumb_sweep_mm=0.0,
                                         every=3))
    res = cal.fit(clip, seq.poses[0])
    err = lambda s: float(np.abs(np.asarray(s.lengths)[1:] - L[1:]).mean())
    assert err(d) == pytest.approx(3.38, abs=0.01)
    assert err(res.shape) < 0.75 * err(d), (err(res.shape), np.asarray(res.shape.lengths) - L)
    assert res.history[-1]["E_after_poses"] < res.initial_E
    assert list(res.frames) == [0, 3, 6, 9] and res.poses.shape == (4, 27)
    # the thumb and the palm were not perturbed: they stay near the default
    assert np.abs(np.asarray(res.shape.lengths[0]) - L[0]).max() < 5.0


def test_calibrate_tracker_starts_from_the_calibrations_own_first_pose(cpu):
    """calibrate_tracker without a start pose: the tracker, switched to the fitted hand, starts
    the clip from the calibration's pose of its first frame (fitted with that hand), with the
    mirror rechecks of a search still to come, instead of searching again (measured: a new search
    with the fitted hand chose the mirror image on a Kinect-like camera 1 m away and kept it,
    71.88 mm); with a start pose it starts there, as before."""
    from taichand.calibrate import calibrate_tracker
    from taichand.tracker import Tracker, normalize_pose

    rig = default_rig(2)
    seq = SyntheticSequence(HandModel(), rig, num_frames=6)
    clip = [seq.frame(n).observations for n in range(6)]
    ts = TrackerSettings(particles=8, generations=3, tile=32, init_particles=16, init_generations=4, init_restarts=1)
    cs = CalibrationSettings(rounds=1, particles=8, generations=2, candidates=1, wide_candidates=0, thumb_sweep_mm=0.0,
                             every=3)
    tracker = Tracker(HandModel(), rig, ts)
    res = calibrate_tracker(tracker, clip, None, cs)
    assert list(res.frames) == [0, 3] and tracker.model.shape == res.shape
    np.testing.assert_allclose(tracker.pose, normalize_pose(res.poses[0]))
    assert tracker._since_search == 0
    est = tracker.step(clip[0])
    assert est.status == "tracking" and tracker._since_search == 1

    tracker = Tracker(HandModel(), rig, ts)
    calibrate_tracker(tracker, clip, seq.poses[0], cs)
    np.testing.assert_allclose(tracker.pose, normalize_pose(seq.poses[0]))
    assert tracker._since_search is None


@pytest.mark.parametrize("bad, match", [
    (dict(search="everything"), "search"), (dict(rounds=0), "rounds"), (dict(tile=0), "tile"),
    (dict(thumb_sweep_mm=20.0), "thumb_sweep_mm"),  # beyond the search box's thumb_base_mm = 15
    (dict(thumb_sweep_steps=1), "thumb_sweep_steps"), (dict(thumb_sweep_mm="10"), "thumb_sweep_mm"),
    (dict(scale_sweep=0.5), "scale_sweep"), (dict(scale_steps=1), "scale_steps"),
    (dict(groups=("wrist",)), "groups"), (dict(groups=()), "groups"), (dict(groups=["palm"]), "groups"),
    (dict(groups=("palm", "palm")), "groups"), (dict(groups=("palm",), thumb_sweep_mm=5.0), "thumb_sweep_mm"),
    (dict(thumb_seen_share=1.5), "thumb_seen_share"), (dict(shape_prior=-0.1), "shape_prior"),
    (dict(shape_prior=float("nan")), "shape_prior"),
])
def test_calibration_settings_are_checked(bad, match):
    with pytest.raises(ValueError, match=match):
        CalibrationSettings(**bad)


def test_thumb_sweep_default_follows_the_rig(cpu):
    """thumb_sweep_mm=None (the default): the sweep runs with two cameras or more and is off
    with one (measured worse from one RGB-D camera, docs/results.md "Hand shape"); a number overrides."""
    from taichand.calibrate import THUMB_SWEEP_MM, Calibrator, default_thumb_sweep
    from taichand.synth import default_rig

    assert default_thumb_sweep(1) == 0.0 and default_thumb_sweep(2) == default_thumb_sweep(8) == THUMB_SWEEP_MM > 0
    small = TrackerSettings(particles=8, generations=2, tile=16)
    assert Calibrator(default_rig(1), small).thumb_sweep_mm == 0.0
    assert Calibrator(default_rig(2), small).thumb_sweep_mm == THUMB_SWEEP_MM
    assert Calibrator(default_rig(1), small, CalibrationSettings(thumb_sweep_mm=5.0)).thumb_sweep_mm == 5.0


def test_shape_prior_default_follows_the_rig(cpu):
    """shape_prior=None (the default): the prior is on with one camera (measured better there,
    docs/results.md "Hand shape", "A prior toward the starting hand") and off with more (measured worse
    with two views); a number overrides, 0 removes it from the shape search."""
    from taichand.calibrate import SHAPE_PRIOR_ONE_CAMERA, Calibrator, default_shape_prior
    from taichand.synth import default_rig

    assert default_shape_prior(1) == SHAPE_PRIOR_ONE_CAMERA > 0 and default_shape_prior(2) == default_shape_prior(8) == 0
    small = TrackerSettings(particles=8, generations=2, tile=16)
    one = Calibrator(default_rig(1), small)
    assert one.shape_prior == SHAPE_PRIOR_ONE_CAMERA and one.search._prior is not None
    assert one.search._prior[2] == pytest.approx(SHAPE_PRIOR_ONE_CAMERA)  # x 1 view
    two = Calibrator(default_rig(2), small)
    assert two.shape_prior == 0 and two.search._prior is None
    forced = Calibrator(default_rig(2), small, CalibrationSettings(shape_prior=0.1))
    assert forced.search._prior[2] == pytest.approx(0.2)  # per frame and view: x 2 views
    assert Calibrator(default_rig(1), small, CalibrationSettings(shape_prior=0.0)).search._prior is None


def test_parts_fitted_and_what_one_camera_sees_of_the_thumb(cpu):
    """groups=None (the default): every part; with one camera and thumb_seen_share > 0, the
    thumb only where the first pass saw it (its median share of the rendered hand at least the
    threshold); an asked-for thumb sweep fits the thumb anyway. The ring's camera 0 sees the hand
    from the little finger's side, where the thumb hides (share measured 0.000 on this clip):
    with the threshold at 0.07 a fit of a hand with longer fingers leaves every thumb dimension
    the starting hand's (to float32 precision) and moves the others; by default the same fit
    fits the thumb and measures no share."""
    from taichand.calibrate import PARTS, default_groups
    from taichand.shape import group_indices

    assert track_app.CALIBRATION_PARTS == PARTS  # what --calibrate-groups accepts
    no_thumb = tuple(g for g in PARTS if g != "thumb")
    assert default_groups(1) == default_groups(2, 0.0, 0.07) == default_groups(1, 0.1, 0.07) == PARTS
    assert default_groups(1, None, 0.07) == default_groups(1, 0.01, 0.07) == no_thumb
    small = TrackerSettings(particles=8, generations=2, tile=16)
    assert Calibrator(default_rig(2), small, CalibrationSettings(groups=("ring", "palm"))).groups == ("palm", "ring")
    assert "thumb" in Calibrator(default_rig(1), small, CalibrationSettings(thumb_sweep_mm=5.0, thumb_seen_share=0.07)).groups

    d, _, true = _longer_fingers()
    rig = default_rig(1)
    seq = SyntheticSequence(HandModel(shape=true), rig, num_frames=6)
    clip = [seq.frame(n).observations for n in range(6)]
    budget = dict(rounds=1, particles=8, generations=4, candidates=2, wide_candidates=0, every=2)
    cal = Calibrator(rig, TrackerSettings(particles=16, generations=6, tile=32),
                     CalibrationSettings(thumb_seen_share=0.07, **budget))
    res = cal.fit(clip, seq.poses[0])
    assert cal.groups == no_thumb and cal.thumb_share < 0.07, cal.thumb_share
    assert res.groups == no_thumb and res.thumb_share == cal.thumb_share and "thumb_share" not in res.history[0]
    x0, x = d.to_vector(), res.shape.to_vector()
    thumb = group_indices("thumb")
    np.testing.assert_allclose(x[thumb], x0[thumb], rtol=1e-6)  # to float32 precision: the search runs in f32
    assert np.abs(np.delete(x, thumb) - np.delete(x0, thumb)).max() > 0.1
    cal = Calibrator(rig, TrackerSettings(particles=16, generations=6, tile=32), CalibrationSettings(**budget))
    res = cal.fit(clip, seq.poses[0])
    assert cal.groups == res.groups == PARTS and res.thumb_share is None


def test_calibration_tile_is_its_own(cpu):
    """CalibrationSettings.tile sets the tile of calibration's tracker and shape search; None
    keeps the tracking settings' tile."""
    rig, ts = default_rig(2), TrackerSettings(particles=8, generations=2, tile=32)
    small = dict(particles=4, generations=2, candidates=2, wide_candidates=0)
    cal = Calibrator(rig, ts, CalibrationSettings(tile=48, **small))
    assert cal.tracker.settings.tile == 48 and cal.search.renderer.H == 48
    cal = Calibrator(rig, ts, CalibrationSettings(**small))
    assert cal.tracker.settings.tile == 32 and cal.search.renderer.H == 32


@pytest.fixture(scope="module")
def odd_hand(cpu, tmp_path_factory):
    return synth_dataset(tmp_path_factory, "hand", "--hand", "random", "--seed", "3")


def test_synth_hand_random_writes_the_true_hand(odd_hand):
    true = HandShape.load(odd_hand / "hand_true.json")
    assert true == HandShape.random(np.random.default_rng([3, 15]))
    gt = json.loads((odd_hand / "groundtruth.json").read_text())
    poses, ref = np.array(gt["poses"]), np.array(gt["reference_points"])
    np.testing.assert_allclose(ref, HandModel(shape=true).reference_points(poses), atol=1e-3)
    assert not np.allclose(ref, HandModel().reference_points(poses), atol=1.0)  # another hand's points


def test_track_with_the_true_hand_and_calibrate(odd_hand, tmp_path, capsys):
    """--hand uses a shape; --calibrate fits one (here with the scale sweep), writes it and logs
    it to the recording."""
    rrd, poses = tmp_path / "run.rrd", tmp_path / "poses.jsonl"
    assert track_app.main([str(odd_hand), "--hand", str(odd_hand / "hand_true.json"), "--save", str(rrd),
                           "--out", str(poses)] + TRACK) == 0
    assert len(poses.read_text().splitlines()) == 4
    rrd2, poses2 = tmp_path / "cal.rrd", tmp_path / "cal.jsonl"
    assert track_app.main([str(odd_hand), "--calibrate", "2", "--calibrate-every", "2", "--calibrate-rounds", "1",
                           "--calibrate-scale-sweep", "0.1", "--save", str(rrd2), "--out", str(poses2)] + TRACK) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "calibrated the hand on 2 multiframes" in out and "scale sweep chose" in out, out
    assert "calibrated from one camera" not in captured.err  # two views here
    fitted = HandShape.load(tmp_path / "cal.hand.json")
    assert fitted != HandShape()
    assert [json.loads(l)["frame"] for l in poses2.read_text().splitlines()] == [0, 1, 2, 3]
    paths = entity_paths(rrd2)
    assert {"/calibration/hand/primitives", "/calibration/hand_json", "/calibration/E"} <= paths, paths
    with pytest.raises(SystemExit) as e:  # a sweep wider than calibration's search box
        track_app.main([str(odd_hand), "--calibrate", "2", "--calibrate-thumb-sweep", "20", "--headless",
                        "--out", str(tmp_path / "bad.jsonl")] + TRACK)
    assert e.value.code == 2 and "--calibrate-thumb-sweep" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # a scale sweep beyond its range: refused before anything is written
        track_app.main([str(odd_hand), "--calibrate", "2", "--calibrate-scale-sweep", "0.6", "--save",
                        str(tmp_path / "bad.rrd"), "--out", str(tmp_path / "bad.jsonl")] + TRACK)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "scale_sweep must be in [0, 0.4]" in err, err
    assert not (tmp_path / "bad.rrd").exists() and not (tmp_path / "bad.jsonl").exists()


def test_track_refine_writes_the_refined_hand(odd_hand, tmp_path, capsys):
    """--refine: a ring of 2 frames and a refinement every 2 tracked frames: 2 refinements in 4
    frames, the refined hand written beside the poses; bad refine settings are one line, exit 2."""
    poses = tmp_path / "ref.jsonl"
    assert track_app.main([str(odd_hand), "--refine", "--refine-frames", "2", "--refine-interval", "2",
                           "--refine-every", "1", "--headless", "--out", str(poses)] + TRACK) == 0
    out = capsys.readouterr().out
    assert re.search(r"shape refined [12] of 2 times", out), out
    assert HandShape.load(tmp_path / "ref.hand.json") != HandShape()
    with pytest.raises(SystemExit) as e:
        track_app.main([str(odd_hand), "--refine", "--refine-frames", "1", "--headless", "--out", str(poses)] + TRACK)
    assert e.value.code == 2 and "--refine" in capsys.readouterr().err


@pytest.mark.parametrize("content, match", [
    ({"fingers": {"index": {"lengths": [41, 0, 20]}}}, r"fingers\.index\.lengths\[1\]"),
    ({"palm": {"width": "wide"}}, r"palm\.width"),
])
def test_bad_hand_file_is_one_line_and_exit_2(odd_hand, tmp_path, capsys, content, match):
    f = tmp_path / "hand.json"
    f.write_text(json.dumps(content))
    with pytest.raises(SystemExit) as e:
        track_app.main([str(odd_hand), "--hand", str(f), "--save", str(tmp_path / "r.rrd")] + TRACK)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and re.search(match, err[0]), err


def test_synth_bad_hand_file(tmp_path, capsys):
    f = tmp_path / "hand.json"
    f.write_text("{")
    assert synth_app.main([str(tmp_path / "out"), "--hand", str(f), "--frames", "1", "--arch", "cpu", "--no-progress"]) == 2
    assert "not valid JSON" in capsys.readouterr().err


def test_online_refiner_moves_the_tracked_fingers_toward_the_truth(cpu):
    """OnlineRefiner on the clip of test_calibration_recovers_longer_fingers (index to little 12 %
    longer), refining while tracking from the default hand: a ring of 4 frames (every 2nd
    tracked), a whole round (palm and every finger) every 4 tracked frames once the ring is full:
    4 refinements in 20 frames. Measured: the mean bone error of the index to little fingers
    2.85, 3.01, 2.97, 2.77 mm after each (default hand 3.38; offline calibration on 4 frames of
    this clip, 1 round: 2.48). Bound 0.9 x the default's (3.04 mm), a 0.27 mm margin; the
    tracker must track with the refiner's shape."""
    from taichand.calibrate import OnlineRefiner, RefineSettings
    from taichand.tracker import Tracker

    d, L, true = _longer_fingers()
    rig = default_rig(3)
    seq = SyntheticSequence(HandModel(shape=true), rig, num_frames=20)
    tr = Tracker(HandModel(), rig, TrackerSettings(particles=32, generations=15, tile=48), init_pose=seq.poses[0])
    cal = CalibrationSettings(particles=16, generations=8, candidates=4, wide_candidates=0)
    ref = OnlineRefiner(tr, RefineSettings(every=2, frames=4, interval=4, groups=6, calibration=cal))
    for n in range(20):
        obs = seq.frame(n).observations
        ref.update(obs, tr.step(obs))
    assert ref.tracked == 20 and ref.steps == 4 and len(ref.ring) == 4
    err = lambda s: float(np.abs(np.asarray(s.lengths)[1:] - L[1:]).mean())
    assert err(ref.shape) < 0.9 * err(d), (err(ref.shape), err(d), np.asarray(ref.shape.lengths) - L)
    assert ref.changes >= 1 and tr.model.shape == ref.shape


def test_refine_settings_are_checked():
    from taichand.calibrate import RefineSettings

    with pytest.raises(ValueError, match="frames"):
        RefineSettings(frames=1)
    with pytest.raises(ValueError, match="interval"):
        RefineSettings(interval=0)
    with pytest.raises(ValueError, match="search"):
        RefineSettings(calibration=CalibrationSettings(search="all"))


def test_shape_study_runs_the_chosen_trackings(cpu, tmp_path):
    """apps.shape_study --tracks default refined: no calibration; in 3 frames the refiner's ring
    (10 frames) never fills, so the refined tracking is the default one, pose for pose."""
    from apps import shape_study

    assert shape_study.main(["--hands", "0", "--views", "2", "--frames", "3", "--particles", "8", "--generations", "3",
                             "--tracks", "default", "refined", "--arch", "cpu", "--out", str(tmp_path)]) == 0
    row = json.loads((tmp_path / "results.json").read_text())[0]
    assert "calibrated" not in row and "track_true" not in row
    assert row["track_refined"]["per_frame_mm"] == row["track_default"]["per_frame_mm"]
    assert row["track_refined"]["refine_steps"] == 0
    assert "| 0 | 2 |" in (tmp_path / "table.md").read_text()


def test_thumb_sweep_finds_a_moved_thumb_base(cpu):
    """The default hand with its thumb's base moved by (10, -10, 10) mm, a point of the sweep's
    grid: the sweep (CalibrationSettings.thumb_sweep_mm = 10, 3 steps per axis) moves the start's
    base to it or to one of its three grid neighbours 10 mm away (every other grid point is 14 mm
    or more from it, the start 17.3), and the summed E after it is below the starting shape's.
    Measured: it picked (0, -10, 10), the x offset being the one the views see least. On this clip
    (4 views, 32 x 15, tile 48, frames 0, 3, 6; apps.thumb_probe's two starts): the default hand
    tracks the thumb tip 15 mm off; re-fitted from the thumb at rest the true hand scores 41.25
    (thumb tip 2.4 mm) against 43.82 for the default as tracked. The round after the sweep runs
    shape swarms of one generation, whose particle 0 is the sweep's shape."""
    d = HandShape()
    offset = np.array([10.0, -10.0, 10.0])
    b = np.asarray(d.bases)
    b[0] += offset
    true = replace(d, bases=b)
    rig = default_rig(4)
    seq = SyntheticSequence(HandModel(shape=true), rig, num_frames=7)
    clip = [seq.frame(n).observations for n in range(7)]
    cal = Calibrator(rig, TrackerSettings(particles=32, generations=15, tile=48),
                     CalibrationSettings(rounds=1, particles=4, generations=1, candidates=2, wide_candidates=0,
                                         every=3, thumb_sweep_mm=10.0))
    res = cal.fit(clip, seq.poses[0])
    sweep = res.history[0]
    assert sweep["thumb_sweep"] and sweep["E_after_poses"] < res.initial_E
    found = np.asarray(sweep["thumb_base_offset_mm"])
    assert np.linalg.norm(found - offset) <= 10.0 + 1e-6, found


def test_scale_sweep_finds_a_smaller_hand(cpu):
    """The default hand at 0.88 of its size: the scale sweep (CalibrationSettings.scale_sweep =
    0.2, 9 factors 0.80, 0.85, ..., 1.20) picks one of the two grid factors next to it (0.85 or
    0.90; every other one is 0.07 or more away, the start 0.12), and the summed E after it is
    below the starting shape's. Measured (3 views, 32 x 15, tile 48, frames 0, 3, 6): it chose 0.90, the summed E 41.34 -> 31.43 (29.74 after the round)."""
    true = HandShape(scale=0.88)
    rig = default_rig(3)
    seq = SyntheticSequence(HandModel(shape=true), rig, num_frames=7)
    clip = [seq.frame(n).observations for n in range(7)]
    cal = Calibrator(rig, TrackerSettings(particles=32, generations=15, tile=48),
                     CalibrationSettings(rounds=1, particles=4, generations=1, candidates=2, wide_candidates=0,
                                         every=3, thumb_sweep_mm=0.0, scale_sweep=0.2))
    res = cal.fit(clip, seq.poses[0])
    sweep = res.history[0]
    assert sweep["scale_sweep"] and sweep["E_after_poses"] < res.initial_E
    assert sweep["scale"] in (pytest.approx(0.85), pytest.approx(0.90)), sweep
    assert res.shape.scale == pytest.approx(sweep["scale"])  # the rounds keep the scale


@pytest.mark.parametrize("cut", ["hypothesis", "estimate"])
def test_shape_search_scores_what_the_tracker_scores_with_an_arm(cpu, model, cut):
    """Calibration's objective is the tracker's, its forearm cut included: on a depth frame with
    an arm in view, the shape search's E of the true pose and the default shape is the tracker's
    E of that pose on the same tiles (with the cut per hypothesis the tiles keep the arm, so a
    search without the cut would score the arm too)."""
    from taichand.calibrate import ShapeSearch
    from taichand.cues import DepthSettings
    from taichand.synth import DepthSensor, Forearm, SceneRenderer, kinect_rig
    from taichand.tracker import Tracker

    rig = kinect_rig()
    pose = SyntheticSequence(model, rig, num_frames=1).poses[0]
    scene = SceneRenderer(model, rig, forearm=Forearm())
    o = scene.observations(pose)[0]
    obs = [o._replace(depth=DepthSensor(noise_scale=0.0).measure(scene.last_z[0], np.random.default_rng(0))
                      .astype(np.float32))]
    settings = TrackerSettings(particles=8, generations=2, tile=32, depth=DepthSettings(forearm_cut=cut))
    tr = Tracker(model, rig, settings, init_pose=pose)
    tr.step(obs)
    e_tracker = float(tr.score_poses(pose[None])[0])
    search = ShapeSearch(model, 1, 32, particles=2, settings=settings, max_generations=1)
    search.set_frame(0, tr.tile_buffers())
    search.set_poses(pose[None])
    assert search.score(HandShape()) == pytest.approx(e_tracker, rel=1e-3)
    uncut = ShapeSearch(model, 1, 32, particles=2, settings=replace(settings, depth=DepthSettings(forearm_cut="off")),
                        max_generations=1)
    uncut.set_frame(0, tr.tile_buffers())
    uncut.set_poses(pose[None])
    if cut == "hypothesis":  # the arm is in the tiles: scoring it without the cut costs the true pose
        assert uncut.score(HandShape()) > e_tracker + 2.0


def test_shape_prior_adds_its_reference_to_every_shapes_score(arch, model):
    """CalibrationSettings.shape_prior: the shape search's summed E gains the numpy reference's
    prior times the frames, per shape, for shapes sent as a device array (the swarm's) and as
    host rows; the dimensions calibration keeps fixed add nothing; a weight of 0 removes it."""
    import taichi as ti

    from taichand.calibrate import ShapeSearch
    from taichand.shape import NUM_SHAPE
    from taichand.tracker import Tracker

    from .reference.shape_ref import shape_prior

    rig = default_rig(2)
    seq = SyntheticSequence(model, rig, num_frames=2)
    settings = TrackerSettings(particles=8, generations=2, tile=16)
    tr = Tracker(model, rig, settings, init_pose=seq.poses[0])
    search = ShapeSearch(model, 2, 16, particles=3, settings=settings, max_generations=1)
    for n in range(2):
        tr.step(seq.frame(n).observations)
        search.set_frame(n, tr.tile_buffers())
    search.set_poses(seq.poses[:2])
    lo, hi = CalibrationSettings().bounds(HandShape())
    rng = np.random.default_rng(3)
    x = np.clip(HandShape().to_vector() + rng.normal(size=(3, NUM_SHAPE)) * 0.3 * (hi - lo), lo, hi).astype(np.float32)
    x[:, 0] = 1.1  # the scale: fixed in the search box, so no prior term
    dev = ti.ndarray(ti.f32, (3, NUM_SHAPE))
    dev.from_numpy(x)
    search.evaluate(dev)
    plain = search.total.to_numpy().astype(np.float64)
    centre, half = HandShape().to_vector(), 0.5 * (hi - lo)
    assert half[0] == 0 and (half > 0).sum() > 40
    search.set_prior(centre, half, 0.07)
    search.evaluate(dev)
    expected = plain + 2 * shape_prior(x, centre, half, 0.07)
    assert np.all(expected > plain + 0.01)
    np.testing.assert_allclose(search.total.to_numpy(), expected, rtol=1e-4)
    search.evaluate(x)  # host rows
    np.testing.assert_allclose(search.total.to_numpy(), expected, rtol=1e-4)
    search.set_prior(centre, half, 0.0)
    search.evaluate(dev)
    np.testing.assert_allclose(search.total.to_numpy(), plain, rtol=1e-6)


def test_which_rigs_are_calibrated_by_default():
    """One or two cameras, all with depth, no hand given: calibrated; colour, mixed or larger
    rigs and a given hand: not (docs/results.md, "Calibration by default with depth cameras")."""
    from taichand.calibrate import default_calibration_frames

    n = AUTO_CALIBRATE_FRAMES
    assert [default_calibration_frames(c, d, False) for c, d in ((1, 1), (2, 2), (1, 0), (2, 1), (2, 0), (3, 3), (8, 0))] \
        == [n, n, 0, 0, 0, 0, 0]
    assert default_calibration_frames(1, 1, True) == 0 and default_calibration_frames(2, 2, True) == 0


def test_a_colour_recording_is_not_calibrated_by_default_but_says_how(tmp_path_factory, tmp_path, capsys):
    """Two colour views, long enough for a calibration: tracked with the average hand, and
    apps.track names --calibrate with what it measured; with --hand it says nothing of it."""
    d = synth_dataset(tmp_path_factory, "colour30", frames=3 * AUTO_CALIBRATE_FRAMES)
    for extra, said in (([], True), (["--hand", str(tmp_path / "avg.json")], False)):
        HandShape().save(tmp_path / "avg.json")
        out = tmp_path / f"c{len(extra)}.jsonl"
        assert track_app.main([str(d), "--headless", "--out", str(out)] + extra + TRACK) == 0
        captured = capsys.readouterr()
        assert (track_app.COLOUR_CALIBRATION_HINT in captured.err) == said, captured.err
        assert "calibrated the hand" not in captured.out and not out.with_suffix(".hand.json").exists()


def test_one_depth_camera_is_calibrated_by_default_and_says_how_far_to_trust_it(tmp_path_factory, tmp_path, capsys):
    """A recorded source of one depth camera is calibrated without --calibrate (on
    calibrate.AUTO_CALIBRATE_FRAMES multiframes, every --calibrate-every-th), fits and tracks as with more
    cameras (with --calibrate-thumb-seen it says how much of the hand the thumb was and whether it
    was fitted), then says how far a one-camera fit is to be trusted; --calibrate 0 and a source
    shorter than the clip track with the average hand, saying why."""
    n = AUTO_CALIBRATE_FRAMES
    one = synth_dataset(tmp_path_factory, "hand1", "--views", "1", "--depth", "--hand", "random", "--seed", "3",
                        frames=n + 1)
    assert track_app.main([str(one), "--calibrate-every", "1", "--calibrate-rounds", "1",
                           "--calibrate-thumb-seen", "0.07", "--headless", "--out", str(tmp_path / "one.jsonl")] + TRACK) == 0
    captured = capsys.readouterr()
    assert f"first fitting the hand's shape to {n} of the first {n} multiframes" in captured.err, captured.err
    assert re.search(r"calibrated the hand on \d+ multiframes", captured.out), captured.out
    assert re.search(r"the thumb is \d+\.\d % of the hand the camera shows", captured.out), captured.out
    assert track_app.ONE_CAMERA_CALIBRATION_NOTE in captured.err
    assert HandShape.load(tmp_path / "one.hand.json") != HandShape()
    assert len((tmp_path / "one.jsonl").read_text().splitlines()) == n + 1
    for extra, said in ((["--calibrate", "0"], None), (["--frames", str(n - 1)], f"fewer than the {n} it takes")):
        out = tmp_path / f"off{len(extra[1])}.jsonl"
        assert track_app.main([str(one), "--calibrate-every", "1", "--headless", "--out", str(out)] + extra + TRACK) == 0
        captured = capsys.readouterr()
        assert "calibrated the hand" not in captured.out and not out.with_suffix(".hand.json").exists()
        assert said is None or said in captured.err, captured.err
