"""apps.experiments on taichand.batch's Runner: cells in process (no Ray), resume from
runs/<cell>.json, a failing cell reported while the others finish, and (where Ray can start) the
same cells on two Ray workers giving the same results.

The grid is the targets study's 2-view 16x20 setting on 3 frames of the synthetic sequence.
"""
import csv
import json
import sys

import pytest

from apps import experiments

GRID = ["--only", "targets", "--targets", "2", "--frames", "3", "--arch", "cpu"]
CELLS = [f"targets-V2-16x20-s{s}" for s in (0, 1)]


def results(out):
    with open(out / "results.csv") as f:
        return list(csv.DictReader(f))


def saved(out):
    return {p.stem: p for p in (out / "runs").glob("*.json")}


@pytest.fixture(scope="module")
def first(cpu, tmp_path_factory):
    """Two cells (seeds 0 and 1), in this process, with Ray made unimportable: it must not need it."""
    out = tmp_path_factory.mktemp("experiments") / "first"
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(sys.modules, "ray", None)  # `import ray` raises ImportError
        rc = experiments.main(GRID + ["--seeds", "0", "1", "--out", str(out)])
    return rc, out


def test_cells_run_in_process_and_are_saved(first):
    rc, out = first
    assert rc == 0
    rows = results(out)
    assert [(r["study"], r["seed"], r["views"], r["particles"], r["generations"], r["frames"]) for r in rows] == \
        [("targets", "0", "2", "16", "20", "3"), ("targets", "1", "2", "16", "20", "3")]
    assert all(0 <= float(r["mean_error_mm"]) < 30 for r in rows)  # from the true first pose
    # the poses as apps.track writes them, scored beside: with 3 frames every window's parabola
    # passes through its three poses, so they are the tracked ones
    assert all(float(r["smoothed_error_mm"]) == pytest.approx(float(r["mean_error_mm"]), abs=1e-4) for r in rows)
    files = saved(out)
    assert sorted(files) == CELLS
    for name, row in zip(CELLS, rows):
        got = json.loads(files[name].read_text())
        assert got["name"] == name and got["study"] == "targets" and got["key"]["frames"] == 3
        assert got["result"]["mean_error_mm"] == pytest.approx(float(row["mean_error_mm"]))
        assert len(got["result"]["per_frame_error_mm"]) == 3
    assert (out / "experiments.rrd").stat().st_size > 0 and "| targets | 0 | 2 | 16 | 20 |" in (out / "table.md").read_text()


def test_rerun_loads_saved_cells(first, tmp_path, monkeypatch, capsys):
    import shutil

    _, ref = first
    out = tmp_path / "again"
    shutil.copytree(ref, out)
    mtimes = {n: p.stat().st_mtime_ns for n, p in saved(out).items()}

    def must_not_run(*a, **kw):
        raise AssertionError("a saved cell was run again")

    monkeypatch.setattr(experiments, "run_sequence", must_not_run)
    assert experiments.main(GRID + ["--seeds", "0", "1", "--out", str(out)]) == 0
    assert "2 of 2 cells loaded" in capsys.readouterr().out
    assert results(out) == results(ref)  # the same rows, the saved fps included
    assert {n: p.stat().st_mtime_ns for n, p in saved(out).items()} == mtimes

    # Other settings (frames) do not match the saved cells: they run. --redo runs saved ones too.
    calls = []

    def fake(cache, model, views, particles, generations, noise=0.0, tile=64, seed=0, label="", depth=None,
             objective=None, init="true", tracker=None, segment="skin"):
        calls.append((cache.frames, seed))
        r = json.loads((ref / "runs" / f"{CELLS[seed]}.json").read_text())["result"]
        return {**r, "frames": cache.frames}

    monkeypatch.setattr(experiments, "run_sequence", fake)
    assert experiments.main(GRID[:-4] + ["--frames", "2", "--arch", "cpu", "--seeds", "0", "--out", str(out)]) == 0
    assert calls == [(2, 0)]
    assert experiments.main(GRID + ["--seeds", "0", "1", "--out", str(out), "--redo"]) == 0
    assert calls[1:] == [(3, 0), (3, 1)]


