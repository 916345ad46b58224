"""Batch tracking: many sequences, one task each, in this process or on Ray workers.

Two layers (docs/batch.md has the whole story and the measured overheads):

* A generic runner. A :class:`Task` is a function named ``"module:function"`` (resolved in the
  worker) applied to one picklable ``spec``; :class:`Runner` runs tasks in this process
  (``workers=1``, the default, and whenever Ray is not installed: no Ray import at all) or on Ray
  workers (``workers=N`` starts a local Ray instance, ``address="auto" | "HOST:PORT"`` joins a
  cluster). A Ray worker is one actor; it initializes the Taichi backend a task names once
  (:func:`ensure_backend`) and keeps it, and with it Taichi's in-process kernel cache, for every
  task it runs. A task that raises, or whose worker dies, comes back as a failed
  :class:`TaskResult` with a one-line error; the others go on. ``Runner.run`` yields results as
  they finish and draws one progress bar over the tasks (done / running / failed, frames per
  second overall from :func:`report_progress`).
* Sequence tracking on top of it. :func:`track_sequence` tracks one dataset folder exactly as
  ``apps.track`` does and writes ``<out>/<name>/poses.jsonl``, ``recording.rrd`` and
  ``summary.json``, each under a temporary name first and moved into place with ``os.replace``,
  ``summary.json`` last: its presence means the task completed. :func:`track_batch` plans the
  tasks (:func:`find_datasets` for folders and manifests, :func:`plan`), skips the sequences
  whose summary.json records the same settings, runs the rest and writes ``<out>/summary.csv``
  and ``summary.md`` over all of them.

Nothing here initializes Taichi at import; tasks do, through :func:`ensure_backend`.
"""
from __future__ import annotations

import collections
import contextlib
import csv
import dataclasses
import importlib
import io
import json
import math
import os
import socket
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

from .pose import FINGERS, is_whole

SUMMARY, POSES, RECORDING, ERROR = "summary.json", "poses.jsonl", "recording.rrd", "error.txt"
HAND = "hand.json"  # the calibrated hand (SequenceSettings.calibrate)
PARTIAL = ".partial"  # suffix of an output being written; os.replace drops it when complete
LOG_MODES = ("full", "scalars", "none")
#: Statuses an estimate can have (taichand.tracker), in the order the summaries list them.
STATUSES = ("tracking", "initialized", "reinitialized", "lost")
#: The columns of summary.csv.
CSV_COLUMNS = ("name", "result", "frames", "fps", "mean_error_mm", "mean_E", *STATUSES, "wall_s", "worker", "dataset", "error")


