import os

import numpy as np
import pytest

import taichand
from taichand.backend import BackendUnavailable


def _init_or_skip(arch):
    try:
        return taichand.init(arch)
    except BackendUnavailable as e:
        pytest.skip(f"{arch} backend unavailable here: {e}")


@pytest.fixture(scope="module", params=["cpu", "vulkan"])
def arch(request):
    """Every kernel test runs on cpu, and on vulkan where a Vulkan device exists."""
    return _init_or_skip(request.param)


@pytest.fixture(scope="module")
def cpu():
    return _init_or_skip("cpu")


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Put Taichi on the backend a test asks for before its fixtures are set up. `arch` and `cpu`
    are module-scoped (module fixtures such as a synthetic sequence depend on them), so each runs
    once per module and is cached: a cpu test that pytest orders after the module's vulkan cases
    (it does when another cpu test came first) would otherwise run on vulkan, and so would a module
    fixture it is the first to need. Re-initializing is a no-op when the backend is already right.
    A test that needs both keeps `arch`'s backend."""
    callspec = getattr(item, "callspec", None)
    if callspec is not None and "arch" in callspec.params:
        _init_or_skip(callspec.params["arch"])
    elif "cpu" in item.fixturenames:
        _init_or_skip("cpu")


@pytest.fixture(scope="module")
def ray_local():
    """A real local Ray instance (2 CPUs) for the module, or a skip with the reason."""
    ray = pytest.importorskip("ray", exc_type=ImportError,
                              reason="Ray is not installed (pip install 'taichand[ray]'): the Ray runner is untested")
    started = not ray.is_initialized()
    if started:
        try:
            ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        except Exception as e:  # no /dev/shm, ports, a sandbox ...
            pytest.skip(f"a local Ray instance could not start here: {type(e).__name__}: {e}")
    yield ray
    if started:
        ray.shutdown()


def synth_dataset(tmp_path_factory, kind: str, *options: str, frames: int = 4):
    """A tiny dataset written by apps.synth: 2 views, 96 x 72, on cpu, with extra ``options``."""
    from apps import synth as synth_app

    out = tmp_path_factory.mktemp(kind) / "synth"
    assert synth_app.main([str(out), "--views", "2", "--frames", str(frames), "--image-size", "96", "72", "--arch", "cpu",
                           *options, "--no-progress"]) == 0
    return out


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def model():
    return taichand.HandModel()


# CI guard: with TAICHAND_REQUIRE_VULKAN=1 (.ci/run sets it when Mesa's lavapipe is installed)
# the session fails unless at least one test parametrized with arch=vulkan passed. Without it a
# broken Vulkan setup turns every vulkan case into a skip and the run stays green on the CPU alone.
_VULKAN_PASSED = pytest.StashKey[int]()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    callspec = getattr(item, "callspec", None)
    if report.when == "call" and report.passed and callspec is not None and callspec.params.get("arch") == "vulkan":
        item.config.stash[_VULKAN_PASSED] = item.config.stash.get(_VULKAN_PASSED, 0) + 1


def _vulkan_required_but_none_passed(config) -> bool:
    return (os.environ.get("TAICHAND_REQUIRE_VULKAN") == "1" and not config.option.collectonly
            and config.stash.get(_VULKAN_PASSED, 0) == 0)


def pytest_sessionfinish(session, exitstatus):
    if _vulkan_required_but_none_passed(session.config) and session.exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if _vulkan_required_but_none_passed(config):
        terminalreporter.write_sep("=", "TAICHAND_REQUIRE_VULKAN=1 but no vulkan-parametrized test passed", red=True)
        terminalreporter.write_line("every vulkan case was skipped, failed or deselected: is the Vulkan driver "
                                    "(mesa-vulkan-drivers, libvulkan1) working?")


def sample_poses(rng, n, centre=None, sigma_scale=1.0):
    """Poses around a mildly articulated hand at the origin, within bounds."""
    from taichand import pose as P

    base = P.rest_pose() if centre is None else np.asarray(centre, dtype=np.float64)
    if centre is None:
        base[7:] = np.array([0.3, 0.2, 0.5, 0.3] + [0.4, 0.05, 0.5, 0.3] * 4)
    x = base + rng.normal(0, 1, (n, 27)) * P.DEFAULT_SIGMA * sigma_scale
    x = P.clip_to_bounds(x)
    x[:, 3:7] /= np.linalg.norm(x[:, 3:7], axis=1, keepdims=True)
    return x


def tile_cameras(model, pose, rig, tile):
    from taichand.camera import square_box

    pts = model.surface_points(pose)
    return [c.zoom(square_box(c.project(pts), margin=0.1), tile) for c in rig]
