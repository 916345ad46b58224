"""Repeated launches of one kernel on the same arrays, without Taichi's per-call argument checks.

Taichi 1.7 checks, specializes and converts every argument in Python on every launch
(``Kernel.__call__``: the template mapper's lookup, then one ``isinstance`` chain per argument,
then a compile-cache lookup). For the generation kernel's 39 arguments that is a few hundred
microseconds, which at a tile of 32 on one view is about a sixth of a generation.
:class:`PreparedKernel` makes the first call through Taichi's own path (checks, compilation,
the offline cache), remembers the key of the compiled kernel that call used in the Kernel's own
cache, and launches the next calls that pass *the same array objects* straight through the same
``launch_kernel`` with the scalars set from the argument annotations. Anything else (other
arrays, a new Taichi runtime after ``ti.init`` / ``ti.reset``, which also empties that cache)
goes through Taichi's path again and prepares anew, so the checks still see every new
combination. It holds no Taichi object beyond weak references: an object of a finalized program
destroyed later, under the next one, would be a use after free. ``TAICHAND_FAST_LAUNCH=0`` turns
it off (every call through Taichi's path).

On the CPU backend the launch context itself is kept and launched again, with only the scalars
set anew: setting an ndarray argument is a pybind call of about 1 us, 27-39 of them per
evaluation or generation. Taichi's CPU launcher rewrites an ndarray argument in the context it
launches (its device allocation becomes a raw pointer and the argument is marked a host array),
so a context made with ndarray setters cannot be launched twice; the kept one passes each
ndarray as the raw host pointer of its memory (``Program.get_ndarray_data_ptr_as_int``), which
the launcher takes as it is on every launch. That memory stays where it is while the ndarray
lives, and the weak references above say when it may not. The context is a plain C++ object
holding buffers of its own; it is dropped with the arrays' preparation. Other backends copy host
arrays per launch (Vulkan) or were not measured (CUDA), so they set every argument per call.
"""
from __future__ import annotations

import operator
import os
import weakref
from contextlib import contextmanager

import taichi as ti
from taichi.lang import impl
from taichi.lang.util import cook_dtype
from taichi.types.utils import is_signed
from taichi.types import primitive_types

_ARRAY = operator.attrgetter("arr")  # an ndarray argument: its C++ array, read at each launch


def fast_launch_enabled() -> bool:
    """Whether :class:`PreparedKernel` skips Taichi's per-call path (default on;
    ``TAICHAND_FAST_LAUNCH=0`` off)."""
    return os.environ.get("TAICHAND_FAST_LAUNCH", "1") != "0"


@contextmanager
def fast_launch(enabled: bool):
    """Prepared launches on or off inside the block (for A/B benchmarks); the previous
    ``TAICHAND_FAST_LAUNCH`` comes back after it."""
    before = os.environ.get("TAICHAND_FAST_LAUNCH")
    os.environ["TAICHAND_FAST_LAUNCH"] = "1" if enabled else "0"
    try:
        yield
    finally:
        if before is None:
            os.environ.pop("TAICHAND_FAST_LAUNCH", None)
        else:
            os.environ["TAICHAND_FAST_LAUNCH"] = before