# --------------------------------------------------------------------------------------------
# The generic runner
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(spec)`` in some worker process.

    fn: ``"package.module:function"`` (imported in the worker; what apps.experiments and this
    module use) or a picklable callable. spec: its one argument, picklable (a dataclass, a dict).
    arch: the Taichi backend to have initialized before ``fn`` runs (once per worker process;
    None = the task does not use Taichi). num_gpus: GPUs the task's worker asks Ray for (None:
    the Runner's ``gpus_per_worker``, which defaults to 1 for ``arch="cuda"``).
    The value ``fn`` returns travels back to the caller, so keep it small (a dict of numbers)."""

    name: str
    fn: str | Callable
    spec: Any = None
    arch: str | None = None
    num_gpus: float | None = None


@dataclass
class TaskResult:
    """What came back from one task. ok: fn returned (value is its return value); otherwise
    error is one line (``ExceptionType: message``, or ``worker died: ...``) and traceback the
    whole story where there is one. worker: pid, host, tasks it had run before. timings (s, wall
    clock): queue_s (submitted -> started in the worker), init_s (Taichi init for this task:
    0 after the worker's first), run_s (fn), total_s (submitted -> result back)."""

    name: str
    ok: bool
    value: Any = None
    error: str | None = None
    traceback: str | None = None
    worker: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


_PROCESS_STARTED = time.time()
_tasks_run = 0  # tasks this process has run (a worker's count)
_progress_sink: Callable[[int], None] | None = None
_context: dict = {}


def worker_info() -> dict:
    return {"pid": os.getpid(), "host": socket.gethostname(), "tasks_before": _tasks_run,
            "process_started_at": _PROCESS_STARTED}


def ensure_backend(arch: str | None) -> float:
    """Initialize Taichi on ``arch`` in this process unless it already is; seconds it took (0 when
    nothing was done). ``arch`` None: nothing (the task does not use Taichi). Like
    :func:`taichand.init` (the same names; "auto" keeps whatever backend is up)."""
    if arch is None:
        return 0.0
    from . import backend

    cur = backend.current()
    if cur is not None and (arch == cur or arch == "auto"):
        return 0.0
    t0 = time.perf_counter()
    backend.init(arch)
    return time.perf_counter() - t0


def report_progress(frames: int = 1) -> None:
    """Called from inside a task: ``frames`` more frames done. Feeds the progress bar's overall
    frames per second (throttled to a few messages a second on Ray); a no-op outside a task."""
    sink = _progress_sink
    if sink is not None:
        sink(int(frames))


def task_context() -> dict:
    """Inside a task: what the runner knows of it (name, worker, queue_s, init_s, started_at)."""
    return dict(_context)


def resolve(fn: str | Callable) -> Callable:
    if callable(fn):
        return fn
    mod, sep, name = str(fn).partition(":")
    if not sep or not mod or not name:
        raise ValueError(f"task function {fn!r}: expected 'package.module:function'")
    obj = importlib.import_module(mod)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    text = f"{type(e).__name__}: {msg[0]}" if msg and msg[0] else type(e).__name__
    return text if len(text) <= 300 else text[:297] + "..."


def execute(task: Task, submitted_at: float | None = None, progress: Callable[[int], None] | None = None) -> TaskResult:
    """Run one task here (what a worker does): the backend once, then ``fn(spec)``; exceptions
    become a failed result. KeyboardInterrupt is not caught."""
    global _tasks_run, _progress_sink, _context
    started = time.time()
    info = worker_info()
    res = TaskResult(task.name, False, worker=info)
    queue_s = max(0.0, started - submitted_at) if submitted_at is not None else 0.0
    res.timings = {"submitted_at": submitted_at, "started_at": started, "queue_s": queue_s, "init_s": 0.0}
    _progress_sink, _context = progress, {"name": task.name, "worker": info, "queue_s": queue_s, "started_at": started}
    try:
        res.timings["init_s"] = _context["init_s"] = ensure_backend(task.arch)
        t0 = time.perf_counter()
        res.value = resolve(task.fn)(task.spec)
        res.timings["run_s"] = time.perf_counter() - t0
        res.ok = True
    except (Exception, SystemExit) as e:  # SystemExit: a helper that exits (apps' fail()) fails its task only
        res.error, res.traceback = one_line(e), traceback.format_exc()
    finally:
        _tasks_run += 1
        _progress_sink, _context = None, {}
    res.timings["finished_at"] = time.time()
    return res


class _Throttle:
    """Sums report_progress calls and forwards them at most every ``period`` seconds."""

    def __init__(self, send: Callable[[int], None], period: float = 0.5):
        self.send, self.period, self.pending, self.last = send, period, 0, 0.0

    def __call__(self, n: int) -> None:
        self.pending += n
        now = time.monotonic()
        if now - self.last >= self.period:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        if self.pending:
            self.send(self.pending)
            self.pending = 0
        self.last = time.monotonic() if now is None else now


def finish_backend() -> bool:
    """End Taichi in this process if it is up (``ti.reset()``). Taichi writes the kernels it
    compiled to its offline cache only then (or at a normal exit): a worker process that is
    killed without it leaves the next run to compile them all again. True if it was up."""
    from . import backend

    if backend.current() is None:
        return False
    backend.reset()
    return True


class _Worker:
    """A Ray actor: one per worker process, so the backend and the compiled kernels persist."""

    def __init__(self, progress=None):
        self.progress = progress

    def ready(self) -> dict:
        return worker_info()

    def finish(self) -> bool:
        return finish_backend()

    def run(self, task: Task, submitted_at: float) -> TaskResult:
        throttle = None
        if self.progress is not None:
            progress = self.progress
            throttle = _Throttle(lambda n: progress.add.remote(n))
        try:
            return execute(task, submitted_at, throttle)
        finally:
            if throttle is not None:
                throttle.flush()


class _ProgressCounter:
    """A Ray actor the workers send frame counts to (no CPU reserved)."""

    def __init__(self):
        self.frames = 0

    def add(self, n: int) -> None:
        self.frames += n

    def total(self) -> int:
        return self.frames


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


class _Bar:
    """The one progress bar over tasks: done / running / failed, frames per second overall."""

    def __init__(self, total: int, enabled: bool, desc: str, skipped: int = 0):
        from tqdm import tqdm

        self.t0 = time.perf_counter()
        self.bar = tqdm(total=total + skipped, initial=skipped, unit="task", desc=desc, disable=not enabled,
                        dynamic_ncols=True)
        self.done = self.failed = self.running = self.frames = 0
        self.skipped = skipped
        self.last = 0.0

    def refresh(self, force: bool = False, draw: bool = True) -> None:
        now = time.perf_counter()
        if not force and now - self.last < 0.5:
            return
        self.last = now
        post = {"done": self.done, "running": self.running, "failed": self.failed}
        if self.skipped:
            post["skipped"] = self.skipped
        post["fps"] = f"{self.frames / max(now - self.t0, 1e-9):.2f}"
        self.bar.set_postfix(post, refresh=draw)

    def add_frames(self, n: int) -> None:
        self.frames += n
        self.refresh()

    def finished(self, res: TaskResult) -> None:
        if res.ok:
            self.done += 1
        else:
            self.failed += 1
            self.bar.write(f"failed: {res.name}: {res.error}", file=sys.stderr)
        self.refresh(force=True, draw=False)
        self.bar.update(1)

    def close(self) -> None:
        self.refresh(force=True)
        self.bar.close()


class Runner:
    """Runs :class:`Task` s in this process or on Ray workers.

    workers: 1 = in this process (no Ray import); N > 1 = N Ray worker processes, on a local Ray
    instance started here (``ray.init(num_cpus=N * cpus_per_worker)``) unless Ray is already
    initialized in this process or ``address`` names a cluster ("auto" or "HOST:PORT"); with an
    address and workers None, as many workers as the cluster's CPUs (GPUs for cuda tasks) allow.
    use_ray: True runs on Ray even with one worker (the tracking then runs in a worker process:
    a crash there fails its task, not the caller); None = Ray when workers > 1 or address is set.
    Without Ray installed, Ray falls back to this process with a warning; an address is an
    error. cpus_per_worker / gpus_per_worker: Ray resources each worker reserves (gpus default: 1
    when the first task's arch is "cuda", else 0; fractions share a GPU). threads_per_worker:
    Taichi CPU threads per worker (``TI_CPU_MAX_NUM_THREADS``; the kernel cache is keyed on it,
    so a new value compiles once). Use as a context manager, or call close().

    >>> with Runner(workers=2) as r:                                          # doctest: +SKIP
    ...     for res in r.run([Task("a", "math:sqrt", 4.0), Task("b", "math:sqrt", -1.0)]):
    ...         print(res.name, res.ok, res.value, res.error)
    """

    def __init__(self, workers: int | None = 1, address: str | None = None, cpus_per_worker: float = 1,
                 gpus_per_worker: float | None = None, threads_per_worker: int | None = None, progress: bool = True,
                 desc: str = "tasks", use_ray: bool | None = None):
        if workers is not None and workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        if cpus_per_worker <= 0 or (gpus_per_worker is not None and gpus_per_worker < 0):
            raise ValueError("cpus_per_worker must be > 0 and gpus_per_worker >= 0")
        if threads_per_worker is not None and threads_per_worker < 1:
            raise ValueError(f"threads_per_worker must be >= 1, got {threads_per_worker}")
        self.address, self.cpus, self.gpus, self.threads = address, cpus_per_worker, gpus_per_worker, threads_per_worker
        self.progress, self.desc = progress, desc
        self.warning = None
        self.use_ray = (address is not None or (workers or 1) > 1) if use_ray is None else bool(use_ray)
        if self.use_ray and not ray_available():
            if address is not None:
                raise RuntimeError("joining a Ray cluster needs Ray: pip install 'taichand[ray]'")
            self.warning = "Ray is not installed: running every task in this process " \
                           "(pip install 'taichand[ray]' for parallel workers)"
            print(f"warning: {self.warning}", file=sys.stderr)
            self.use_ray = False
        self.workers = (workers or 1) if not self.use_ray else workers
        self._ray = None
        self._started_ray = False
        self._actors: list = []
        self._actor_class = None
        self._counter = None
        self.stats = {"ray_init_s": 0.0, "workers_started": 0}

    # -- Ray plumbing --------------------------------------------------------------------------
    def _connect(self):
        if self._ray is not None:
            return self._ray
        import logging

        import ray

        t0 = time.perf_counter()
        if not ray.is_initialized():
            kw = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
            if self.address is not None:
                ray.init(address=self.address, **kw)
            else:
                ray.init(num_cpus=int(math.ceil(self.workers * self.cpus)), **kw)
            self._started_ray = True
        self.stats["ray_init_s"] = time.perf_counter() - t0
        self._ray = ray
        return ray

    def _gpus_for(self, tasks: Sequence[Task]) -> float:
        if self.gpus is not None:
            return self.gpus
        first = next(iter(tasks), None)
        if first is not None and first.num_gpus is not None:
            return first.num_gpus
        return 1.0 if first is not None and first.arch == "cuda" else 0.0

    def _new_actor(self, gpus: float):
        ray = self._ray
        opts = dict(num_cpus=self.cpus, num_gpus=gpus, max_restarts=0, max_task_retries=0)
        if self.threads is not None:
            opts["runtime_env"] = {"env_vars": {"TI_CPU_MAX_NUM_THREADS": str(self.threads)}}
        self.stats["workers_started"] += 1
        if self._actor_class is None:
            self._actor_class = ray.remote(_Worker)
        return self._actor_class.options(**opts).remote(self._counter)

    def _start_workers(self, tasks: Sequence[Task]) -> float:
        ray = self._connect()
        gpus = self._gpus_for(tasks)
        res = ray.cluster_resources()
        if gpus > 0 and res.get("GPU", 0) < gpus:
            raise RuntimeError(f"the tasks need {gpus:g} GPU per worker but the Ray cluster has {res.get('GPU', 0):g} "
                               "GPUs (arch cuda asks for one; --gpus-per-worker 0 to run without)")
        if res.get("CPU", 0) < self.cpus:
            raise RuntimeError(f"a worker needs {self.cpus:g} CPUs but the Ray cluster has {res.get('CPU', 0):g}")
        n = int(res.get("CPU", 0) // self.cpus + 1e-9)  # as many workers as the cluster holds at once
        if gpus > 0:
            n = min(n, int(res.get("GPU", 0) // gpus + 1e-9))
        if self.workers is None:  # joined a cluster without a count: all of it
            self.workers = max(1, n)
        elif self.workers > n:  # more would wait for resources that never come free
            print(f"warning: the Ray cluster holds {n} workers of {self.cpus:g} CPU / {gpus:g} GPU, not {self.workers}: "
                  f"running {n}", file=sys.stderr)
            self.workers = max(1, n)
        if self._counter is None:
            self._counter = ray.remote(_ProgressCounter).options(num_cpus=0).remote()
        want = min(self.workers, max(1, len(tasks)))
        while len(self._actors) < want:
            self._actors.append(self._new_actor(gpus))
        return gpus

    def close(self) -> None:
        """Ends the Ray workers this runner started (and Ray, if it started it)."""
        if self._ray is None:
            return
        t0 = time.perf_counter()
        ray = self._ray
        try:  # let each worker write its compiled kernels to Taichi's offline cache before it goes
            ray.wait([a.finish.remote() for a in self._actors], num_returns=len(self._actors), timeout=60)
        except Exception:
            pass
        for a in self._actors + ([self._counter] if self._counter is not None else []):
            try:
                ray.kill(a)
            except Exception:
                pass
        self._actors, self._counter = [], None
        if self._started_ray:
            self._actor_class = None
            ray.shutdown()
        self._ray = None
        self.stats["close_s"] = self.stats.get("close_s", 0.0) + time.perf_counter() - t0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- running -------------------------------------------------------------------------------
    def run(self, tasks: Iterable[Task], skipped: int = 0) -> Iterator[TaskResult]:
        """Yields one TaskResult per task, in the order they finish. ``skipped``: tasks the
        caller skipped (counted on the progress bar only)."""
        tasks = list(tasks)
        names = [t.name for t in tasks]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ValueError(f"task names must be unique: {', '.join(dup)}")
        where = "in process" if not self.use_ray else f"{self.workers or 'cluster'} Ray workers"
        bar = _Bar(len(tasks), self.progress, f"{self.desc} [{where}]", skipped)
        try:
            if not self.use_ray:
                for t in tasks:
                    bar.running = 1
                    bar.refresh(force=True)
                    res = execute(t, time.time(), bar.add_frames)
                    res.timings["total_s"] = time.time() - res.timings["submitted_at"]
                    bar.running = 0
                    bar.finished(res)
                    yield res
            else:
                yield from self._run_ray(tasks, bar)
        finally:
            bar.close()

    def _run_ray(self, tasks: list[Task], bar: _Bar) -> Iterator[TaskResult]:
        if not tasks:
            return
        ray = self._ray or self._connect()
        gpus = self._start_workers(tasks)
        pending = collections.deque(tasks)
        idle = list(self._actors)
        inflight: dict = {}  # ObjectRef -> (task, actor, submitted_at)
        # Frame counts for the bar, polled without blocking (the counter's process may still be
        # starting); its first answer is the base, since the counter outlives one run().
        poll, seen_frames = self._counter.total.remote(), None
        while pending or inflight:
            while pending and idle:
                actor, task = idle.pop(), pending.popleft()
                now = time.time()
                inflight[actor.run.remote(task, now)] = (task, actor, now)
            bar.running = len(inflight)
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.5)
            if ray.wait([poll], timeout=0)[0]:
                try:
                    frames = ray.get(poll)
                    if seen_frames is not None and frames > seen_frames:
                        bar.add_frames(frames - seen_frames)
                    seen_frames = frames if seen_frames is None else max(frames, seen_frames)
                except ray.exceptions.RayError:
                    pass
                poll = self._counter.total.remote()
            for ref in ready:
                task, actor, submitted = inflight.pop(ref)
                try:
                    res = ray.get(ref)
                    idle.append(actor)
                except ray.exceptions.RayActorError as e:  # the worker process died (killed, crashed, OOM)
                    res = TaskResult(task.name, False, error=f"worker died: {_first_line(e)}", traceback=str(e),
                                     timings={"submitted_at": submitted})
                    try:
                        ray.kill(actor)
                    except Exception:
                        pass
                    self._actors = [a for a in self._actors if a is not actor]
                    replacement = self._new_actor(gpus)
                    self._actors.append(replacement)
                    idle.append(replacement)
                except ray.exceptions.RayError as e:  # e.g. the task could not be sent or unpickled
                    res = TaskResult(task.name, False, error=f"ray: {_first_line(e)}", traceback=str(e),
                                     timings={"submitted_at": submitted})
                    idle.append(actor)
                res.timings["total_s"] = time.time() - submitted
                bar.running = len(inflight)
                bar.finished(res)
                yield res


def _first_line(e: BaseException) -> str:
    for line in str(e).splitlines():
        line = line.strip()
        if line:
            return line if len(line) <= 240 else line[:237] + "..."
    return type(e).__name__


def run_tasks(tasks: Iterable[Task], workers: int | None = 1, address: str | None = None, **kwargs) -> list[TaskResult]:
    """All results of ``tasks`` (in the tasks' order) on a Runner made for them and closed after."""
    tasks = list(tasks)
    with Runner(workers=workers, address=address, **kwargs) as r:
        got = {res.name: res for res in r.run(tasks)}
    return [got[t.name] for t in tasks]


# --------------------------------------------------------------------------------------------
# Sequences: settings, inputs, one task per dataset
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SequenceSettings:
    """How each sequence is tracked: ``apps.track``'s options.

    init: None = the dataset's init_pose.json (automatic when it has none), "auto", "truth" (the
    ground truth's first pose) or a JSON file {"pose": [27]}. frames: at most that many
    multiframes (None = all). depth_view_edges: Eq. 4's weight in depth views (None = the
    objective's default). log: the recording: "full" (images every log_every frames, tiles,
    hand, metrics: what apps.track logs), "scalars" (E, error, fps, timings, status only) or
    "none" (no recording.rrd). hand: a hand.json to track with (None = the average hand; see
    :mod:`taichand.shape`). segment: what depth views find the hand in, "auto", "skin" or
    "depth" (:class:`taichand.cues.DepthSettings`). side: the hand tracked, "right" or "left"
    (:class:`taichand.hand.HandModel`). depth_erode: DepthSettings.depth_erode_px (pixels the
    depth-only mask is eroded by; 0 = none). depth_offset: None, or (dx, dy) whole pixels every
    depth map lies right / down of its colour image, moved back before tracking (what
    ``apps.track`` reports for a misregistered camera). depth_scale: every depth map times this
    before tracking, for depth in another unit than mm (0.1 for tenths of a millimetre).
    calibrate: fit the hand's shape to that many multiframes first (every third of the first 3N,
    :class:`taichand.calibrate.Calibrator`), write it to ``hand.json`` beside the poses and track
    with it; 0 = never; None = ``apps.track``'s default
    (:func:`taichand.calibrate.default_calibration_frames`: a sequence of one or two cameras, all
    with depth, no ``hand`` given and at least 30 multiframes; others are tracked with the
    starting hand). smooth / smooth_lag: the written poses' smoothing over time
    (:class:`taichand.smoothing.SmoothingSettings`' sigma_frames and lag_frames; smooth 0 = off)."""

    particles: int = 64  # apps.track's budget for a recorded source (BMVC 2011's; docs/results.md, "Search budget")
    generations: int = 25
    tile: int | None = None
    seed: int = 0
    init: str | None = None
    frames: int | None = None
    depth_view_edges: float | None = None
    log: str = "full"
    log_every: int = 1
    hand: str | None = None
    segment: str = "auto"
    side: str = "right"
    depth_erode: int = 0
    depth_offset: tuple | None = None
    depth_scale: float = 1.0
    calibrate: int | None = None
    smooth: float = 1.0  # SmoothingSettings' defaults (tests/test_batch.py checks)
    smooth_lag: int = 3

    def __post_init__(self):
        for name in ("particles", "generations", "tile", "log_every"):
            v = getattr(self, name)
            if v is None and name == "tile":  # the tracker's default (TrackerSettings.tile)
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        from .tracker import MAX_TILE

        if self.tile is not None and self.tile > MAX_TILE:
            raise ValueError(f"tile must be at most {MAX_TILE}, got {self.tile!r}")
        if self.frames is not None and (isinstance(self.frames, bool) or not isinstance(self.frames, int) or self.frames < 1):
            raise ValueError(f"frames must be an integer >= 1, got {self.frames!r}")
        if self.log not in LOG_MODES:
            raise ValueError(f"log must be one of {', '.join(LOG_MODES)}, got {self.log!r}")
        if self.depth_view_edges is not None and not (isinstance(self.depth_view_edges, (int, float))
                                                      and math.isfinite(self.depth_view_edges) and self.depth_view_edges >= 0):
            raise ValueError(f"depth_view_edges must be a number >= 0, got {self.depth_view_edges!r}")
        if self.init is not None and not isinstance(self.init, str):
            raise ValueError(f"init must be 'auto', 'truth' or a file name, got {self.init!r}")
        if self.hand is not None and not isinstance(self.hand, str):
            raise ValueError(f"hand must be a hand.json file name, got {self.hand!r}")
        from .cues import SEGMENTS

        if self.segment not in SEGMENTS:
            raise ValueError(f"segment must be one of {', '.join(SEGMENTS)}, got {self.segment!r}")
        from .hand import SIDES

        if self.side not in SIDES:
            raise ValueError(f"side must be one of {', '.join(SIDES)}, got {self.side!r}")
        if not is_whole(self.depth_erode):
            raise ValueError(f"depth_erode must be an integer >= 0, got {self.depth_erode!r}")
        if self.depth_offset is not None:
            off = self.depth_offset
            if isinstance(off, (str, bytes)) or len(off) != 2 or not all(is_whole(d, None) for d in off):
                raise ValueError(f"depth_offset must be two integers (dx, dy), got {off!r}")
            object.__setattr__(self, "depth_offset", (int(off[0]), int(off[1])))
        if isinstance(self.depth_scale, bool) or not (isinstance(self.depth_scale, (int, float))
                                                      and math.isfinite(self.depth_scale) and self.depth_scale > 0):
            raise ValueError(f"depth_scale must be a number > 0, got {self.depth_scale!r}")
        object.__setattr__(self, "depth_scale", float(self.depth_scale))
        if self.calibrate is not None and (not is_whole(self.calibrate) or self.calibrate == 1):
            raise ValueError(f"calibrate must be an integer >= 2 (or 0: never), got {self.calibrate!r}")
        self.smoothing_settings()  # raises on a bad smooth / smooth_lag
        object.__setattr__(self, "smooth", float(self.smooth))

    def smoothing_settings(self):
        """The written poses' :class:`~taichand.smoothing.SmoothingSettings`."""
        from .smoothing import SmoothingSettings

        try:
            return SmoothingSettings(sigma_frames=self.smooth, lag_frames=self.smooth_lag)
        except ValueError as e:
            raise ValueError(str(e).replace("smoothing sigma_frames", "smooth").replace("smoothing lag_frames",
                                                                                        "smooth_lag")) from None

    def tracker_settings(self):
        """These settings as the tracker's TrackerSettings (``tile`` None: the tracker's default)."""
        from .tracker import TrackerSettings

        tile = self.tile if self.tile is not None else TrackerSettings.tile
        s = TrackerSettings(particles=self.particles, generations=self.generations, tile=tile, seed=self.seed)
        if self.depth_view_edges is not None:
            s = dataclasses.replace(s, objective=dataclasses.replace(s.objective, depth_view_edges=float(self.depth_view_edges)))
        if self.segment != s.depth.segment or self.depth_erode != s.depth.depth_erode_px:
            s = dataclasses.replace(s, depth=dataclasses.replace(s.depth, segment=self.segment,
                                                                 depth_erode_px=self.depth_erode))
        return s


SETTING_NAMES = tuple(f.name for f in dataclasses.fields(SequenceSettings))
_INT_SETTINGS = ("particles", "generations", "tile", "seed", "frames", "log_every", "depth_erode", "calibrate",
                 "smooth_lag")
#: Settings a finished summary.json records only when they are not their default, so sequences
#: tracked before the setting existed are still found finished.
_KEY_ONLY_IF_SET = {"depth_erode": 0, "depth_offset": None, "depth_scale": 1.0, "calibrate": None}


@dataclass(frozen=True)
class DatasetEntry:
    """One input sequence: its name (the output folder), its folder, and settings it overrides."""

    name: str
    path: str
    overrides: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SequenceSpec:
    """One tracking task's spec (picklable): dataset folder, output folder, settings, backend."""

    name: str
    dataset: str
    out_dir: str
    settings: SequenceSettings
    arch: str = "auto"

    def key(self) -> dict:
        """What a finished summary.json must record for a rerun to skip this sequence."""
        settings = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(self.settings).items()
                    if not (k in _KEY_ONLY_IF_SET and v == _KEY_ONLY_IF_SET[k])}
        return {"dataset": str(Path(self.dataset).resolve()), "arch": self.arch, **settings}


class BatchInputError(ValueError):
    """The inputs (folders, manifest) do not describe a batch; the message says why."""


def is_dataset(folder: Path) -> bool:
    return (Path(folder) / "calibration.json").is_file()


def _check_name(name: str, where: str) -> str:
    name = str(name).strip()
    if not name or name in (".", "..") or "/" in name or "\\" in name or name.startswith(".") \
            or name in ("summary.csv", "summary.md"):
        raise BatchInputError(f"{where}: {name!r} is not usable as a sequence name (an output folder name)")
    return name


def _convert(key: str, value, where: str):
    if key not in SETTING_NAMES:
        raise BatchInputError(f"{where}: unknown setting {key!r} (known: {', '.join(SETTING_NAMES)})")
    if isinstance(value, str):
        value = value.strip()
        if value == "":
            return None  # an empty CSV cell: not overridden
        if key in _INT_SETTINGS:
            try:
                return int(value)
            except ValueError:
                raise BatchInputError(f"{where}: {key} must be an integer, got {value!r}") from None
        if key in ("depth_view_edges", "depth_scale", "smooth"):
            try:
                return float(value)
            except ValueError:
                raise BatchInputError(f"{where}: {key} must be a number, got {value!r}") from None
        if key == "depth_offset":  # "DX DY" or "DX,DY" in a CSV cell
            parts = value.replace(",", " ").split()
            try:
                return tuple(int(x) for x in parts) if len(parts) == 2 else value
            except ValueError:
                return value  # SequenceSettings names what is wrong
    if key == "depth_offset" and isinstance(value, list):
        return tuple(value)
    return value


def load_manifest(path: str | os.PathLike) -> list[DatasetEntry]:
    """A manifest file -> entries. Paths in it are relative to the manifest's folder.

    JSON: a list, or {"datasets": [...]}; each item a path string or an object {"path": ...,
    "name": ... (optional), and any SequenceSettings field: "particles", "generations", "tile",
    "seed", "init", "frames", "depth_view_edges", "log", "log_every", "hand", "segment", "side",
    "depth_erode", "depth_offset" ([dx, dy]; in a CSV cell "DX DY"), "depth_scale", "calibrate", "smooth",
    "smooth_lag"}.
    CSV: a header row with a "path" column, optionally "name" and any of those settings; an
    empty cell keeps the command line's value. Cells are separated by the first of ``,``, ``;``
    or a tab that the header holds; UTF-8, with or without a byte-order mark."""
    path = Path(path)
    base = path.parent
    where = str(path)
    if not path.is_file():
        raise BatchInputError(f"manifest not found: {path}")
    try:  # utf-8-sig: spreadsheets save "CSV UTF-8" with a byte-order mark
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise BatchInputError(f"{where}: not UTF-8 text ({e.reason} at byte {e.start}): save it as UTF-8") from None
    rows: list[tuple[str, dict]] = []
    if path.suffix.lower() == ".csv":
        # Spreadsheets in locales with a decimal comma separate cells by ';'; some export tabs.
        header = text.lstrip().split("\n", 1)[0]
        reader = csv.DictReader(io.StringIO(text), delimiter=next((d for d in ",;\t" if d in header), ","))
        if not reader.fieldnames or "path" not in [f.strip() for f in reader.fieldnames]:
            raise BatchInputError(f"{where}: a CSV manifest needs a header row with a 'path' column")
        for i, row in enumerate(reader, start=2):
            row = {(k or "").strip(): v for k, v in row.items()}
            if None in row or "" in row:
                raise BatchInputError(f"{where} line {i}: more cells than header columns")
            rows.append((f"{where} line {i}", row))
    elif path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise BatchInputError(f"{where}: not valid JSON ({e})") from None
        if isinstance(data, dict):
            data = data.get("datasets")
        if not isinstance(data, list):
            raise BatchInputError(f"{where}: expected a list of datasets or {{\"datasets\": [...]}}")
        for i, item in enumerate(data):
            if isinstance(item, str):
                item = {"path": item}
            if not isinstance(item, dict):
                raise BatchInputError(f"{where} item {i}: expected a path or an object with 'path'")
            rows.append((f"{where} item {i}", dict(item)))
    else:
        raise BatchInputError(f"{where}: a manifest must be .json or .csv")
    out = []
    for at, row in rows:
        p = row.pop("path", None)
        if p is None or (isinstance(p, str) and not p.strip()):
            raise BatchInputError(f"{at}: 'path' is missing")
        if not isinstance(p, str):
            raise BatchInputError(f"{at}: 'path' must be a folder name (a string), got {p!r}")
        folder = Path(p.strip()).expanduser()
        folder = folder if folder.is_absolute() else base / folder
        name = row.pop("name", None)
        name = _check_name(name if name not in (None, "") else folder.name, at)
        overrides = {}
        for k, v in row.items():
            v = _convert(k, v, at)
            if v is not None:
                overrides[k] = v
        init = overrides.get("init")
        if isinstance(init, str) and init not in ("auto", "truth") and (base / init).is_file():
            overrides["init"] = str((base / init).resolve())  # else: a file inside the dataset folder
        hand = overrides.get("hand")
        if isinstance(hand, str):
            overrides["hand"] = str((base / hand).resolve())  # relative to the manifest, like init
        out.append(DatasetEntry(name, str(folder), overrides))
    return out


def find_datasets(inputs: Sequence[str | os.PathLike], exclude: Sequence[str | os.PathLike] = ()) -> list[DatasetEntry]:
    """Inputs -> entries, in the order given. An input is a dataset folder (it holds
    calibration.json), a parent folder (every subfolder not starting with '.' or '_' is one
    dataset, a broken one included, so that it is reported rather than left out) or a manifest
    (.json / .csv, :func:`load_manifest`). ``exclude``: folders never taken as datasets (the
    output folder). Names must be unique."""
    skip = {Path(e).resolve() for e in exclude}
    entries: list[DatasetEntry] = []
    for inp in inputs:
        p = Path(inp).expanduser()
        if p.is_file():
            entries.extend(load_manifest(p))
        elif is_dataset(p):
            entries.append(DatasetEntry(_check_name(p.resolve().name, str(p)), str(p)))
        elif p.is_dir():
            subs = sorted(d for d in p.iterdir() if d.is_dir() and not d.name.startswith((".", "_"))
                          and d.resolve() not in skip)
            if not subs:
                raise BatchInputError(f"{p}: neither a dataset (no calibration.json) nor a folder of datasets")
            entries.extend(DatasetEntry(_check_name(d.name, str(d)), str(d)) for d in subs)
        else:
            raise BatchInputError(f"input not found: {p}")
    names = [e.name for e in entries]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise BatchInputError(f"two inputs have the same name ({', '.join(dup)}): give them names in a manifest")
    if not entries:
        raise BatchInputError("no datasets given")
    return entries


def plan(entries: Sequence[DatasetEntry], out: str | os.PathLike, settings: SequenceSettings,
         arch: str = "auto") -> list[SequenceSpec]:
    """Entries -> one SequenceSpec each: the command line's settings with each entry's overrides."""
    specs = []
    for e in entries:
        try:
            s = dataclasses.replace(settings, **e.overrides)
        except (TypeError, ValueError) as err:
            raise BatchInputError(f"{e.name}: {err}") from None
        specs.append(SequenceSpec(e.name, str(Path(e.path).resolve()), str(Path(out).resolve() / e.name), s, arch))
    return specs


def finished_summary(spec: SequenceSpec) -> dict | None:
    """The sequence's summary.json if it exists, completed and records the same settings."""
    path = Path(spec.out_dir) / SUMMARY
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    if not isinstance(d, dict) or d.get("settings") != spec.key():
        return None
    if not all((Path(spec.out_dir) / f).is_file() for f in d.get("outputs", {}).values()):
        return None
    return d


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``path`` so that it either keeps its old content or has all of the new: a temporary
    file beside it, fsync'd, then os.replace."""
    path = Path(path)
    tmp = path.with_name(path.name + PARTIAL)
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def json_default(o):
    """``json.dumps(default=)`` for numpy scalars and arrays (anything else as its str)."""
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(o)


def _finite_or_none(x):
    return float(x) if x is not None and math.isfinite(x) else None


def _resolve_init(init, dataset):
    from .io import resolve_init

    return resolve_init(init, dataset.init_pose, dataset.groundtruth, base=dataset.root)



def track_sequence(spec: SequenceSpec) -> dict:
    """The task body: track one dataset, write its outputs, return its summary (see module doc).

    Initializes Taichi on ``spec.arch`` unless it is up (the runner has done it before). Raises
    on a bad dataset or a failed step; what was written stays under ``*.partial`` names, with the
    traceback in error.txt beside them, and no summary.json."""
    import numpy as np

    from . import backend
    from .cues import register_depths, scale_depths
    from .hand import HandModel
    from .io import Dataset, PoseWriter, check_start_in_view
    from .metrics import frame_point_errors, points_label
    from .smoothing import PoseSmoother
    from .tracker import Tracker, other_side_fits_better

    ensure_backend(spec.arch)
    out = Path(spec.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in (SUMMARY, ERROR):  # summary first: from here on the folder says "not complete"
        (out / stale).unlink(missing_ok=True)
    s = spec.settings
    ctx = task_context()
    t_start = time.perf_counter()
    timings = {"queue_s": ctx.get("queue_s", 0.0), "init_s": ctx.get("init_s", 0.0)}
    rec = None
    poses_tmp = out / (POSES + PARTIAL)
    rrd_tmp = out / (RECORDING + PARTIAL)
    try:
        t0 = time.perf_counter()
        ds = Dataset(spec.dataset)
        init_pose = _resolve_init(s.init, ds)
        check_start_in_view(ds.rig, init_pose)
        n_frames = len(ds) if s.frames is None else min(len(ds), s.frames)
        truth = ds.groundtruth
        timings["load_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        if s.hand is None:
            model = HandModel(side=s.side)
        else:
            from .shape import HandShape

            model = HandModel(shape=HandShape.load(s.hand), side=s.side)
        settings = s.tracker_settings()
        tracker = Tracker(model, ds.rig, settings, init_pose=init_pose)
        timings["build_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        model, calibration = _calibrate(spec, ds, n_frames, tracker, model, init_pose, out)
        timings["calibrate_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        recording = None
        if s.log != "none":
            from .viz import FrameRecorder, RerunLogger, ScalarsLogger, open_recording

            rec = open_recording(rrd_tmp, ds.rig, "taichand_batch", arch=backend.current() or spec.arch,
                                 particles=s.particles, generations=s.generations, tile=settings.tile, dataset=spec.name)
            if s.log == "full":
                logger = RerunLogger(model, ds.rig, rec, depth_clamp_mm=settings.objective.depth_clamp_mm)
                logger.log_rig()
                recording = FrameRecorder(logger, model, tracker, s.log_every)
            else:
                recording = ScalarsLogger(rec)
        timings["build_s"] += time.perf_counter() - t0

        errors, scores, fps_list, statuses, step_s = [], [], [], [], []
        tracked_errs = []  # per point, as tracked (errors, point_errs: of the poses written, smoothed)
        smoother = PoseSmoother(model, s.smoothing_settings())
        source_index = {}  # tracker frame -> source frame

        def report(estimates) -> None:
            for r in estimates:
                writer.write(r)
                _, err_r, _ = frame_point_errors(model, r, truth, source_index.pop(r.frame))
                errors.append(None if err_r is None else float(err_r.mean()))
                if err_r is not None:
                    point_errs.append(err_r)
                if r.smoothed and recording is not None:
                    recording.log_smoothed(r, errors[-1])

        hand_side = None  # the first scored multiframe tracked with the other hand's model too
        err_points, point_errs, point_names = None, [], None
        unseen = np.zeros(len(FINGERS), int)  # per finger, scored multiframes it showed no tile pixel
        t_loop = time.perf_counter()
        with PoseWriter(poses_tmp) as writer, contextlib.closing(ds.frames()) as frames:
            for n, item in zip(range(n_frames), frames):  # read one ahead while tracking
                depths = register_depths(scale_depths(item.depths, s.depth_scale), s.depth_offset)
                t0 = time.perf_counter()
                est = tracker.track(item.images, item.masks, item.edges, depths)
                dt = time.perf_counter() - t0
                step_s.append(dt)
                truth_kp, point_err, names = frame_point_errors(model, est, truth, n)
                err = None if point_err is None else float(point_err.mean())
                if point_err is not None:
                    tracked_errs.append(point_err)
                    point_names, err_points = names, points_label(names)
                source_index[est.frame] = n
                report(smoother.push(est, n))
                if hand_side is None and est.score is not None:
                    other, e, better = other_side_fits_better(tracker, est.score, init_pose)
                    hand_side = {"other": other, "other_E": e, "E": est.score, "other_fits_better": better}
                    if better:
                        print(f"warning: {spec.name}: the first multiframe fits a {other} hand better than the "
                              f"{model.side} one it is tracked as (E {e:.2f} against {est.score:.2f}): if it shows a "
                              f"{other} hand, set side {other} (--side, or the manifest's side)", file=sys.stderr)
                fps = 1.0 / dt if dt > 0 else None
                if recording is not None:
                    recording.log_frame(est, item.images if item.images is not None else item.masks, depths,
                                        truth_kp, err, fps)
                scores.append(est.score)
                fps_list.append(fps)
                statuses.append(est.status)
                if est.part_pixels is not None:
                    unseen += est.part_pixels[1:] == 0
                report_progress(1)
            try:
                report(smoother.flush())
            finally:  # what failed to be reported is still written
                for r in smoother.flush():
                    writer.write(r)
        loop_s = time.perf_counter() - t_loop
        timings["first_frame_s"] = step_s[0] if step_s else 0.0
        timings["track_s"] = float(sum(step_s))
        timings["loop_s"] = loop_s
        if rec is not None:
            rec.flush()
            rec.disconnect()
            rec = None
        t0 = time.perf_counter()
        os.replace(poses_tmp, out / POSES)
        outputs = {"poses": POSES}
        if s.log != "none":
            os.replace(rrd_tmp, out / RECORDING)
            outputs["recording"] = RECORDING
        else:
            (out / RECORDING).unlink(missing_ok=True)
        timings["write_s"] = time.perf_counter() - t0
        timings["task_s"] = time.perf_counter() - t_start
        errs = [e for e in errors if e is not None]
        sc = [x for x in scores if x is not None]
        counts = {k: statuses.count(k) for k in STATUSES}
        counts.update({k: statuses.count(k) for k in set(statuses) - set(STATUSES)})
        summary = {
            "name": spec.name, "dataset": spec.key()["dataset"], "result": "ok", "frames": len(statuses),
            "fps": len(statuses) / loop_s if loop_s > 0 else None,
            "tracker_fps": len(statuses) / timings["track_s"] if timings["track_s"] > 0 else None,
            "mean_error_mm": float(np.mean(errs)) if errs else None, "error_points": err_points if errs else None,
            "mean_error_tracked_mm": float(np.mean(tracked_errs)) if tracked_errs else None,
            "mean_point_error_mm": (dict(zip(point_names, np.mean(point_errs, axis=0).tolist())) if point_errs
                                    else None),
            "mean_E": float(np.mean(sc)) if sc else None, "statuses": counts, "hand_side": hand_side,
            "unseen_frames": dict(zip(FINGERS, unseen.tolist())),
            "calibration": calibration,
            "settings": spec.key(), "tile": settings.tile, "arch": backend.current(), "wall_s": timings["task_s"],
            "worker": {**ctx.get("worker", worker_info()), "first_task_in_process": ctx.get("worker", {}).get("tasks_before", 0) == 0},
            "timings": timings, "outputs": outputs,
            "per_frame": {"error_mm": errors, "E": scores, "fps": [_finite_or_none(f) for f in fps_list], "status": statuses},
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        atomic_write_text(out / SUMMARY, json.dumps(summary, indent=1, default=json_default))
        return summary
    except BaseException:
        try:
            atomic_write_text(out / ERROR, traceback.format_exc())
        except OSError:
            pass
        raise
    finally:
        if rec is not None:  # a failed run: close the partial recording so it stays readable
            try:
                rec.flush()
                rec.disconnect()
            except Exception:
                pass


def _calibrate(spec: SequenceSpec, ds, n_frames: int, tracker, model, init_pose, out: Path):
    """SequenceSettings.calibrate for one sequence: -> (the model to track with, the summary's
    "calibration": None where none ran, else what it fitted on, in how long, and the hand file;
    or why the default one did not run). A calibration asked for that fails raises; the default
    one says so and the sequence is tracked with the starting hand."""
    from .calibrate import CalibrationSettings, calibrate_tracker, default_calibration_frames
    from .cues import register_depths, scale_depths

    s = spec.settings
    asked = s.calibrate is not None
    n = s.calibrate if asked else default_calibration_frames(len(ds.rig), len(ds.depth_cameras), s.hand is not None)
    (out / HAND).unlink(missing_ok=True)
    if not n:
        return model, None
    cal = CalibrationSettings(seed=s.seed)  # every cal.every-th of the first N x every multiframes
    want = n * cal.every
    if not asked and n_frames < want:
        return model, {"skipped": f"{n_frames} multiframes, fewer than the {want} the default calibration takes"}
    with contextlib.closing(ds.frames()) as frames:
        clip = [tracker.observe(item.images, item.masks, item.edges,
                                depths=register_depths(scale_depths(item.depths, s.depth_scale), s.depth_offset))
                for _, item in zip(range(min(want, n_frames)), frames)]
    try:
        result = calibrate_tracker(tracker, clip, init_pose, cal)
    except ValueError as e:
        if asked:
            raise
        print(f"warning: {spec.name}: the hand's shape could not be calibrated ({e}); tracked with the starting hand",
              file=sys.stderr)
        return model, {"skipped": str(e)}
    result.shape.save(out / HAND)
    return tracker.model, {"frames": [int(f) for f in result.frames], "seconds": result.seconds, "hand": HAND,
                   "initial_E": result.initial_E, "E": result.history[-1]["E_after_poses"] if result.history else None,
                   "asked": asked}


def sequence_task(spec: SequenceSpec) -> Task:
    return Task(spec.name, "taichand.batch:track_sequence", spec, arch=spec.arch)


# --------------------------------------------------------------------------------------------
# A whole batch
# --------------------------------------------------------------------------------------------

@dataclass
class BatchReport:
    """One row per sequence (summary.csv's columns; "result" is ok, skipped = finished in an
    earlier run with the same settings, failed, or interrupted = not finished when Ctrl-C
    came), the summaries by name (this run's and the skipped ones'), this run's wall time and
    where it ran."""

    rows: list
    summaries: dict
    wall_s: float
    workers: str
    interrupted: bool = False
    stats: dict = field(default_factory=dict)  # the Runner's: ray_init_s, workers_started
    tracked: list = field(default_factory=list)  # names tracked in this run (result ok)

    @property
    def failed(self) -> list:
        return [r for r in self.rows if r["result"] == "failed"]

    @property
    def exit_code(self) -> int:
        return 130 if self.interrupted else (1 if self.failed else 0)


def _row(spec: SequenceSpec, result: str, summary: dict | None = None, error: str | None = None,
         worker: dict | None = None) -> dict:
    row = {k: None for k in CSV_COLUMNS}
    row.update(name=spec.name, result=result, dataset=spec.dataset, error=error)
    if summary is not None:
        row.update(frames=summary.get("frames"), fps=summary.get("fps"), mean_error_mm=summary.get("mean_error_mm"),
                   mean_E=summary.get("mean_E"), wall_s=summary.get("wall_s"))
        for k in STATUSES:
            row[k] = summary.get("statuses", {}).get(k, 0)
        worker = summary.get("worker", worker)
    if worker:
        row["worker"] = f"{worker.get('host')}:{worker.get('pid')}"
    return row


def _fmt(v, digits=2):
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def write_summaries(out: str | os.PathLike, report: BatchReport) -> tuple[Path, Path]:
    """``out``/summary.csv and summary.md over all sequences (atomically)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(CSV_COLUMNS), lineterminator="\n")
    w.writeheader()
    for r in report.rows:
        w.writerow({k: ("" if v is None else (f"{v:.4f}" if isinstance(v, float) else v)) for k, v in r.items()})
    atomic_write_text(out / "summary.csv", buf.getvalue())

    ok = [r for r in report.rows if r["result"] in ("ok", "skipped")]
    stopped = [r for r in report.rows if r["result"] == "interrupted"]
    frames = sum(r["frames"] or 0 for r in report.rows if r["result"] == "ok")
    lines = ["# Batch summary", "",
             f"{len(report.rows)} sequences: {sum(r['result'] == 'ok' for r in report.rows)} tracked in this run, "
             f"{sum(r['result'] == 'skipped' for r in report.rows)} skipped (finished earlier with the same settings), "
             f"{len(report.failed)} failed" + (f", {len(stopped)} not finished (interrupted)" if stopped else "") + ".",
             f"This run: {frames} multiframes in {report.wall_s:.1f} s"
             + (f" ({frames / report.wall_s:.2f} fps overall)" if report.wall_s > 0 and frames else "")
             + f" on {report.workers}.", ""]
    if ok:
        lines += ["| sequence | result | frames | fps | mean error (mm) | mean E | tracking / init / reinit / lost | wall (s) | worker |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for r in ok:
            st = " / ".join(str(r[k] or 0) for k in STATUSES)
            lines.append(f"| {r['name']} | {r['result']} | {_fmt(r['frames'])} | {_fmt(r['fps'])} | {_fmt(r['mean_error_mm'])} "
                         f"| {_fmt(r['mean_E'])} | {st} | {_fmt(r['wall_s'], 1)} | {_fmt(r['worker'])} |")
        lines.append("")
    lines += time_table(report)
    if report.failed:
        lines += ["## Failed", ""]
        for r in report.failed:
            lines.append(f"- **{r['name']}** ({r['dataset']}): {r['error']}")
        lines.append("")
    if stopped:
        lines += ["## Not finished (interrupted)", "", ", ".join(r["name"] for r in stopped), ""]
    atomic_write_text(out / "summary.md", "\n".join(lines))
    return out / "summary.csv", out / "summary.md"


TIME_COLUMNS = (("start_s", "task start"), ("init_s", "Taichi init"), ("setup_s", "dataset + tracker"),
                ("calibrate_s", "calibration"),
                ("first_frame_s", "first frame"), ("rest_s", "other frames"), ("log_s", "read + log"), ("write_s", "write"))


def task_times(summary: dict) -> dict:
    """A finished task's time split (s): start_s (submitted -> running in its worker: for a Ray
    worker's first task this includes starting the worker process), init_s (Taichi init: 0 after
    the worker's first task), setup_s (dataset opened, tracker built), first_frame_s (the first
    multiframe: in a fresh process it traces, and with a cold offline cache compiles, the
    kernels), rest_s (tracking the other multiframes), log_s (reading frames and logging them),
    write_s (moving the outputs into place), calibrate_s (fitting the hand's shape first, 0 where
    none was fitted)."""
    t = summary.get("timings", {})
    return {"start_s": t.get("queue_s", 0.0), "init_s": t.get("init_s", 0.0),
            "setup_s": t.get("load_s", 0.0) + t.get("build_s", 0.0), "calibrate_s": t.get("calibrate_s", 0.0),
            "first_frame_s": t.get("first_frame_s", 0.0),
            "rest_s": t.get("track_s", 0.0) - t.get("first_frame_s", 0.0),
            "log_s": t.get("loop_s", 0.0) - t.get("track_s", 0.0), "write_s": t.get("write_s", 0.0)}


def time_table(report: BatchReport) -> list[str]:
    """summary.md's "Where the time went": mean task_times of the sequences tracked in this run,
    a worker's first task apart from its later ones."""
    groups = {"first task in its worker": [], "later tasks": []}
    for name in report.tracked:
        s = report.summaries[name]
        first = s.get("worker", {}).get("first_task_in_process", False)
        groups["first task in its worker" if first else "later tasks"].append(task_times(s))
    if not any(groups.values()):
        return []
    st = report.stats
    ray_line = ""
    if st.get("ray_init_s"):
        ray_line = (f"; starting Ray took {st['ray_init_s']:.1f} s, {st.get('workers_started', 0)} worker(s) were started, "
                    f"ending them and Ray {st.get('close_s', 0.0):.1f} s")
    lines = ["## Where the time went", "", "Mean seconds per task" + ray_line + ".", "",
             "| tasks | n | " + " | ".join(label for _, label in TIME_COLUMNS) + " |",
             "| --- | --- |" + " --- |" * len(TIME_COLUMNS)]
    for label, ts in groups.items():
        if ts:
            lines.append(f"| {label} | {len(ts)} | " + " | ".join(f"{sum(t[k] for t in ts) / len(ts):.{3 if k == 'start_s' else 2}f}"
                                                                for k, _ in TIME_COLUMNS) + " |")
    return lines + [""]





def track_batch(specs: Sequence[SequenceSpec], workers: int | None = 1, address: str | None = None, *,
                redo: bool = False, rerun_scalars: str | os.PathLike | None = None, out: str | os.PathLike | None = None,
                progress: bool = True, runner: Runner | None = None, **runner_kwargs) -> BatchReport:
    """Track every spec (skipping those finished with the same settings unless ``redo``), write
    ``out``/summary.csv and summary.md (``out`` defaults to the specs' common parent), and return
    the report. A Runner may be passed in (kept open); otherwise one is made from ``workers``,
    ``address`` and ``runner_kwargs`` and closed after. Ctrl-C stops, writes the summaries of
    what finished and returns a report whose exit_code is 130."""
    specs = list(specs)
    if out is None:
        parents = {str(Path(s.out_dir).parent) for s in specs}
        if len(parents) != 1:
            raise ValueError("the specs do not share one output folder: pass out")
        out = parents.pop()
    rows: dict[str, dict] = {}
    summaries: dict[str, dict] = {}
    todo = []
    sink = None
    if rerun_scalars is not None:
        from .viz import ScalarsSink

        sink = ScalarsSink(rerun_scalars, PARTIAL)
    for s in specs:
        prev = None if redo else finished_summary(s)
        if prev is not None:
            rows[s.name] = _row(s, "skipped", prev)
            summaries[s.name] = prev
            if sink is not None:
                sink.add(s.name, prev)
        else:
            todo.append(s)
    own = runner is None
    if own:
        runner = Runner(workers=workers, address=address, progress=progress, desc="sequences", **runner_kwargs)
    by_name = {s.name: s for s in todo}
    t0 = time.perf_counter()
    interrupted = False
    try:
        for res in runner.run([sequence_task(s) for s in todo], skipped=len(specs) - len(todo)):
            s = by_name[res.name]
            if res.ok:
                rows[s.name] = _row(s, "ok", res.value)
                summaries[s.name] = res.value
                if sink is not None:
                    sink.add(s.name, res.value)
            else:
                rows[s.name] = _row(s, "failed", error=res.error, worker=res.worker)
                if res.error and res.error.startswith(("worker died", "ray:")):  # the worker could not write it
                    try:
                        Path(s.out_dir).mkdir(parents=True, exist_ok=True)
                        atomic_write_text(Path(s.out_dir) / ERROR, (res.traceback or res.error) + "\n")
                    except OSError:
                        pass
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if own:
            runner.close()
        if sink is not None:
            sink.close()
    for s in todo:
        if s.name not in rows:
            rows[s.name] = _row(s, "interrupted", error="not finished: the run was interrupted")
    workers_desc = ("this process" if not runner.use_ray else
                    f"{runner.stats['workers_started']} Ray worker{'s' if runner.stats['workers_started'] != 1 else ''}")
    if not todo:
        workers_desc = "no worker (nothing to track)"
    report = BatchReport([rows[s.name] for s in specs], summaries, time.perf_counter() - t0, workers_desc, interrupted,
                         dict(runner.stats), [s.name for s in todo if rows[s.name]["result"] == "ok"])
    write_summaries(out, report)
    return report
