"""RealSenseSource without a camera: recordings written here through a pyrealsense2 software
device and read back, a software device injected as a live camera, and the pure helpers.

pyrealsense2 2.59 records only ROS2 ``.db3`` files (``rs.recorder`` refuses ``.bag``), so the
recordings here are ``.db3``; the same reader plays ROS1 ``.bag`` files written by older versions.
"""
import importlib
import sys
import threading
import time

import numpy as np
import pytest

from taichand import realsense
from taichand.io import DatasetError, Multiframe

W, H, FPS = 32, 24, 30


@pytest.fixture(scope="module")
def rs():
    # Like pytest.importorskip, but through the module's loader, which also finds libusb-package's
    # libusb where the system has none (the PyPI wheel links libusb-1.0.so.0 without shipping it).
    try:
        return realsense.import_pyrealsense2()
    except DatasetError as e:
        pytest.skip(f"pyrealsense2 unavailable ({e})")


def _intrinsics(rs, w, h, fx, fy, ppx, ppy, model=None, coeffs=(0.0,) * 5):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = w, h, fx, fy, ppx, ppy
    i.model = rs.distortion.brown_conrady if model is None else model
    i.coeffs = list(coeffs)
    return i


COLOUR_K = (30.0, 31.0, 15.3, 11.7)  # fx, fy, ppx, ppy


def _software_device(rs, depth_units=0.001, depth_size=(W, H), depth_k=COLOUR_K, colour_format=None,
                     with_depth=True):
    """A software device with an rgb8 (or colour_format) colour and a z16 depth stream whose
    extrinsics are the identity. Returns (device, {"color"|"depth": (sensor, profile)})."""
    colour_format = colour_format or rs.format.rgb8
    sd = rs.software_device()
    streams = {}

    def add(name, stream, fmt, bpp, uid, intr):
        sensor = sd.add_sensor(name.title())
        v = rs.video_stream()
        v.type, v.index, v.uid, v.width, v.height, v.fps = stream, 0, uid, intr.width, intr.height, FPS
        v.bpp, v.fmt, v.intrinsics = bpp, fmt, intr
        streams[name] = (sensor, sensor.add_video_stream(v).as_video_stream_profile())
        return sensor

    add("color", rs.stream.color, colour_format, 3, 1, _intrinsics(rs, W, H, *COLOUR_K))
    if with_depth:
        add("depth", rs.stream.depth, rs.format.z16, 2, 0, _intrinsics(rs, *depth_size, *depth_k))
        streams["depth"][0].add_read_only_option(rs.option.depth_units, depth_units)
        ext = rs.extrinsics()
        ext.rotation, ext.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        streams["depth"][1].register_extrinsics_to(streams["color"][1], ext)
    return sd, streams


def _inject(rs, streams, n, rgb=None, depth=None, depth_units=0.001):
    """Frame ``n`` of each given stream, stamped n / FPS seconds."""
    for name, arr in (("depth", depth), ("color", rgb)):
        if arr is None:
            continue
        sensor, profile = streams[name]
        f = rs.software_video_frame()
        f.pixels, f.bpp = arr, arr.itemsize * (arr.shape[2] if arr.ndim == 3 else 1)
        f.stride = arr.shape[1] * f.bpp
        f.timestamp, f.domain, f.frame_number, f.profile = 1000.0 * n / FPS, rs.timestamp_domain.hardware_clock, n, profile
        if name == "depth":
            f.depth_units = depth_units
        sensor.on_video_frame(f)


def _record(rs, path, frames, depth_units=0.001, **device_kw):
    """Write ``frames`` [(rgb (H, W, 3) uint8, raw depth (h, w) uint16 or None)] to a recording."""
    sd, streams = _software_device(rs, depth_units, **device_kw)
    rec = rs.recorder(str(path), sd)
    sink = rs.frame_queue(2 * len(frames) + 2)  # the sensors need a consumer; nothing reads it
    for sensor, profile in streams.values():
        sensor.open(profile)
        sensor.start(sink)
    for n, (rgb, depth) in enumerate(frames):
        _inject(rs, streams, n, rgb, depth, depth_units)
    for sensor, _ in streams.values():
        sensor.stop()
        sensor.close()
    rec.pause()
    del rec  # the file is completed when the recorder goes away
    return path


def _frames(n, rng):
    """n (rgb, depth_mm) pairs: random colours; a 600 mm plane plus 1 mm per column, with a hole."""
    out = []
    for i in range(n):
        rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        mm = (600 + i + np.arange(W, dtype=np.uint16))[None].repeat(H, 0)
        mm[5:10, 10:15] = 0
        out.append((rgb, mm))
    return out


