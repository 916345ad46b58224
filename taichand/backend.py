"""Backend selection: the only place that calls ``ti.init``.

Library code never initializes Taichi at import; apps and tests call :func:`init` once.
"""
from __future__ import annotations

import gc
import glob
import os
import sys

import taichi as ti

VALID_ARCHS = ("auto", "cpu", "vulkan", "cuda", "metal")
_AUTO_ORDER = ("cuda", "vulkan", "cpu")

_current: str | None = None
#: Called whenever Taichi is (re)initialized or reset: caches of objects that live in one Taichi
#: program (compiled graphs) register their ``clear`` here.
_RESET_HOOKS: list = []


def on_reset(callback) -> None:
    """Call ``callback()`` before every later ``ti.init`` / ``ti.reset`` made through this module."""
    if callback not in _RESET_HOOKS:
        _RESET_HOOKS.append(callback)


def _run_reset_hooks() -> None:
    for callback in _RESET_HOOKS:
        callback()
    _retire_ndarrays()


def _retire_ndarrays() -> int:
    """Before Taichi's program is replaced: free what is already garbage, and mark every
    ndarray still alive as belonging to the finalized program. Returns how many were marked.

    Taichi 1.7's ``ScalarNdarray.__del__`` asks *the current* program to delete its C++ array,
    which that program does if an array of its own sits at the same address. An ndarray of the
    old program collected after ``ti.init`` / ``ti.reset`` (a test module's fixture, a cache, a
    reference cycle) can therefore free a live array of the new one whose allocation reused the
    address: a use after free that surfaced as rare segmentation faults and "argument not found"
    from a later, unrelated launch after a backend switch (two of five full test runs with graphs
    on, and once without). The old program frees its own arrays when it is finalized; a marked
    array's ``__del__`` then does nothing."""
    gc.collect()  # cycles that are already garbage die now, while their program can free them
    try:
        from taichi.lang._ndarray import ScalarNdarray
    except ImportError:  # pragma: no cover - other Taichi layouts
        return 0
    original = ScalarNdarray.__dict__.get("__del__")
    if original is not None and not getattr(original, "_taichand_retire", False):
        def __del__(self):
            if not self.__dict__.get("_taichand_retired", False):
                original(self)

        __del__._taichand_retire = True
        ScalarNdarray.__del__ = __del__
    marked = 0
    for obj in gc.get_objects():
        if isinstance(obj, ScalarNdarray):
            obj.__dict__["_taichand_retired"] = True
            marked += 1
    return marked


def _ti_arch(name: str):
    return {"cpu": ti.cpu, "vulkan": ti.vulkan, "cuda": ti.cuda, "metal": ti.metal}[name]


def _arch_name(arch) -> str:
    if arch in (ti.x64, ti.arm64):
        return "cpu"
    return {ti.vulkan: "vulkan", ti.cuda: "cuda", ti.metal: "metal"}.get(arch, str(arch))


class BackendUnavailable(RuntimeError):
    """The requested Taichi backend does not exist on this machine."""


