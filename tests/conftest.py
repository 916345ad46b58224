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


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def model():
    return taichand.HandModel()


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
