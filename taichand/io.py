"""Sequences on disk, frame sources and pose files.

Dataset layout::

    <dataset>/calibration.json                  # CameraRig.save format (OpenCV conventions, mm)
    <dataset>/<camera>/rgb/000000.png ...       # colour frames (or <camera>/rgb.mp4)
    <dataset>/<camera>/mask/000000.png ...      # optional skin masks 0/255 (replace skin detection)
    <dataset>/<camera>/edges/000000.png ...     # optional edge maps 0/255 (replace Canny)
    <dataset>/<camera>/depth/000000.png ...     # optional 16-bit depth: mm of z along the camera's
                                                # optical axis, 0 = no measurement, registered to rgb/
    <dataset>/init_pose.json                    # optional {"pose": [27 numbers]}
    <dataset>/groundtruth.json                  # optional {"poses": [[27] ...]} and / or {"keypoints": [[[x,y,z] x 21] ...]},
                                                # {"reference_points": [[[x,y,z] x 6] ...]} (fingertips + palm centre)
    <dataset>/hand_true.json                    # optional: the true hand shape (synthetic data; HandShape.save format)

A camera needs rgb or mask; every camera must have the same number of frames, and where frames
are named by number every folder of every camera the same numbers (multiframes are paired by
them). A rig may mix cameras with and without depth.
"""
from __future__ import annotations

import json
import os
import re
import reprlib
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Iterator, NamedTuple, Sequence

import cv2
import numpy as np

from . import pose as P
from .camera import CameraRig, _numbers


class DatasetError(ValueError):
    """A dataset on disk is malformed; the message names the file or field."""


class Multiframe(NamedTuple):
    """One synchronized set of per-camera inputs (lists aligned with the rig; entries may be None).
    depths: per camera (H, W) uint16 depth in mm of z along the camera's optical axis, registered
    to its colour image (same K, same size), 0 = no measurement; None for a camera without depth."""

    index: int
    images: list | None
    masks: list | None
    edges: list | None
    depths: list | None = None


#: The files a camera folder's frames may be (what cv2.imread reads).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

#: What each camera folder must hold, for messages about one that holds something else.
_NEEDS = {"rgb": "colour frames must be images (.png, .jpg, ...), or a video <camera>/rgb.mp4",
          "mask": "masks must be images 0/255 (.png, ...)", "edges": "edge maps must be images 0/255 (.png, ...)",
          "depth": "depth must be single-channel 16-bit PNGs of millimetres"}


def _natural_key(path: Path) -> list:
    """Sort key reading runs of digits as numbers: 2.png before 10.png, frame_9 before frame_10."""
    # re.split keeps text at even places and digits at odd ones, so two keys never compare str to int.
    return [int(part) if i % 2 else part for i, part in enumerate(re.split(r"([0-9]+)", path.name))]


def _describe(files: list[Path]) -> str:
    """What a folder holds, by extension: "6 .npy files", "1 .txt file, 2 without an extension"."""
    counts = Counter(p.suffix.lower() for p in files)
    return ", ".join(f"{n} {s + ' ' if s else ''}file{'s' if n > 1 else ''}{'' if s else ' without an extension'}"
                     for s, n in counts.most_common())