def _gpu_device_node_present() -> bool:
    """Whether a GPU device node exists (Linux). Without one only a software Vulkan driver (Mesa
    lavapipe) can answer, which is slower than Taichi's own CPU backend, so "auto" skips it."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(glob.glob("/dev/dri/renderD*") or glob.glob("/dev/nvidia[0-9]*"))


def current() -> str | None:
    """The arch in use ("cpu", "vulkan", ...), or None before :func:`init`."""
    return _current


def reset() -> None:
    """Shut Taichi down (``ti.reset``: compiled kernels reach the offline cache) and forget the
    arch, so the next :func:`init` starts afresh. For worker processes that end."""
    global _current
    _run_reset_hooks()
    ti.reset()
    _current = None


def _memoize_source_positions() -> bool:
    """Make Taichi's tracer format each source position once per process.

    While it traces a kernel, Taichi 1.7 formats the source excerpt of every AST node it visits
    (file, line, the code and a caret line through ``textwrap``) for its error messages, eagerly.
    Our kernels inline the same ``ti.func`` bodies many times (and ``ti.static`` loops unroll
    them), so a warm-cache start visited 50,478 nodes at 6,610 distinct positions and spent about
    60 % of its tracing time in ``textwrap`` (measured with cProfile, docs/design.md section 1).
    The memo returns the very string Taichi would have built (the key is everything the string
    depends on), so error messages and the offline cache's keys are unchanged. Returns whether it
    is installed (False on a Taichi without this method: nothing is patched)."""
    try:
        from taichi.lang.ast import ast_transformer_utils as tu
    except ImportError:  # pragma: no cover - other Taichi layouts
        return False
    ctx = getattr(tu, "ASTTransformerContext", None)
    original = getattr(ctx, "get_pos_info", None)
    if original is None:  # pragma: no cover
        return False
    if getattr(original, "_taichand_memo", False):
        return True
    memo: dict = {}

    def get_pos_info(self, node):
        body = getattr(node, "body", None)
        key = (self.file, self.lineno_offset, self.indent, self.func.func.__name__, type(node).__name__,
               node.lineno, node.end_lineno, node.col_offset, node.end_col_offset,
               body[0].lineno if isinstance(body, list) and body else None)
        info = memo.get(key)
        if info is None:
            info = memo[key] = original(self, node)
        return info

    get_pos_info._taichand_memo = True
    get_pos_info._taichand_original = original
    ctx.get_pos_info = get_pos_info
    return True


def _try_init(name: str, **kwargs) -> bool:
    global _current
    _memoize_source_positions()
    # IEEE arithmetic without fast-math contraction: the same expression compiled into two kernels
    # gives the same bits, which is what makes culled and unculled renders bit-identical and runs
    # reproducible; measured cost on the CPU backend about 4 % of render time.
    kwargs.setdefault("fast_math", False)
    kwargs.setdefault("log_level", ti.ERROR)
    _run_reset_hooks()
    ti.init(arch=_ti_arch(name), **kwargs)
    got = _arch_name(ti.lang.impl.current_cfg().arch)
    if got != name:
        # Taichi falls back to the CPU silently; we do not.
        ti.reset()
        _current = None
        return False
    _current = name
    return True


def init(arch: str | None = None, **kwargs) -> str:
    """Initialize Taichi on ``arch`` and return the arch actually in use.

    ``arch`` is one of "auto", "cpu", "vulkan", "cuda", "metal"; None means the environment
    variable ``TAICHAND_ARCH`` or else "auto". "auto" prefers CUDA, then Vulkan, then CPU (on Linux it
    skips Vulkan when no GPU device node exists: that Vulkan is software, slower than the CPU).
    Calling it again with the arch in use is a no-op (fields stay valid); another arch resets
    Taichi, which invalidates every field made before.

    Raises ValueError for an unknown name and BackendUnavailable when a named backend is missing.
    """
    if arch is None:
        arch = os.environ.get("TAICHAND_ARCH", "auto")
    if not isinstance(arch, str) or arch.lower() not in VALID_ARCHS:
        raise ValueError(f"unknown arch {arch!r}; valid names are {', '.join(VALID_ARCHS)}")
    arch = arch.lower()
    if arch == "auto":
        if _current is not None and not kwargs:
            return _current
        for name in _AUTO_ORDER:
            if name == "vulkan" and not _gpu_device_node_present():
                continue
            if available(name) and _try_init(name, **kwargs):
                return name
        raise BackendUnavailable("no Taichi backend could be initialized (tried cuda, vulkan, cpu)")
    if _current == arch and not kwargs:
        return arch
    if not available(arch) or not _try_init(arch, **kwargs):
        raise BackendUnavailable(
            f"the Taichi {arch!r} backend is not available on this machine"
            + (" (no Vulkan driver found; on Debian install mesa-vulkan-drivers libvulkan1)"
               if arch == "vulkan" else "")
        )
    return arch


def available(arch: str) -> bool:
    """Whether this Taichi build was compiled with ``arch`` (a cheap check; a device may still be
    missing, which :func:`init` detects)."""
    core = ti._lib.core
    checks = {
        "cpu": lambda: True,
        "vulkan": lambda: core.with_vulkan(),
        "cuda": lambda: core.with_cuda(),
        "metal": lambda: core.with_metal(),
    }
    if arch not in checks:
        raise ValueError(f"unknown arch {arch!r}; valid names are {', '.join(VALID_ARCHS)}")
    try:
        return bool(checks[arch]())
    except Exception:  # pragma: no cover - depends on the Taichi build
        return False


def runs_on_cpu() -> bool:
    """Whether Taichi's current program runs on the CPU backend, read from Taichi's own
    configuration (so it holds also when a program called ``ti.init`` itself rather than
    :func:`init`). Taichi must be initialized."""
    return ti.lang.impl.current_cfg().arch in (ti.x64, ti.arm64)


def light_loops_serial() -> bool:
    """Whether the light bookkeeping loops (per particle or per particle and dimension: FK, the
    swarm update, scores, resets) run serially on the launching thread: on the CPU backend, yes.
    A parallel task costs about 90 us to launch on the 2-core reference box (measured: a
    16-element parallel loop 108 us, the same loop serialized 17.5 us), more than those loops take
    at the batch sizes the tracker uses; GPUs run them in parallel. Evaluated when a kernel is
    compiled (``ti.static``), so it depends on the backend only, never on a size: one compiled
    kernel serves every batch. Taichi must be initialized."""
    return runs_on_cpu()


def sync() -> None:
    ti.sync()
