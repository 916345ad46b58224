"""PreparedKernel: Taichi's launches without the per-call checks, on the arrays it has checked."""
import numpy as np
import pytest
import taichi as ti

from taichand.launch import PreparedKernel


@ti.kernel
def _axpy(x: ti.types.ndarray(ti.f32, ndim=1), y: ti.types.ndarray(ti.f32, ndim=1), a: ti.f32, n: ti.i32,
          s: ti.u32):
    for i in range(n):
        y[i] += a * x[i] + ti.cast(s, ti.f32)


def _arr(values, dtype=ti.f32):
    out = ti.ndarray(dtype, len(values))
    out.from_numpy(np.asarray(values, np.float32 if dtype == ti.f32 else np.int32))
    return out


@pytest.mark.parametrize("fast", ["1", "0"])
def test_prepared_kernel_launches_like_taichi_and_rechecks_new_arrays(arch, monkeypatch, fast):
    monkeypatch.setenv("TAICHAND_FAST_LAUNCH", fast)
    k = PreparedKernel(_axpy)
    x, y = _arr(np.arange(8)), _arr(np.zeros(8))
    k(x, y, 2.0, 8, 1)  # through Taichi's path, then prepared
    assert (k._arrays is not None) == (fast == "1")
    k(x, y, 0.5, 6, 3)  # the prepared launch: scalars of each kind set from the annotations
    want = 2.0 * np.arange(8) + 1 + np.where(np.arange(8) < 6, 0.5 * np.arange(8) + 3, 0)
    np.testing.assert_allclose(y.to_numpy(), want)
    # On cpu the launch context is kept and launched again with new scalars, on arrays whose
    # contents changed in between (the pointers it holds are the arrays' own memory).
    assert (k._ctx is not None) == (fast == "1" and arch == "cpu")
    x.from_numpy(np.full(8, 2.0, np.float32))
    y.from_numpy(want.astype(np.float32))
    k(x, y, -1.0, 8, 2)
    k(x, y, 0.25, 3, 0)
    want = want + 0.0 + np.where(np.arange(8) < 3, 0.5, 0)
    np.testing.assert_allclose(y.to_numpy(), want)
    y2 = _arr(np.ones(8))
    k(x, y2, 1.0, 8, 0)  # another array: Taichi's path again
    np.testing.assert_allclose(y2.to_numpy(), 3)
    k(x, y2, 1.0, 8, 0)  # ... then prepared on it, with a context of its own
    np.testing.assert_allclose(y2.to_numpy(), 5)
    np.testing.assert_allclose(y.to_numpy(), want)  # the first array untouched
    with pytest.raises(Exception, match="(?i)dtype|type"):
        k(x, _arr(np.zeros(8), ti.i32), 1.0, 8, 0)  # a wrong array is refused by Taichi's checks
    with pytest.raises(TypeError, match="expected 5 arguments"):
        k(x, y, 1.0)


def test_prepared_kernel_refuses_templates(cpu):
    @ti.kernel
    def templated(x: ti.template()):
        pass

    with pytest.raises(TypeError, match="not an ndarray or a scalar"):
        PreparedKernel(templated)


def test_prepared_kernel_prepares_again_after_a_reset(cpu):
    """A new Taichi runtime (taichand.init resets Taichi) empties Taichi's compiled-kernel cache;
    the prepared kernel notices and goes through Taichi's path with the new arrays."""
    import taichand

    k = PreparedKernel(_axpy)
    x, y = _arr(np.arange(4)), _arr(np.zeros(4))
    k(x, y, 1.0, 4, 0)
    k(x, y, 1.0, 4, 0)
    del x, y
    taichand.init("cpu")
    x, y = _arr(np.arange(4)), _arr(np.zeros(4))
    k(x, y, 3.0, 4, 1)
    k(x, y, 1.0, 4, 0)
    np.testing.assert_allclose(y.to_numpy(), 4 * np.arange(4) + 1)


