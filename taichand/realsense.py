"""Intel RealSense colour + depth as a frame source (optional: ``pip install 'taichand[realsense]'``).

``RealSenseSource`` reads a live camera or a recording (``.bag``, or ``.db3`` as pyrealsense2 2.57+
records) and yields ``taichand.io.Multiframe`` objects with one RGB image and its registered depth,
like ``Dataset`` and ``CaptureSource``. The colour camera is the world frame: R = I, t = 0.

pyrealsense2 is imported lazily, so ``taichand`` itself never needs it.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Iterator

import numpy as np

from .camera import Camera, CameraRig
from .io import DatasetError, Multiframe

INSTALL_HINT = "pip install 'taichand[realsense]'"


def import_pyrealsense2():
    """The ``pyrealsense2`` module, or DatasetError saying how to install it.

    PyPI's Linux wheels link the system ``libusb-1.0.so.0`` without shipping it; where that is
    missing (slim containers, CI) the copy from the ``libusb-package`` wheel is loaded first."""
    try:
        import pyrealsense2 as rs
        return rs
    except ImportError as e:
        if "libusb" not in str(e):
            raise DatasetError(f"pyrealsense2 is not installed: {INSTALL_HINT}") from None
        first = e
    try:
        import ctypes
        import libusb_package
        # RTLD_GLOBAL: the dynamic linker then resolves pyrealsense2's libusb-1.0.so.0 to this copy.
        ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
        import pyrealsense2 as rs
        return rs
    except (ImportError, OSError, TypeError):
        raise DatasetError(f"pyrealsense2 cannot load libusb-1.0 ({first}): {INSTALL_HINT} "
                           f"(brings libusb-package) or install the system libusb-1.0") from None


def opencv_distortion(rs, intr) -> np.ndarray:
    """(5,) OpenCV (k1, k2, p1, p2, k3) for ``rs.intrinsics``, whose ``coeffs`` use the same order.

    Exact for Brown-Conrady and for no distortion. Modified Brown-Conrady applies the tangential
    terms after the radial ones, so it equals OpenCV's only when p1 = p2 = 0. Inverse
    Brown-Conrady (what colour streams often report, with all-zero coeffs) maps distorted to
    undistorted points, the opposite direction; it and the fisheye models are accepted only with
    all-zero coefficients, else DatasetError (undistort the images first)."""
    c = np.asarray(list(intr.coeffs)[:5], dtype=np.float64)
    c = np.pad(c, (0, 5 - c.size))
    m = intr.model
    if m == rs.distortion.none or not np.any(c):
        return np.zeros(5)
    if m == rs.distortion.brown_conrady or (m == rs.distortion.modified_brown_conrady and not np.any(c[2:4])):
        return c
    raise DatasetError(f"RealSense colour distortion model {m} with coefficients {c.tolist()} has no OpenCV "
                       f"(k1, k2, p1, p2, k3) equivalent")


def camera_from_intrinsics(rs, intr, name: str = "realsense") -> Camera:
    """A ``Camera`` at the world origin (R = I, t = 0) from ``rs.intrinsics`` (pixels; librealsense
    and OpenCV both put pixel centres at integer coordinates, so K is taken as is)."""
    K = [[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]]
    try:
        return Camera(name, intr.width, intr.height, K, dist=opencv_distortion(rs, intr))
    except ValueError as e:
        raise DatasetError(f"RealSense colour intrinsics unusable: {e}") from None


def depth_to_mm(raw: np.ndarray, depth_scale: float) -> np.ndarray:
    """(H, W) uint16 sensor units -> (H, W) uint16 mm, rounded and clipped to 65535; 0 stays 0
    (a sub-0.5 mm reading rounds to 0 too, i.e. no measurement)."""
    mm_per_unit = float(depth_scale) * 1000.0
    if abs(mm_per_unit - 1.0) < 1e-6:  # the usual 1 mm unit (stored as float32 0.001): exact copy
        return np.array(raw, dtype=np.uint16, copy=True)
    return np.clip(np.rint(raw.astype(np.float64) * mm_per_unit), 0, 65535).astype(np.uint16)


def _colour_to_rgb(rs, frame) -> np.ndarray:
    """(H, W, 3) uint8 RGB copy of a colour frame (the SDK recycles its buffers)."""
    a = np.asanyarray(frame.get_data())
    fmt = frame.get_profile().format()
    if fmt == rs.format.rgb8:
        return a.copy()
    if fmt == rs.format.bgr8:
        return np.ascontiguousarray(a[..., ::-1])
    if fmt == rs.format.rgba8:
        return np.ascontiguousarray(a[..., :3])
    if fmt == rs.format.bgra8:
        return np.ascontiguousarray(a[..., 2::-1])
    raise DatasetError(f"RealSense colour format {fmt} is not supported (need rgb8, bgr8, rgba8 or bgra8)")


class RealSenseSource:
    """A RealSense camera (live, or a recording) as a one-camera frame source.

    Args:
        serial: the camera's serial number (live; None = the first camera found). When given,
            the camera is named ``realsense-<serial>`` (also with playback), else ``realsense``.
        width, height, fps: colour and depth stream size and rate (live; a recording has its own).
        playback: a recording (``.bag``/``.db3``) to read once, as fast as it is consumed, instead
            of a live camera.
        device: for tests: an ``rs.device`` (e.g. an ``rs.software_device`` with a z16 depth and
            an rgb8 colour stream) whose sensors are opened directly into a syncer; treated as
            live. (A software device added to an ``rs.context`` is not listed by its
            ``query_devices`` in pyrealsense2 2.59, so a pipeline cannot find it.)

    Iterating yields ``Multiframe(index, [rgb], None, None, [depth])``: rgb (H, W, 3) uint8,
    depth (H, W) uint16 millimetres of z along the colour camera's axis, aligned to the colour
    image (same K, same size), 0 = no measurement. One pass only; a recording ends at its last
    frame, a live camera that delivers nothing for ``frame_timeout_s`` raises DatasetError.
    """

    frame_timeout_s = 5.0  # live: seconds without a complete colour + depth frameset
    _poll_s = 0.1  # playback: how often the end of the file is checked while waiting

    def __init__(self, serial: str | None = None, width: int = 640, height: int = 480, fps: int = 30,
                 playback: str | os.PathLike | None = None, *, device=None):
        rs = self._rs = import_pyrealsense2()
        self.groundtruth = self.init_pose = None
        self.num_frames = None  # unknown for a recording too: librealsense does not count its frames
        self.live = playback is None
        self._pipe = self._sensors = self._syncer = self._playback = None
        self._align = rs.align(rs.stream.color)
        try:
            if device is not None:
                colour_profile = self._start_sensors(rs, device, width, height, fps)
            else:
                device, colour_profile = self._start_pipeline(rs, serial, width, height, fps, playback)
            self.depth_scale = self._depth_scale(rs, device)
        except BaseException:
            self.close()
            raise
        self.fps = float(colour_profile.fps()) or float(fps)
        name = f"realsense-{serial}" if serial else "realsense"
        self.rig = CameraRig([camera_from_intrinsics(rs, colour_profile.get_intrinsics(), name)])

    # ------------------------------------------------------------------ start
    def _start_pipeline(self, rs, serial, width, height, fps, playback):
        cfg = rs.config()
        if playback is not None:
            path = Path(playback)
            if not path.is_file():
                raise DatasetError(f"RealSense recording not found: {path}")
            cfg.enable_device_from_file(str(path), repeat_playback=False)
            # The recording fixes size, rate and format: ask only for the two streams.
            cfg.enable_stream(rs.stream.color)
            cfg.enable_stream(rs.stream.depth)
            what = f"recording {path}"
        else:
            # Ask which cameras are there first: with none (or not the one named) pipeline.start()
            # waits 15 s for one to appear before it fails.
            connected = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
            if not connected or (serial and str(serial) not in connected):
                found = f"connected: {', '.join(connected)}" if connected else "none is connected"
                raise DatasetError(f"cannot start RealSense camera{' ' + str(serial) if serial else ''}: {found}")
            if serial:
                cfg.enable_device(str(serial))
            cfg.enable_stream(rs.stream.color, int(width), int(height), rs.format.rgb8, int(fps))
            cfg.enable_stream(rs.stream.depth, int(width), int(height), rs.format.z16, int(fps))
            what = f"RealSense camera {serial}" if serial else "a RealSense camera"
        pipe = rs.pipeline()
        try:
            if playback is not None:
                # Set the recording up on the resolved device, which start() reuses: non-realtime
                # (it then waits for the consumer instead of dropping frames; switching after
                # start() loses the frames played meanwhile), and paused until the pipeline is
                # ready (else pyrealsense2 2.59 drops the first frameset of a ROS1 .bag).
                self._playback = cfg.resolve(rs.pipeline_wrapper(pipe)).get_device().as_playback()
                self._playback.set_real_time(False)
                self._playback.pause()
            profile = pipe.start(cfg)
            self._pipe = pipe
            if playback is not None:
                self._playback.resume()
        except RuntimeError as e:
            need = "colour + depth streams" if playback is not None else f"rgb8 + z16 {width}x{height} at {fps} fps"
            raise DatasetError(f"cannot start {what} with {need}: {e}") from None
        return profile.get_device(), profile.get_stream(rs.stream.color).as_video_stream_profile()

    def _start_sensors(self, rs, device, width, height, fps):
        want = {rs.stream.color: rs.format.rgb8, rs.stream.depth: rs.format.z16}
        found = {}
        for sensor in device.query_sensors():
            for p in sensor.get_stream_profiles():
                v = p.as_video_stream_profile() if p.is_video_stream_profile() else None
                if (v is not None and want.get(p.stream_type()) == p.format() and p.stream_type() not in found
                        and (v.width(), v.height(), p.fps()) == (width, height, fps)):
                    found[p.stream_type()] = (sensor, v)
        for s in want:
            if s not in found:
                raise DatasetError(f"device has no {want[s].name} {s.name} stream at {width}x{height}, {fps} fps")
        self._syncer = rs.syncer()
        self._sensors = []
        for sensor, p in found.values():
            sensor.open(p)
            self._sensors.append(sensor)
            sensor.start(self._syncer)
        return found[rs.stream.color][1]

    @staticmethod
    def _depth_scale(rs, device) -> float:
        for sensor in device.query_sensors():
            if sensor.is_depth_sensor():
                scale = sensor.as_depth_sensor().get_depth_scale()
                if not scale > 0:
                    raise DatasetError(f"RealSense depth sensor reports depth scale {scale} (need > 0 m per unit)")
                return float(scale)
        raise DatasetError("RealSense device has no depth sensor (no depth scale to read)")

    # ------------------------------------------------------------------ frames
    def __len__(self) -> int:
        return self.num_frames or 0

    def _wait(self, deadline: float):
        """The next frameset, or None at the end of a recording; DatasetError past ``deadline``."""
        wait = (self._pipe or self._syncer).try_wait_for_frames
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise DatasetError(f"RealSense {'recording' if self._playback is not None else 'camera'} delivered "
                                   f"no colour + depth frames for {self.frame_timeout_s:g} s")
            ok, fs = wait(max(1, int(1000 * (min(left, self._poll_s) if self._playback is not None else left))))
            if ok:
                return fs
            # Checked only after a failed wait, so frames still queued at the end are delivered.
            if self._playback is not None and self._playback.current_status() == self._rs.playback_status.stopped:
                return None

    def __iter__(self) -> Iterator[Multiframe]:
        if self._pipe is None and self._sensors is None:
            raise DatasetError("RealSenseSource is closed")
        rs, cam, n = self._rs, self.rig[0], 0
        deadline = time.monotonic() + self.frame_timeout_s
        while True:
            fs = self._wait(deadline)
            if fs is None:
                return
            # A syncer may hand out a lone frame while it waits for its partner: skip those (the
            # deadline still runs, so a camera that sends only one stream times out).
            if not (fs.get_color_frame() and fs.get_depth_frame()):
                continue
            fs = self._align.process(fs)
            colour, depth = fs.get_color_frame(), fs.get_depth_frame()
            rgb = _colour_to_rgb(rs, colour)
            mm = depth_to_mm(np.asanyarray(depth.get_data()), self.depth_scale)
            if rgb.shape[:2] != (cam.height, cam.width) or mm.shape != rgb.shape[:2]:
                raise DatasetError(f"RealSense frame {n}: colour {rgb.shape[1]}x{rgb.shape[0]}, aligned depth "
                                   f"{mm.shape[1]}x{mm.shape[0]}, intrinsics {cam.width}x{cam.height}")
            yield Multiframe(n, [rgb], None, None, [mm])
            n += 1
            deadline = time.monotonic() + self.frame_timeout_s

    # ------------------------------------------------------------------ cleanup
    def close(self) -> None:
        """Stop the streams (idempotent)."""
        pipe, sensors = self._pipe, self._sensors
        self._pipe = self._sensors = self._playback = None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:
                pass
        for sensor in sensors or []:
            for stop in (sensor.stop, sensor.close):
                try:
                    stop()
                except RuntimeError:
                    pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