class PreparedKernel:
    """``kernel(*args)`` for a ``@ti.kernel`` whose arguments are ndarrays and scalars (no
    templates, no return value), fast when the arrays are the ones of the last prepared call."""

    def __init__(self, kernel):
        self.kernel = kernel
        primal = kernel._primal
        # One (setter name, converter) per argument; the setters are looked up on the launch
        # context's class once, when the first fast launch makes a context.
        self._kinds = []
        for a in primal.arguments:
            ann = a.annotation
            if isinstance(ann, ti.types.ndarray_type.NdarrayType):
                self._kinds.append(("set_arg_ndarray", _ARRAY))
            elif id(ann) in primitive_types.real_type_ids:
                self._kinds.append(("set_arg_float", float))
            elif id(ann) in primitive_types.integer_type_ids:
                self._kinds.append(("set_arg_int" if is_signed(cook_dtype(ann)) else "set_arg_uint", int))
            else:
                raise TypeError(f"{primal.func.__name__}: argument {a.name!r} of type {ann} is not an ndarray or a "
                                "scalar; PreparedKernel launches only those")
        self._plan = None  # per argument (unbound setter, its index tuple, converter)
        if primal.return_type is not None:
            raise TypeError(f"{primal.func.__name__} returns a value; PreparedKernel launches only kernels without one")
        # What the prepared call used, by weak reference or by key only: nothing here keeps a
        # Taichi program, or a kernel compiled in one, alive past ``ti.reset`` (an object of a
        # finalized program destroyed later, under another program, is a use after free).
        self._arrays = None  # (position, weak reference) of the prepared call's arrays: they stay the caller's
        self._runtime = None  # weak reference to the Taichi runtime the call ran in (a new one after each reset)
        self._key = None  # the compiled kernel's key in the Kernel's own cache (Taichi empties it on reset)
        self._ctx = None  # CPU: the launch context kept for the prepared arrays (module docstring)
        self._keep_context = False
        self._scalar_plan = None

    def __call__(self, *args) -> None:
        if len(args) != len(self._kinds):
            raise TypeError(f"expected {len(self._kinds)} arguments, got {len(args)}")
        runtime = impl.get_runtime()
        t_kernel = None
        arrays = self._arrays
        if (arrays is not None and self._runtime() is runtime and fast_launch_enabled()
                and all(args[i] is ref() for i, ref in arrays)):
            t_kernel = self.kernel._primal.compiled_kernels.get(self._key)
        if t_kernel is None:
            self.kernel(*args)  # Taichi's own path: checks, compiles (or loads), launches
            if fast_launch_enabled():
                self._prepare(runtime, args)
            return
        prog = runtime.prog
        ctx = self._ctx
        if ctx is None:
            ctx = t_kernel.make_launch_context()
            if self._plan is None:
                cls = type(ctx)
                self._plan = [(getattr(cls, name), (i,), convert) for i, (name, convert) in enumerate(self._kinds)]
                self._scalar_plan = [(setter, index, convert, i) for i, (setter, index, convert) in
                                     enumerate(self._plan) if convert is not _ARRAY]
            for (setter, index, convert), v in zip(self._plan, args):
                if convert is _ARRAY and self._keep_context:  # the raw pointer: see the module docstring
                    arr = v.arr
                    ctx.set_arg_external_array_with_shape(index, prog.get_ndarray_data_ptr_as_int(arr),
                                                          arr.element_size() * arr.nelement(), list(v.shape), 0)
                else:
                    setter(ctx, index, convert(v))
            if self._keep_context:
                self._ctx = ctx
        else:
            for setter, index, convert, i in self._scalar_plan:
                setter(ctx, index, convert(args[i]))
        prog.launch_kernel(prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel), ctx)

    def _prepare(self, runtime, args) -> None:
        self._ctx = None
        arrays = [(i, a) for i, ((_, convert), a) in enumerate(zip(self._kinds, args)) if convert is _ARRAY]
        # Arrays with gradients take another setter; external (numpy) arrays are copied per call: Taichi's path.
        if not all(isinstance(a, ti.lang._ndarray.Ndarray) and a.grad is None for _, a in arrays):
            self._arrays = None
            return
        self._key = self.kernel._primal.ensure_compiled(*args)  # the key the call above used: found, not compiled
        self._keep_context = impl.current_cfg().arch in (ti.x64, ti.arm64)
        self._runtime = weakref.ref(runtime)
        self._arrays = [(i, weakref.ref(a)) for i, a in arrays]


class PreparedLaunches:
    """One :class:`PreparedKernel` per key of a kernel factory (``factory(*key)`` -> kernel),
    made on first use: a stage object's launches, one per (cull, bins, ...) choice."""

    def __init__(self, factory):
        self.factory = factory
        self._launches: dict = {}

    def __call__(self, key: tuple, *args) -> None:
        launch = self._launches.get(key)
        if launch is None:
            launch = self._launches[key] = PreparedKernel(self.factory(*key))
        launch(*args)