def test_whole_tracker_gives_the_same_poses_with_and_without_prepared_launches(cpu, capsys):
    """kernels.ab_launch on a tiny budget: two trackers on the same RGB-D frames, one launching
    through Taichi's path, one prepared; it exits 0 only when every pose is identical."""
    from kernels import ab_launch

    assert ab_launch.main(["--frames", "2", "--particles", "8", "--generations", "3", "--tile", "16"]) == 0
    assert "identical poses: True" in capsys.readouterr().out


def test_forearm_cut_ab_tracks_both_sides_on_frames_with_an_arm(cpu, capsys, tmp_path):
    """kernels.ab_launch --compare forearm-cut: the cut per hypothesis against no cut, frame by
    frame on frames with a forearm; both sides' times and errors are reported and written."""
    import json

    from kernels import ab_launch

    out = tmp_path / "ab.json"
    assert ab_launch.main(["--compare", "forearm-cut", "--frames", "2", "--particles", "8", "--generations", "3",
                           "--tile", "16", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "forearm in view" in text and "hypothesis" in text and "off" in text
    rec = json.loads(out.read_text())
    assert set(rec["sides"]) == {"hypothesis", "off"}
    for side in rec["sides"].values():
        assert len(side["per_frame_ms"]) == 2 and side["mean_error_mm"] > 0


def test_fast_launch_block_restores_the_setting(monkeypatch):
    from taichand.launch import fast_launch, fast_launch_enabled

    monkeypatch.setenv("TAICHAND_FAST_LAUNCH", "0")
    with fast_launch(True):
        assert fast_launch_enabled()
    assert not fast_launch_enabled()
    monkeypatch.delenv("TAICHAND_FAST_LAUNCH")
    with fast_launch(False):
        assert not fast_launch_enabled()
    assert fast_launch_enabled() and "TAICHAND_FAST_LAUNCH" not in __import__("os").environ


@pytest.mark.parametrize("args, says", [
    (["render", "--tiles", "0"], "--tiles must all be >= 1"),
    (["objective", "--particles", "16", "0"], "--particles must all be >= 1"),
    (["track", "--track-particles", "0"], "--track-particles must all be >= 1"),
    (["track", "--track-rounds", "0"], "--track-rounds and --track-frames must be >= 1"),
    (["render", "--repeats", "0"], "--repeats and --frames must be >= 1"),
])
def test_bench_refuses_bad_sizes_with_one_line(args, says, capsys):
    """kernels.bench checks its sizes before it starts Taichi: exit status 2 and the option named
    (before: a traceback from deep inside the benchmark)."""
    from kernels import bench

    with pytest.raises(SystemExit) as e:
        bench.main(args + ["--arch", "cpu"])
    assert e.value.code == 2 and says in capsys.readouterr().err


def test_ab_commit_extracts_a_loadable_package_and_refuses_bad_revisions(tmp_path, capsys):
    """kernels.ab_commit's other side: HEAD's taichand/ extracted under another name imports
    beside this checkout's (its modules are its own, not this package's); an unknown revision
    or bad sizes exit with status 2 and the reason, before Taichi starts."""
    import importlib
    import subprocess
    import sys

    from kernels import ab_commit

    if subprocess.run(["git", "rev-parse", "HEAD"], cwd=ab_commit.ROOT, capture_output=True).returncode != 0:
        pytest.skip("not a git checkout")
    name = ab_commit.extract_package("HEAD", tmp_path)
    assert name.startswith("taichand_") and (tmp_path / name / "objective.py").is_file()
    sys.path.insert(0, str(tmp_path))
    try:
        other = importlib.import_module(f"{name}.objective")
        assert other.__name__ == f"{name}.objective" and other.Objective is not importlib.import_module(
            "taichand.objective").Objective
    finally:
        sys.path.remove(str(tmp_path))
        for mod in [m for m in sys.modules if m == name or m.startswith(name + ".")]:
            del sys.modules[mod]
    for argv, says in ((["no-such-revision-xyz"], "cannot read taichand/"), (["HEAD", "--rounds", "0"], "--rounds")):
        with pytest.raises(SystemExit) as e:
            ab_commit.main(argv)
        assert e.value.code == 2 and says in capsys.readouterr().err
