"""Recordings a user can keep: compressed camera images, depth views (maps, depth tiles, residuals,
the observed hand as a point cloud), read back from the .rrd with rerun's chunk reader."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from apps import track as track_app
from taichand import pose as P
from taichand.camera import Camera, CameraRig
from taichand.synth import default_rig
from taichand.tracker import Estimate
from taichand.viz import RerunLogger, back_project, blueprint, depth_residual, residual_colours

RERUN = str(Path(sys.executable).parent / "rerun")
W, H = 320, 240


def read_rrd(path):
    """{entity path: [record batches]} of the recording store, and the number of blueprint stores."""
    reader = rr.chunk.RrdReader(path)
    out = {}
    for chunk in reader.stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out, len(reader.blueprints())


def column(batches, name):
    """The values of one component over all rows (rows in time order), one entry per row."""
    rows = []
    for b in batches:
        if name in b.schema.names:
            t = b.column("frame").to_pylist() if "frame" in b.schema.names else [None] * b.num_rows
            rows += list(zip(t, b.column(name).to_pylist()))
    return [v for _, v in sorted(rows, key=lambda r: -1 if r[0] is None else r[0])]


def png_rgb(blob):
    import cv2

    return cv2.cvtColor(cv2.imdecode(np.array(blob, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def components(batches):
    return set().union(*(b.schema.names for b in batches))


def estimate(model, frame=0):
    pose = P.rest_pose()
    return Estimate(frame, pose, 1.5, model.keypoints(pose), model.reference_points(pose), np.array([2.0, 1.5]),
                    {"total": 0.01}, "tracking", [None])


def textured_rgb(rng, h, w):
    """A camera-like frame: smooth shading plus sensor noise (what JPEG is for)."""
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([120 + 60 * np.sin(xx / 23.0), 100 + 50 * np.cos(yy / 17.0), 90 + 40 * np.sin((xx + yy) / 31.0)], -1)
    return np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8)


def record(path, model, rig, frames, raw=False, **kw):
    rec = rr.RecordingStream("taichand_test")
    rec.save(str(path), default_blueprint=blueprint(rig))
    logger = RerunLogger(model, rig, rec, raw_images=raw, **kw)
    logger.log_rig()
    for n, f in enumerate(frames):
        logger.log_frame(estimate(model, n), **f)
    rec.flush()
    rec.disconnect()
    return logger


@pytest.fixture(scope="module")
def rig():
    return CameraRig.ring(2, width=W, height=H)


def test_compressed_images_are_far_smaller_than_raw(model, rig, rng, tmp_path):
    frames = []
    for _ in range(4):
        mask = np.zeros((H, W), np.uint8)
        mask[60:180, 100:220] = 1
        frames.append({"images": [textured_rgb(rng, H, W), mask]})  # a colour camera and a mask-only camera
    small, big = tmp_path / "small.rrd", tmp_path / "raw.rrd"
    record(small, model, rig, frames)
    record(big, model, rig, frames, raw=True)
    assert small.stat().st_size < 0.25 * big.stat().st_size, (small.stat().st_size, big.stat().st_size)
    data, _ = read_rrd(small)
    colour, mask = data["/world/cameras/cam0/image"], data["/world/cameras/cam1/image"]
    assert column(colour, "EncodedImage:media_type")[-1] == ["image/jpeg"]
    assert column(mask, "EncodedImage:media_type")[-1] == ["image/png"]
    assert "Image:buffer" not in components(colour) | components(mask)
    raw, _ = read_rrd(big)
    assert "EncodedImage:blob" not in components(raw["/world/cameras/cam0/image"])
    assert len(column(raw["/world/cameras/cam0/image"], "Image:buffer")) == 4


def test_png_masks_are_lossless(model, rig, tmp_path):
    import cv2

    mask = (np.random.default_rng(5).random((H, W)) > 0.7).astype(np.uint8)
    path = tmp_path / "m.rrd"
    record(path, model, rig, [{"images": [mask, None], "observed_tiles": np.stack([mask[:32, :32]] * 2)}])
    data, _ = read_rrd(path)
    blob = np.array(column(data["/world/cameras/cam0/image"], "EncodedImage:blob")[0][0], np.uint8)
    assert np.array_equal(cv2.imdecode(blob, cv2.IMREAD_UNCHANGED), mask * 255)
    tile = np.array(column(data["/tiles/cam0/observed"], "EncodedImage:blob")[0][0], np.uint8)
    assert np.array_equal(cv2.imdecode(tile, cv2.IMREAD_UNCHANGED), mask[:32, :32] * 255)
    assert "/world/cameras/cam1/depth" not in data  # no depth given: no depth entities


def tilted_camera():
    """A camera 600 mm from the origin looking at it from an oblique direction (non-trivial R, t)."""
    return Camera.look_at("cam0", (350.0, -300.0, 380.0), (10.0, 20.0, -5.0), W, H, fov_deg=50.0)


def test_plane_back_projects_to_z_600(model, tmp_path):
    cam = tilted_camera()
    rig = CameraRig([cam, CameraRig.ring(2, width=W, height=H)[1]])
    S = 32
    tile_cam = cam.zoom((100.0, 70.0, 64.0), S)
    mask = np.zeros((2, S, S), np.float32)
    mask[0, 4:28, 6:20] = 1
    obs_depth = np.zeros((2, S, S), np.float32)
    obs_depth[0] = 600.0
    obs_depth[0, 10, 10] = 0.0  # a dropout inside the mask: no point there
    rendered = np.where(mask > 0, 612.0, 0.0)
    rendered[0, 5, 6:20] = 700.0  # beyond the clamp
    depth_map = np.full((H, W), 600, np.uint16)
    path = tmp_path / "plane.rrd"
    record(path, model, rig, [{"depths": [depth_map, None], "observed_tiles": mask, "observed_depth_tiles": obs_depth,
                               "rendered_depth_tiles": rendered, "tile_cameras": [tile_cam, rig[1].zoom((0, 0, 64.0), S)]}],
           depth_clamp_mm=40.0)
    data, n_blueprints = read_rrd(path)
    pts = np.array(column(data["/world/hand/observed_points"], "Points3D:positions")[0])
    assert len(pts) == mask[0].sum() - 1  # view 1 has no depth map: none of its pixels
    pc = cam.points_in_camera(pts)
    np.testing.assert_allclose(pc[:, 2], 600.0, atol=1e-3)
    # The points reproject to the masked tile pixels, one each.
    uv = pc[:, :2] / pc[:, 2:] @ tile_cam.K[:2, :2].T + tile_cam.K[:2, 2]
    ij = np.rint(uv[:, ::-1]).astype(int)
    np.testing.assert_allclose(uv[:, ::-1], ij, atol=1e-3)
    want = {(i, j) for i, j in zip(*np.nonzero(mask[0]))} - {(10, 10)}
    assert {tuple(p) for p in ij} == want
    # Depth entities: the map under its own pinhole, the tiles as uint16 mm with meter 1000.
    for e in ("/world/cameras/cam0/depth", "/tiles/cam0/depth/observed", "/tiles/cam0/depth/rendered",
              "/tiles/cam0/depth/residual"):
        assert e in data, e
    assert "/tiles/cam1/depth/observed" not in data and "/world/cameras/cam1/depth" not in data
    assert "Pinhole:image_from_camera" in components(data["/world/cameras/cam0/depth"])
    assert column(data["/tiles/cam0/depth/rendered"], "DepthImage:meter")[0] == [1000.0]
    rendered_tile = np.frombuffer(bytes(column(data["/tiles/cam0/depth/rendered"], "DepthImage:buffer")[0][0]), np.uint16)
    assert rendered_tile.reshape(S, S)[4, 6] == 612 and rendered_tile.reshape(S, S)[0, 0] == 0
    # The full frame is a preview at most depth_preview_width (160) wide: every 2nd pixel here, the
    # depth pinhole scaled to match.
    full = np.frombuffer(bytes(column(data["/world/cameras/cam0/depth"], "DepthImage:buffer")[0][0]), np.uint16)
    assert full.shape == ((W // 2) * (H // 2),) and (full == 600).all()
    assert list(column(data["/world/cameras/cam0/depth"], "Pinhole:resolution")[0][0]) == [W // 2, H // 2]
    res = png_rgb(column(data["/tiles/cam0/depth/residual"], "EncodedImage:blob")[0][0])
    assert res.shape == (S, S, 3)
    assert (res[0, 0] == 0).all() and (res[10, 10] == 0).all()  # no render / no observation: black
    assert res[4, 6].any() and not np.array_equal(res[4, 6], res[5, 6])  # 12 mm and the 40 mm clamp differ
    assert n_blueprints == 2  # the default one, then one with cam0's depth views


def test_residual_is_clamped_where_both_exist():
    o = np.array([[600.0, 600.0, 0.0, 600.0]])
    r = np.array([[612.0, 700.0, 610.0, np.inf]])
    res = depth_residual(o, r, 40.0)
    np.testing.assert_allclose(res[0, :2], [12.0, 40.0])
    assert np.isnan(res[0, 2:]).all()
    rgb = residual_colours(np.array([[0.0, 20.0, 40.0, 80.0, np.nan]]), 40.0)
    assert (rgb[0, 4] == 0).all() and rgb[0, :4].any(axis=1).all()
    assert np.array_equal(rgb[0, 2], rgb[0, 3])  # saturates at the clamp


def test_back_project_inverts_projection():
    cam = tilted_camera()
    rng = np.random.default_rng(3)
    z = rng.uniform(400, 900, (H, W))
    mask = rng.random((H, W)) > 0.95
    pts = back_project(mask, z, cam)
    uv = cam.project(pts)
    i, j = np.nonzero(mask)
    np.testing.assert_allclose(uv, np.stack([j, i], 1), atol=1e-6)
    np.testing.assert_allclose(cam.points_in_camera(pts)[:, 2], z[i, j], atol=1e-6)


def test_track_app_depth_run(cpu, tmp_path):
    """apps.track --depth end to end: entities present, images compressed by default (raw with
    --raw-images), and every observed hand point reprojects onto the logged depth map at its depth."""
    base = ["--frames", "2", "--views", "1", "--depth", "--image-size", "160", "120", "--arch", "cpu", "--particles", "8",
            "--generations", "2", "--tile", "32", "--no-progress"]
    rrd, raw = tmp_path / "d.rrd", tmp_path / "d_raw.rrd"
    assert track_app.main(base + ["--save", str(rrd)]) == 0
    assert track_app.main(base + ["--save", str(raw), "--raw-images"]) == 0
    for f in (rrd, raw):
        assert subprocess.run([RERUN, "rrd", "verify", str(f)], capture_output=True).returncode == 0
    data, _ = read_rrd(rrd)
    for e in ("/world/cameras/cam0/depth", "/tiles/cam0/depth/observed", "/tiles/cam0/depth/rendered",
              "/tiles/cam0/depth/residual", "/world/hand/observed_points", "/tiles/cam0/observed", "/tiles/cam0/rendered"):
        assert e in data, e
    assert column(data["/world/cameras/cam0/image"], "EncodedImage:media_type")[0] == ["image/png"]  # synthetic: masks
    assert "Image:buffer" in components(read_rrd(raw)[0]["/world/cameras/cam0/image"])
    cam = default_rig(1, 160, 120)[0]  # the source's camera
    depth_maps = column(data["/world/cameras/cam0/depth"], "DepthImage:buffer")
    clouds = column(data["/world/hand/observed_points"], "Points3D:positions")
    assert len(depth_maps) == len(clouds) == 2
    for buf, pts in zip(depth_maps, clouds):
        depth = np.frombuffer(bytes(buf[0]), np.uint16).reshape(120, 160)
        pts = np.array(pts)
        assert len(pts) > 50
        pc = cam.points_in_camera(pts)
        uv = cam.project(pts)
        u, v = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
        assert ((u >= 0) & (u < 160) & (v >= 0) & (v < 120)).all()
        # The tile took each depth from the nearest frame pixel: the point sits at that pixel's depth
        # (the synthetic sensor's depths are whole mm, so exactly; a tie in the rounding may pick a
        # neighbour).
        err = np.abs(pc[:, 2] - depth[v, u])
        assert np.mean(err < 0.01) > 0.98, np.percentile(err, [50, 90, 99])


def test_file_batching_and_preview_width_settings(model, monkeypatch):
    """Files get rerun's batcher with larger chunks unless the user set its variables; a bad
    preview width is refused by name."""
    from taichand.viz import FILE_FLUSH_BYTES, FILE_FLUSH_TICK_S, prefer_file_batching

    monkeypatch.delenv("RERUN_FLUSH_TICK_SECS", raising=False)
    monkeypatch.setenv("RERUN_FLUSH_NUM_BYTES", "12345")
    prefer_file_batching()
    import os

    assert os.environ["RERUN_FLUSH_TICK_SECS"] == str(FILE_FLUSH_TICK_S)
    assert os.environ["RERUN_FLUSH_NUM_BYTES"] == "12345" != str(FILE_FLUSH_BYTES)
    with pytest.raises(ValueError, match="depth_preview_width"):
        RerunLogger(model, default_rig(1, W, H), None, depth_preview_width=0)
