"""The test fixtures themselves: the backend a test runs on, and CI's guard against vulkan cases that
all skipped. The order of the tests in this file matters (see each)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from taichand import backend

ROOT = Path(__file__).resolve().parents[1]
SEEN = []  # the backends the tests of this module ran on, in order


@pytest.fixture(scope="module")
def built_on_cpu(cpu):
    """A module fixture depending on `cpu`, as a synthetic sequence would."""
    return backend.current()


def test_cpu_before_the_arch_cases(cpu):
    # Collected before the first `arch` test, so pytest runs it first and the module's `cpu`
    # fixture is set up (and cached) here, before the vulkan cases switch Taichi over.
    assert backend.current() == "cpu"
    SEEN.append("cpu")


def test_arch_case(arch):
    assert backend.current() == arch
    SEEN.append(arch)


def test_cpu_after_the_vulkan_cases(cpu):
    # pytest groups the `arch` cases and runs this after test_arch_case[vulkan]; the cached `cpu`
    # value alone would leave Taichi on vulkan here.
    assert backend.current() == "cpu", SEEN
    SEEN.append("cpu")
    if "vulkan" not in SEEN:
        pytest.skip("no Vulkan device: the cpu-after-vulkan order was not exercised")
    assert SEEN[:3] == ["cpu", "cpu", "vulkan"], SEEN


def test_module_fixture_user_after_the_vulkan_cases(built_on_cpu):
    assert built_on_cpu == "cpu" and backend.current() == "cpu", SEEN


def _pytest(select: str, require: bool):
    env = dict(os.environ)
    env.pop("TAICHAND_REQUIRE_VULKAN", None)
    if require:
        env["TAICHAND_REQUIRE_VULKAN"] = "1"
    return subprocess.run([sys.executable, "-m", "pytest", "-rs", "-p", "no:cacheprovider", __file__, "-k", select],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def test_ci_guard_fails_a_session_without_a_passing_vulkan_case():
    # A session of cpu tests only: green normally, red under TAICHAND_REQUIRE_VULKAN=1 (.ci/run).
    plain = _pytest("test_cpu_before_the_arch_cases", require=False)
    assert plain.returncode == 0, plain.stdout + plain.stderr
    guarded = _pytest("test_cpu_before_the_arch_cases", require=True)
    assert guarded.returncode == 1, guarded.stdout + guarded.stderr
    assert "1 passed" in guarded.stdout and "no vulkan-parametrized test passed" in guarded.stdout, guarded.stdout
    # The vulkan case selected: it passes where a Vulkan device exists, and the guard lets the run through.
    with_vulkan = _pytest("test_arch_case and vulkan", require=True)
    if "vulkan backend unavailable" in with_vulkan.stdout:
        assert with_vulkan.returncode == 1, with_vulkan.stdout  # skipped, so the guard fails the run
        pytest.skip("no Vulkan device here: the guard's passing side was not exercised")
    assert with_vulkan.returncode == 0, with_vulkan.stdout + with_vulkan.stderr
    assert "1 passed" in with_vulkan.stdout and "no vulkan-parametrized" not in with_vulkan.stdout