def test_failed_cell_is_reported_and_the_others_finish(cpu, tmp_path, monkeypatch, capsys):
    real = experiments.run_sequence

    def fails_for_seed_1(*a, **kw):
        if kw.get("seed") == 1:
            raise RuntimeError("boom\nsecond line")
        return real(*a, **kw)

    monkeypatch.setattr(experiments, "run_sequence", fails_for_seed_1)
    out = tmp_path / "fail"
    assert experiments.main(GRID + ["--seeds", "0", "1", "2", "--out", str(out)]) == experiments.EXIT_FAILED
    err = capsys.readouterr().err
    assert "1 of 3 cells failed" in err and "targets-V2-16x20-s1: RuntimeError: boom" in err and "second line" not in err
    assert [r["seed"] for r in results(out)] == ["0", "2"]
    assert sorted(saved(out)) == ["targets-V2-16x20-s0", "targets-V2-16x20-s2"]
    assert "Traceback" in (out / "runs" / "targets-V2-16x20-s1.error.txt").read_text()
    assert "## Failed cells" in (out / "table.md").read_text()

    # Running again runs only the failed cell; the rows keep the grid's order.
    calls = []

    def ok(*a, **kw):
        calls.append(kw["seed"])
        return real(*a, **kw)

    monkeypatch.setattr(experiments, "run_sequence", ok)
    assert experiments.main(GRID + ["--seeds", "0", "1", "2", "--out", str(out)]) == 0
    assert calls == [1]
    assert [r["seed"] for r in results(out)] == ["0", "1", "2"]
    assert not (out / "runs" / "targets-V2-16x20-s1.error.txt").exists()


# ---------------------------------------------------------------------------- on a real local Ray

def test_ray_workers_give_the_in_process_results(ray_local, first, tmp_path):
    _, ref = first
    out = tmp_path / "ray"
    assert experiments.main(GRID + ["--seeds", "0", "1", "--out", str(out), "--workers", "2"]) == 0
    drop = ("fps",)
    assert [{k: v for k, v in r.items() if k not in drop} for r in results(out)] == \
        [{k: v for k, v in r.items() if k not in drop} for r in results(ref)]
    import os

    pids = {json.loads(p.read_text())["worker"]["pid"] for p in saved(out).values()}
    assert os.getpid() not in pids