def _check_aligned(depth, expected, min_kept=0.9):
    """rs.align splats each depth pixel's footprint into the colour image; even with identical
    intrinsics the float rounding of the footprint corners leaves a few pixels unfilled (0) and
    moves a few by one pixel. So: every measured pixel holds a written value from its 3x3
    neighbourhood, hole interiors stay 0, and most written values come back where they were."""
    assert depth.dtype == np.uint16 and depth.shape == expected.shape
    h, w = expected.shape
    pad = np.pad(expected, 1)
    near = np.stack([pad[1 + dv:1 + dv + h, 1 + du:1 + du + w] for dv in (-1, 0, 1) for du in (-1, 0, 1)])
    measured = depth > 0
    assert np.all((near == depth)[:, measured].any(axis=0))
    hole = expected == 0
    hole_interior = hole & np.stack([pad[1 + dv:1 + dv + h, 1 + du:1 + du + w] == 0
                                     for dv in (-1, 0, 1) for du in (-1, 0, 1)]).all(axis=0)
    assert not depth[hole_interior].any()
    assert np.mean(depth[~hole] == expected[~hole]) >= min_kept


# ---------------------------------------------------------------------------- everywhere
def test_without_pyrealsense2_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)  # `import pyrealsense2` now fails
    importlib.reload(realsense)  # the module itself imports without it
    with pytest.raises(DatasetError, match=r"^pyrealsense2 is not installed: pip install 'taichand\[realsense\]'$"):
        realsense.RealSenseSource()
    with pytest.raises(DatasetError, match="not installed"):
        realsense.RealSenseSource(playback="x.bag")


def test_depth_to_mm():
    raw = np.array([[0, 600, 65535]], np.uint16)
    mm = realsense.depth_to_mm(raw, np.float32(0.001))  # as get_depth_scale reports 1 mm units
    assert mm.dtype == np.uint16 and mm.tolist() == raw.tolist() and not np.shares_memory(mm, raw)
    assert realsense.depth_to_mm(np.array([[0, 6003, 6007, 1]], np.uint16), 0.0001).tolist() == [[0, 600, 601, 0]]
    assert realsense.depth_to_mm(np.array([[0, 1000, 40000]], np.uint16), 0.002).tolist() == [[0, 2000, 65535]]


# ---------------------------------------------------------------------------- with pyrealsense2
def test_distortion_and_camera(rs):
    d = rs.distortion
    bc = (0.1, -0.2, 0.001, -0.002, 0.03)
    dist = realsense.opencv_distortion
    assert np.allclose(dist(rs, _intrinsics(rs, W, H, *COLOUR_K, d.brown_conrady, bc)), bc)
    assert not dist(rs, _intrinsics(rs, W, H, *COLOUR_K, d.none, bc)).any()  # model says unused
    assert not dist(rs, _intrinsics(rs, W, H, *COLOUR_K, d.inverse_brown_conrady)).any()
    assert np.allclose(dist(rs, _intrinsics(rs, W, H, *COLOUR_K, d.modified_brown_conrady, (0.1, 0.2, 0, 0, 0.3))),
                       (0.1, 0.2, 0, 0, 0.3))  # radial only: the same as OpenCV's
    for model in (d.inverse_brown_conrady, d.modified_brown_conrady, d.kannala_brandt4):
        with pytest.raises(DatasetError, match="no OpenCV"):
            dist(rs, _intrinsics(rs, W, H, *COLOUR_K, model, bc))
    cam = realsense.camera_from_intrinsics(rs, _intrinsics(rs, W, H, *COLOUR_K, d.brown_conrady, bc), "rs")
    assert (cam.name, cam.width, cam.height) == ("rs", W, H)
    assert np.allclose(cam.K, [[30, 0, 15.3], [0, 31, 11.7], [0, 0, 1]], rtol=1e-6)
    assert np.array_equal(cam.R, np.eye(3)) and not cam.t.any() and np.allclose(cam.dist, bc)


@pytest.mark.parametrize("depth_units", [0.001, 0.0001])
def test_playback_roundtrip(rs, tmp_path, depth_units):
    frames = _frames(4, np.random.default_rng(0))
    # Raw sensor units; with 0.1 mm units add 0.3 mm so that rounding is exercised.
    raw = [(rgb, mm if depth_units == 0.001 else np.where(mm > 0, mm * 10 + 3, 0).astype(np.uint16)) for rgb, mm in frames]
    path = _record(rs, tmp_path / "rec.db3", raw, depth_units)

    with realsense.RealSenseSource(playback=path) as src:
        (cam,) = src.rig
        assert (cam.name, cam.width, cam.height) == ("realsense", W, H)
        fx, fy, ppx, ppy = COLOUR_K
        assert np.allclose(cam.K, [[fx, 0, ppx], [0, fy, ppy], [0, 0, 1]], rtol=1e-6)  # float32 in the SDK
        assert np.array_equal(cam.R, np.eye(3)) and not cam.t.any() and not cam.dist.any()
        assert src.num_frames is None and len(src) == 0 and src.fps == FPS
        assert src.groundtruth is None and src.init_pose is None
        assert src.depth_scale == pytest.approx(depth_units, rel=1e-6)
        t0 = time.monotonic()
        got = list(src)
        assert time.monotonic() - t0 < 5  # the end of the file is noticed, not waited out

    assert [mf.index for mf in got] == [0, 1, 2, 3]
    for mf, (rgb, mm) in zip(got, frames):
        assert isinstance(mf, Multiframe) and mf.masks is None and mf.edges is None
        assert len(mf.images) == 1 and len(mf.depths) == 1
        assert mf.images[0].dtype == np.uint8 and np.array_equal(mf.images[0], rgb)
        _check_aligned(mf.depths[0], mm)
    src.close()  # idempotent
    with pytest.raises(DatasetError, match="closed"):
        next(iter(src))