def _frames_in(folder: Path, camera: str, what: str, need_images: bool = True) -> list[Path]:
    """The frame images in ``folder`` (``what`` of ``camera``) in frame order; [] when there is no
    such folder. DatasetError for a folder holding files but no images (if ``need_images``), and,
    where the frames are named by number, for an image that is not (it would be read as a frame)."""
    if not folder.is_dir():
        return []
    # Hidden files (.DS_Store, editor droppings) are never frames.
    files = [p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")]
    frames = [p for p in files if p.suffix.lower() in IMAGE_SUFFIXES]
    if files and not frames and need_images:
        raise DatasetError(f"camera {camera!r}: {folder} holds {_describe(files)} but no "
                           f"{'PNG' if what == 'depth' else 'image'}s: {_NEEDS[what]}")
    numbered = [p for p in frames if re.fullmatch(r"[0-9]+", p.stem)]
    if numbered and len(numbered) != len(frames):
        stray = sorted(p.name for p in set(frames) - set(numbered))
        raise DatasetError(f"camera {camera!r}: {folder} holds frames named by number ({min(numbered, key=_natural_key).name} "
                           f"...) and {', '.join(stray[:3])}{' ...' if len(stray) > 3 else ''}, which would be read as "
                           f"{'a frame' if len(stray) == 1 else 'frames'}: move {'it' if len(stray) == 1 else 'them'} out")
    # Frame order is numeric (text order puts 10.png before 2.png); zero-padded names sort as before.
    frames.sort(key=lambda p: (_natural_key(p), p.name))
    seen = {}
    for p in numbered:
        n = int(p.stem)
        if seen.setdefault(n, p) is not p:
            raise DatasetError(f"camera {camera!r}: {seen[n].name} and {p.name} in {folder} are both frame {n}")
    return frames


def _check_paired(lists: list[tuple[str, list[Path]]]) -> None:
    """DatasetError unless every list of frames named by number holds the same numbers as the
    first: ``lists`` is (label, frames) per camera folder (``cam0/rgb``, ...), lists of
    unnumbered names (``frame_a.png``) are paired by order and not checked."""
    numbered = [(label, frames, [int(p.stem) for p in frames]) for label, frames in lists
                if frames and all(re.fullmatch(r"[0-9]+", p.stem) for p in frames)]
    if not numbered:
        return
    ref_label, ref_frames, ref = numbered[0]
    for label, frames, numbers in numbered[1:]:
        if numbers == ref:
            continue
        # The frame counts are checked first, so the lists are as long: they differ at some i.
        i = next(i for i, (a, b) in enumerate(zip(numbers, ref)) if a != b)
        raise DatasetError(f"{label}/{frames[i].name} is frame {numbers[i]} where {ref_label}/{ref_frames[i].name} "
                           f"is frame {ref[i]}: multiframes are paired by frame number, so every camera's rgb/, "
                           f"mask/, edges/ and depth/ must hold the same numbers (a dropped frame, or another numbering?)")


def read_depth(path: Path) -> np.ndarray:
    """A 16-bit depth PNG -> (H, W) uint16 mm; DatasetError unless it is single-channel 16-bit."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DatasetError(f"cannot read depth image {path}")
    if img.dtype != np.uint16 or img.ndim != 2:
        kind = f"{img.dtype}, {img.shape[2] if img.ndim == 3 else 1} channel(s)"
        raise DatasetError(f"depth image {path} is {kind}: depth must be a single-channel 16-bit PNG of millimetres")
    return img


def read_image(path: Path, grey: bool = False) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"cannot read image {path}")
    return img if grey else cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class _VideoReader:
    def __init__(self, path: Path):
        self.path = path
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise DatasetError(f"cannot open video {path}")
        self.count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        self.fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        self.cap, self.next = cap, 0

    def read(self, n: int) -> np.ndarray:
        if n != self.next:
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, n)
        ok, img = self.cap.read()
        if not ok:
            raise DatasetError(f"cannot read frame {n} of {self.path}")
        self.next = n + 1
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


_END = object()


def read_ahead(items: Iterator, depth: int = 1) -> Iterator:
    """``items`` in order, with the next ``depth`` of them drawn on one worker thread while the
    caller works on the current one: OpenCV's PNG and video decoders release the GIL, so reading
    overlaps tracking (docs/results.md, "Reading ahead"). An error drawing item n is raised where item
    n would be yielded, after items 0..n-1; a caller that stops early leaves nothing queued.
    ``depth=0``: ``items`` itself, drawn on the caller's thread."""
    if depth < 0:
        raise ValueError(f"read-ahead depth must be >= 0, got {depth}")
    if depth == 0:
        yield from items
        return
    items = iter(items)
    with ThreadPoolExecutor(1, thread_name_prefix="taichand-read") as pool:  # one worker: in order
        pending = deque(pool.submit(next, items, _END) for _ in range(depth))
        try:
            while True:
                item = pending.popleft().result()
                if item is _END:
                    return
                pending.append(pool.submit(next, items, _END))
                yield item
        finally:
            for f in pending:
                f.cancel()


def _json_type(value) -> str:
    return {dict: "object", list: "list", str: "string", bool: "boolean", type(None): "null"}.get(type(value), "number")


class Dataset:
    """A dataset folder (see module docstring), read one multiframe at a time."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"dataset folder not found: {self.root}")
        calib = self.root / "calibration.json"
        if not calib.is_file():
            raise DatasetError(f"no calibration: {calib} is missing")
        try:
            self.rig = CameraRig.load(calib)
        except (ValueError, FileNotFoundError) as e:
            raise DatasetError(str(e)) from None
        self.rgb, self.mask, self.edges, self.depth, self.videos = {}, {}, {}, {}, {}
        counts = {}
        for cam in self.rig:
            d = self.root / cam.name
            if not d.is_dir():
                raise DatasetError(f"camera {cam.name!r}: folder {d} is missing")
            # Beside rgb.mp4, an rgb/ without images is not read: no need for images there.
            self.rgb[cam.name] = _frames_in(d / "rgb", cam.name, "rgb", need_images=not (d / "rgb.mp4").is_file())
            self.mask[cam.name] = _frames_in(d / "mask", cam.name, "mask")
            self.edges[cam.name] = _frames_in(d / "edges", cam.name, "edges")
            self.depth[cam.name] = _frames_in(d / "depth", cam.name, "depth")
            # An empty rgb/, mask/ or edges/ is what DatasetWriter leaves for what it did not write;
            # an empty depth/ is not (it makes one only for a depth camera): someone meant depth there.
            if (d / "depth").is_dir() and not self.depth[cam.name]:
                raise DatasetError(f"camera {cam.name!r}: {d / 'depth'} is empty: {_NEEDS['depth']} "
                                   f"(remove the folder for a camera without depth)")
            if any(p.suffix.lower() != ".png" for p in self.depth[cam.name]):
                raise DatasetError(f"camera {cam.name!r}: depth frames must be 16-bit PNGs ({d / 'depth'})")
            if not self.rgb[cam.name] and (d / "rgb.mp4").is_file():
                self.videos[cam.name] = _VideoReader(d / "rgb.mp4")
            n_rgb = len(self.rgb[cam.name]) or (self.videos[cam.name].count if cam.name in self.videos else 0)
            n_mask = len(self.mask[cam.name])
            if n_rgb == 0 and n_mask == 0:
                raise DatasetError(f"camera {cam.name!r}: no frames (need {d}/rgb/*.png, {d}/rgb.mp4 or {d}/mask/*.png)")
            for what, n in (("rgb", n_rgb), ("mask", n_mask), ("edges", len(self.edges[cam.name])),
                            ("depth", len(self.depth[cam.name]))):
                ref, ref_name = (n_rgb, "rgb") if n_rgb else (n_mask, "mask")
                if n and n != ref:
                    raise DatasetError(f"camera {cam.name!r}: {what} has {n} frames but {ref_name} has {ref}")
            counts[cam.name] = n_rgb or n_mask
        if len(set(counts.values())) != 1:
            lo = min(counts, key=counts.get)
            raise DatasetError(f"camera {lo!r} has {counts[lo]} frames, others have {max(counts.values())}: "
                               f"every camera needs the same frame count ({counts})")
        _check_paired([(f"{c.name}/{what}", getattr(self, what)[c.name]) for c in self.rig
                       for what in ("rgb", "mask", "edges", "depth")])
        self.num_frames = next(iter(counts.values()))
        self.has_rgb = all(self.rgb[c.name] or c.name in self.videos for c in self.rig)
        #: Names of the cameras with depth frames.
        self.depth_cameras = [c.name for c in self.rig if self.depth[c.name]]
        self.init_pose = self._read_init_pose()
        self.groundtruth = self._read_groundtruth()
        self.fps = next((v.fps for v in self.videos.values() if v.fps), 30.0)

    def __len__(self) -> int:
        return self.num_frames

    def _read_json(self, name: str):
        path = self.root / name
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{path}: not valid JSON ({e})") from None

    def _read_init_pose(self):
        d = self._read_json("init_pose.json")
        if d is None:
            return None
        path = self.root / "init_pose.json"
        if not isinstance(d, dict) or "pose" not in d:
            got = "no 'pose'" if isinstance(d, dict) else f"a JSON {_json_type(d)}"
            raise DatasetError(f"{path}: expected {{\"pose\": [{P.NUM_PARAMS} numbers]}}, got {got}")
        pose = _numbers(d["pose"])
        if pose is None:
            raise DatasetError(f"{path}: 'pose' must be a list of {P.NUM_PARAMS} numbers, got {reprlib.repr(d['pose'])}")
        pose = pose.ravel()
        if pose.shape != (P.NUM_PARAMS,):
            raise DatasetError(f"{path}: 'pose' must have {P.NUM_PARAMS} numbers, got {pose.size}")
        try:
            return P.check_poses(pose, "init_pose.json pose")
        except ValueError as e:
            raise DatasetError(str(e)) from None

    def _read_groundtruth(self):
        d = self._read_json("groundtruth.json")
        if d is None:
            return None
        path = self.root / "groundtruth.json"
        if not isinstance(d, dict):
            raise DatasetError(f"{path}: expected an object with 'poses' and / or 'keypoints', got a JSON {_json_type(d)}")
        out = {}
        for key, shape in (("poses", (self.num_frames, P.NUM_PARAMS)), ("keypoints", (self.num_frames, 21, 3)),
                           ("reference_points", (self.num_frames, 6, 3))):
            if key in d:
                a = _numbers(d[key])
                if a is None:
                    raise DatasetError(f"{path}: '{key}' is not an array of numbers")
                if a.shape != shape or not np.isfinite(a).all():
                    raise DatasetError(f"{path}: '{key}' must be finite, {' x '.join(map(str, shape))}, got {a.shape}")
                out[key] = a
        if "poses" not in out and "keypoints" not in out:
            raise DatasetError(f"{path}: needs 'poses' or 'keypoints'")
        return out

    def frame(self, n: int) -> Multiframe:
        if not 0 <= n < self.num_frames:
            raise IndexError(f"frame {n} out of range 0..{self.num_frames - 1}")
        images = masks = edges = None
        if self.has_rgb:
            images = [self.videos[c.name].read(n) if c.name in self.videos else read_image(self.rgb[c.name][n]) for c in self.rig]
        if all(self.mask[c.name] for c in self.rig):
            masks = [read_image(self.mask[c.name][n], grey=True) for c in self.rig]
        if all(self.edges[c.name] for c in self.rig):
            edges = [read_image(self.edges[c.name][n], grey=True) for c in self.rig]
        depths = None
        if self.depth_cameras:
            depths = [read_depth(self.depth[c.name][n]) if self.depth[c.name] else None for c in self.rig]
        for lst, what in ((images, "image"), (masks, "mask"), (edges, "edge map"), (depths, "depth image")):
            for c, img in zip(self.rig, lst or []):
                if img is not None and img.shape[:2] != (c.height, c.width):
                    raise DatasetError(f"camera {c.name!r} frame {n}: {what} is {img.shape[1]}x{img.shape[0]} "
                                       f"but calibration says {c.width}x{c.height}")
        return Multiframe(n, images, masks, edges, depths)

    def __iter__(self) -> Iterator[Multiframe]:
        return self.frames()

    def frames(self, start: int = 0, ahead: int = 1) -> Iterator[Multiframe]:
        """The multiframes from ``start`` on, in order, the next ``ahead`` of them read on a
        worker thread while the caller works on the current one (:func:`read_ahead`; ``ahead=0``
        reads each on the caller's thread)."""
        if not 0 <= start <= self.num_frames:
            raise IndexError(f"start {start} out of range 0..{self.num_frames}")
        return read_ahead((self.frame(n) for n in range(start, self.num_frames)), ahead)


class CaptureSource:
    """Video files or live OpenCV camera indices, one per calibrated camera, read in lockstep."""

    def __init__(self, rig: CameraRig, sources: Sequence[str | int], live: bool = False):
        if len(sources) != len(rig):
            raise DatasetError(f"{len(sources)} sources given but the calibration has {len(rig)} cameras")
        self.rig, self.live = rig, live
        self.caps = []
        for s in sources:
            cap = cv2.VideoCapture(int(s) if live else str(s))
            if not cap.isOpened():
                raise DatasetError(f"cannot open {'camera' if live else 'video'} {s}")
            self.caps.append(cap)
        counts = [int(c.get(cv2.CAP_PROP_FRAME_COUNT)) for c in self.caps]
        self.num_frames = None if live else min(counts)
        if not live and len(set(counts)) != 1:
            raise DatasetError(f"videos have different frame counts {counts}: every camera needs the same count")
        self.fps = self.caps[0].get(cv2.CAP_PROP_FPS) or 30.0
        self.groundtruth = self.init_pose = None

    def __len__(self):
        return self.num_frames or 0

    def __iter__(self) -> Iterator[Multiframe]:
        # Files are read one multiframe ahead (:func:`read_ahead`); a live camera is not, so that
        # each frame tracked is the newest the camera had.
        return read_ahead(self._read(), 0 if self.live else 1)

    def _read(self) -> Iterator[Multiframe]:
        n = 0
        while self.num_frames is None or n < self.num_frames:
            imgs = []
            for cap, cam in zip(self.caps, self.rig):
                ok, img = cap.read()
                if not ok:
                    return
                if img.shape[:2] != (cam.height, cam.width):
                    raise DatasetError(f"camera {cam.name!r}: frame is {img.shape[1]}x{img.shape[0]} but calibration says "
                                       f"{cam.width}x{cam.height}")
                imgs.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
            yield Multiframe(n, imgs, None, None)
            n += 1


#: What a dataset folder holds (the format above): its files, and per camera these folders / video.
DATASET_FILES = ("calibration.json", "init_pose.json", "groundtruth.json", "hand_true.json")
CAMERA_ENTRIES = ("rgb", "mask", "edges", "depth", "rgb.mp4")


class DatasetWriter:
    """Writes a dataset folder frame by frame (used by ``apps.synth``). ``overwrite`` first removes
    what a dataset left in the folder (its files and its cameras' frame folders, so no mask, depth
    or frame of the old one mixes into the new one), leaving any other file there alone."""

    def __init__(self, root: str | os.PathLike, rig: CameraRig, overwrite: bool = False, depth_cameras=()):
        self.root = Path(root)
        if self.root.exists() and any(self.root.iterdir()):
            if not overwrite:
                raise DatasetError(f"{self.root} exists and is not empty (pass overwrite to replace its frames)")
            self._clear()
        self.root.mkdir(parents=True, exist_ok=True)
        self.rig = rig
        rig.save(self.root / "calibration.json")
        for cam in rig:
            for sub in ("rgb", "mask", "edges") + (("depth",) if cam.name in depth_cameras else ()):
                (self.root / cam.name / sub).mkdir(parents=True, exist_ok=True)

    def _clear(self) -> None:
        import shutil

        for name in DATASET_FILES:
            (self.root / name).unlink(missing_ok=True)
        for sub in self.root.iterdir():
            if not sub.is_dir():
                continue
            for entry in CAMERA_ENTRIES:
                path = sub / entry
                if path.is_dir():
                    shutil.rmtree(path)
                elif path.is_file():
                    path.unlink()
            if not any(sub.iterdir()):
                sub.rmdir()

    def write(self, n: int, images=None, masks=None, edges=None, depths=None) -> None:
        """One multiframe; ``depths``: per camera (H, W) uint16 mm or None (no depth there)."""
        for v, cam in enumerate(self.rig):
            d = self.root / cam.name
            if depths is not None and depths[v] is not None:
                z = np.asarray(depths[v])
                if z.dtype != np.uint16:
                    raise DatasetError(f"camera {cam.name!r}: depth to write must be uint16 mm, got {z.dtype}")
                (d / "depth").mkdir(exist_ok=True)
                if not cv2.imwrite(str(d / "depth" / f"{n:06d}.png"), z):
                    raise DatasetError(f"cannot write {d / 'depth' / f'{n:06d}.png'}")
            if images is not None:
                cv2.imwrite(str(d / "rgb" / f"{n:06d}.png"), cv2.cvtColor(images[v], cv2.COLOR_RGB2BGR))
            if masks is not None:
                cv2.imwrite(str(d / "mask" / f"{n:06d}.png"), (masks[v] > 0).astype(np.uint8) * 255)
            if edges is not None:
                cv2.imwrite(str(d / "edges" / f"{n:06d}.png"), (edges[v] > 0).astype(np.uint8) * 255)

    def finish(self, poses=None, init_pose=None, keypoints=None, reference_points=None, hand_shape=None) -> None:
        """Ground truth: poses (F, 27), and for a hand whose shape is not the tracker's default its
        keypoints (F, 21, 3) and reference points (F, 6, 3) and the shape itself (hand_true.json)."""
        truth = {}
        for key, value in (("poses", poses), ("keypoints", keypoints), ("reference_points", reference_points)):
            if value is not None:
                value = np.asarray(value, np.float64)
                truth[key] = (value if key == "poses" else np.round(value, 4)).tolist()  # points: 0.1 um is plenty
        if truth:
            (self.root / "groundtruth.json").write_text(json.dumps(truth))
        if hand_shape is not None:
            hand_shape.save(self.root / "hand_true.json")
        if init_pose is not None:
            (self.root / "init_pose.json").write_text(json.dumps({"pose": np.asarray(init_pose).tolist()}))


class PoseWriter:
    """JSON lines, one object per multiframe, flushed as written (a crash loses nothing)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = open(self.path, "w")

    def write(self, estimate) -> None:
        rec = {"frame": int(estimate.frame), "pose": [float(v) for v in estimate.pose],
               "score": estimate.score, "keypoints": np.round(estimate.keypoints, 4).tolist(),
               "reference_points": np.round(estimate.reference_points, 4).tolist(), "status": estimate.status,
               "part_pixels": None if estimate.part_pixels is None else [int(v) for v in estimate.part_pixels],
               "smoothed": bool(estimate.smoothed)}
        self.f.write(json.dumps(rec) + "\n")
        self.f.flush()
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def resolve_init(init: str | None, default=None, truth: dict | None = None, base: str | os.PathLike | None = None):
    """The first frame's pose from an ``--init`` value: None = ``default`` (a source's
    init_pose.json), "auto" = None (find the hand), "truth" = the first ground-truth pose, else a
    file ``{"pose": [27 numbers]}`` (looked up under ``base`` too when relative and not found).
    ValueError naming the problem otherwise."""
    if init is None:
        return default
    if init == "auto":
        return None
    if init == "truth":
        if truth is None or "poses" not in truth:
            raise ValueError("--init truth needs ground-truth poses (groundtruth.json with 'poses')")
        return truth["poses"][0]
    path = Path(init)
    if base is not None and not path.is_absolute() and not path.is_file():
        path = Path(base) / init
    if not path.is_file():
        raise ValueError(f"--init: file not found: {init}")
    try:
        pose = np.asarray(json.loads(path.read_text())["pose"], np.float64).ravel()
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ValueError(f"--init {init}: expected {{\"pose\": [27 numbers]}} ({e})") from None
    if pose.shape != (P.NUM_PARAMS,):
        raise ValueError(f"--init {init}: the pose has {pose.size} numbers, need {P.NUM_PARAMS}")
    return pose


def check_start_in_view(rig: CameraRig, pose, what: str = "the start pose") -> None:
    """ValueError when ``pose``'s palm centre (its translation, world mm) lies in front of no
    camera's image: the calibration's R, t and the pose then disagree (a pose in another frame or
    unit, cameras that look elsewhere), and tracking from it would report nonsense as a fit."""
    if pose is None:
        return
    p = np.asarray(pose, np.float64)[:3]
    if not rig.cameras_seeing(p):
        raise ValueError(f"{what} puts the palm at {np.round(p, 1).tolist()} mm (world), in front of no camera's "
                         f"image: check the calibration's R and t (camera from world, millimetres) against the pose")


def read_poses(path: str | os.PathLike) -> list[dict]:
    """The records of a pose file that :class:`PoseWriter` wrote (``apps.track --out``), one dict
    per multiframe (frame, pose, score, keypoints, reference_points, status, part_pixels), in order."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]