def test_tracker_overrides_reach_the_cells_and_bad_ones_are_refused(tmp_path, capsys):
    """--set NAME=VALUE, --tile, --segment and --renderer go into every cell's spec and name (the Tracker is
    built with them); a name that is no numeric TrackerSettings field, a value of the wrong kind or one the
    tracker refuses (a tile of 0, say), and --frames 0, exit with the bad-input status before
    anything runs."""
    ns = type("Args", (), {})()
    ns.only, ns.targets, ns.quick, ns.seed, ns.seeds, ns.tile = ["targets"], ["2"], False, 0, None, 48
    ns.hold_tolerance, ns.depth_set, ns.budget_views, ns.segment = None, "all", [2, 8], "depth"
    ns.renderer = "quadrics"
    ns.tracker_overrides = experiments.parse_overrides(["jump_particles=6", "predict=0.5"])
    (study, name, spec), = experiments.grid_cells(ns, 3)
    assert spec["tile"] == 48 and spec["tracker"] == {"jump_particles": 6, "predict": 0.5} and spec["segment"] == "depth"
    assert name == "targets-V2-16x20-T48-jump_particles6-predict0.5-segdepth-s0"
    ns.segment = "auto"  # the default: not stored, so cells saved before the option still match
    (_, name, spec), = experiments.grid_cells(ns, 3)
    assert "segment" not in spec and name == "targets-V2-16x20-T48-jump_particles6-predict0.5-s0"
    ns.renderer = "capsules"
    (_, name, spec), = experiments.grid_cells(ns, 3)
    assert spec["renderer"] == "capsules" and name == "targets-V2-16x20-T48-jump_particles6-predict0.5-capsules-s0"
    # A field of the objective's or the depth views' settings, by GROUP.NAME, lands in that group.
    from taichand.tracker import TrackerSettings

    nested = experiments.parse_overrides(["objective.occlusion_margin_mm=0", "depth.forearm_margin_mm=25", "predict=0.5"])
    s = experiments.apply_overrides(TrackerSettings(), nested)
    assert (s.objective.occlusion_margin_mm, s.depth.forearm_margin_mm, s.predict) == (0.0, 25.0, 0.5)
    assert s.objective.lam_d == TrackerSettings().objective.lam_d and s.objective_settings(False).occlusion_margin_mm == 0.0
    for bad, says in ((["--set", "jump_particles=1.5"], "whole number"), (["--set", "sigma=3"], "NAME=VALUE"),
                      (["--set", "objective.lam_x=3"], "NAME=VALUE"), (["--set", "depth.forearm_margin_mm=-4"], "forearm_margin_mm"),
                      (["--set", "predict=fast"], "not a number"), (["--set", "particles=8"], "NAME=VALUE"),
                      (["--tile", "0"], "tile must be a positive integer"),
                      (["--hold-tolerance", "-5"], "hold_tolerance must be"),
                      (["--set", "predict=-1"], "predict must be"), (["--frames", "0"], "--frames must be >= 2")):
        rc = experiments.main(GRID + bad + ["--out", str(tmp_path / "bad")])
        assert rc == experiments.EXIT_BAD_INPUT and says in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_cells_shared_by_two_studies_run_once_longest_first(first, tmp_path, monkeypatch, capsys):
    """The noise study's 0 % cell has the views study's 8-view settings: it runs once and both
    rows carry its result; the cells start longest first (8 views with noise before 8 without,
    1 view last); --view-counts / --noise-levels pick the grid and a bad level is refused."""
    _, ref = first
    template = json.loads((ref / "runs" / f"{CELLS[0]}.json").read_text())["result"]
    calls = []

    def fake(cache, model, views, particles, generations, noise=0.0, tile=64, seed=0, label="", depth=None,
             objective=None, init="true", tracker=None, segment="skin"):
        calls.append((views, noise))
        return {**template, "views": views, "particles": particles, "generations": generations, "noise": noise,
                "mean_error_mm": 10.0 * views + 100 * noise}

    monkeypatch.setattr(experiments, "run_sequence", fake)
    out = tmp_path / "vn"
    args = ["--only", "views", "noise", "--quick", "--frames", "2", "--arch", "cpu", "--out", str(out)]
    assert experiments.main(args + ["--view-counts", "1", "8", "--noise-levels", "0", "10"]) == 0
    assert calls == [(8, 0.1), (8, 0.0), (1, 0.0)]
    rows = [(r["study"], int(r["views"]), float(r["noise"]), float(r["mean_error_mm"])) for r in results(out)]
    assert rows == [("views", 1, 0.0, 10.0), ("views", 8, 0.0, 80.0), ("noise", 8, 0.0, 80.0), ("noise", 8, 0.1, 90.0)]
    assert sorted(saved(out)) == ["noise-V8-32x15-N10-s0", "views-V1-32x15-s0", "views-V8-32x15-s0"]
    # A rerun loads all three, the shared cell through the views study's file.
    assert experiments.main(args + ["--view-counts", "1", "8", "--noise-levels", "0", "10"]) == 0
    assert len(calls) == 3
    capsys.readouterr()
    assert experiments.main(args + ["--noise-levels", "120"]) == experiments.EXIT_BAD_INPUT
    assert "--noise-levels" in capsys.readouterr().err