def test_playback_aligns_depth_to_colour(rs, tmp_path):
    # Depth at half the colour resolution with the same field of view: the depth comes back at
    # the colour size, a 700 mm plane stays 700 mm.
    half_k = (15.0, 15.5, 15.3 / 2 - 0.25, 11.7 / 2 - 0.25)
    rgb = np.zeros((H, W, 3), np.uint8)
    depth = np.full((H // 2, W // 2), 700, np.uint16)
    path = _record(rs, tmp_path / "half.db3", [(rgb, depth)] * 2, depth_size=(W // 2, H // 2), depth_k=half_k)
    with realsense.RealSenseSource(playback=path) as src:
        got = list(src)
    assert len(got) == 2
    for mf in got:
        d = mf.depths[0]
        assert d.shape == (H, W) and set(np.unique(d)) <= {0, 700} and np.mean(d == 700) > 0.8


def test_playback_bgr8_colour(rs, tmp_path):
    rgb, mm = _frames(1, np.random.default_rng(1))[0]
    path = _record(rs, tmp_path / "bgr.db3", [(np.ascontiguousarray(rgb[..., ::-1]), mm)] * 2,
                   colour_format=rs.format.bgr8)
    with realsense.RealSenseSource(playback=path) as src:
        got = list(src)
    assert len(got) == 2 and all(np.array_equal(mf.images[0], rgb) for mf in got)


def test_live_device_frames_then_timeout(rs):
    sd, streams = _software_device(rs, depth_units=0.0001)
    src = realsense.RealSenseSource("sw1", width=W, height=H, fps=FPS, device=sd)
    src.frame_timeout_s = 1.0
    assert src.rig.names == ["realsense-sw1"] and src.num_frames is None and len(src) == 0

    def feed():  # frame k: colour k everywhere, depth 600 + k mm in 0.1 mm units
        for k in range(8):
            _inject(rs, streams, k, np.full((H, W, 3), k, np.uint8), np.full((H, W), 6000 + 10 * k, np.uint16), 0.0001)
            time.sleep(0.02)

    feeder = threading.Thread(target=feed)
    got = []
    try:
        feeder.start()
        with pytest.raises(DatasetError, match=r"^RealSense camera delivered no colour \+ depth frames for 1 s$"):
            for mf in src:
                got.append(mf)
    finally:
        feeder.join()
        src.close()
    # The syncer may hand out the first frames alone (skipped) or drop frames while the consumer
    # is busy: count what came, check each pairs colour and depth of the same frame.
    assert len(got) >= 3 and [mf.index for mf in got] == list(range(len(got)))
    for mf in got:
        k = int(mf.images[0][0, 0, 0])
        assert np.all(mf.images[0] == k)
        _check_aligned(mf.depths[0], np.full((H, W), 600 + k, np.uint16))


def test_errors(rs, tmp_path):
    with pytest.raises(DatasetError, match="recording not found"):
        realsense.RealSenseSource(playback=tmp_path / "missing.bag")
    (tmp_path / "junk.bag").write_text("not a recording")
    with pytest.raises(DatasetError, match="cannot start recording .*junk.bag"):
        realsense.RealSenseSource(playback=tmp_path / "junk.bag")
    colour_only = _record(rs, tmp_path / "colour.db3", [(np.zeros((H, W, 3), np.uint8), None)] * 2, with_depth=False)
    with pytest.raises(DatasetError, match="cannot start recording .*colour.db3 with colour \\+ depth streams"):
        realsense.RealSenseSource(playback=colour_only)
    sd, _ = _software_device(rs)
    with pytest.raises(DatasetError, match=f"device has no rgb8 color stream at {2 * W}x{2 * H}, 30 fps"):
        realsense.RealSenseSource(width=2 * W, height=2 * H, device=sd)
    # Said at once (pipeline.start() would wait 15 s for a camera first), with what is there.
    with pytest.raises(DatasetError, match="cannot start RealSense camera no-such-serial: (none is connected|connected: )"):
        realsense.RealSenseSource("no-such-serial")
