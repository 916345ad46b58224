"""rerun output: the only module that imports rerun.

Entity paths follow the physical hierarchy::

    world/cameras/<cam>                 camera pose (static)
    world/cameras/<cam>/image           pinhole (static) + the frame, projected skeleton on top
    world/cameras/<cam>/depth           a depth camera's pinhole (static, logged when its first depth
                                        map arrives) + its depth map (DepthImage, uint16 mm, meter 1000)
    world/hand/estimate/{skeleton,keypoints,primitives}
    world/hand/truth/{skeleton,keypoints}
    world/hand/smoothed/{skeleton,keypoints}   the pose as written, smoothed over time
                                        (taichand.smoothing), logged at its own frame once known
    world/hand/observed_points          the depth views' observed hand pixels back-projected (mm, world)
    tiles/<cam>/{observed,rendered}     observation tile / best hypothesis over it (a depth view's
                                        observed tile, like the point cloud, keeps the forearm:
                                        each hypothesis cuts it at its own wrist, DepthSettings)
    tiles/<cam>/depth/{observed,rendered}   a depth view's observed / best rendered depth tile
                                        (DepthImage, uint16 mm of z, 0 = none, one colour range)
    tiles/<cam>/depth/residual          min(|observed - rendered|, depth clamp) where both exist, as a
                                        colour image (turbo: 0 mm dark blue .. clamp dark red; black
                                        where either depth is missing)
    metrics/{E,error_mm,fps,E_per_generation}, timings/<stage>_ms (error_mm: the pose as tracked)
    metrics/error_smoothed_mm           the error of the pose as written, where it was smoothed
    metrics/part_pixels/<part>           tile pixels where the estimate shows that part in front (palm, thumb .. little)

Time lines: ``frame`` (multiframe index) and ``generation`` (global PSO generation count).

Image encoding (``RerunLogger(raw_images=False)``, the default): colour frames as JPEG
(``jpeg_quality`` 85), masks and tiles as lossless PNG, depth as raw uint16 mm (lossless values),
the full frames decimated to at most ``depth_preview_width`` (160) pixels wide: they show the
scene around the hand, whose depth is logged at full detail in the depth tiles and the point
cloud. Sizes measured on 60 multiframes of four 640 x 480 depth cameras (docs/results.md, "Recording
size"): the full-frame depth maps take 69.9 MB raw at 640 wide, 19.1 MB at 320 wide (the file
sink's LZ4), 5.4 MB at 160 wide; PNG-16 through rerun's EncodedDepthImage gains 1.8x at the
same width but that type is marked unstable, so recordings kept for later stay on the stable
DepthImage. ``raw_images=True`` logs every image uncompressed and every depth map whole.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .camera import CameraRig, z_along_axis
from .hand import CYLINDER, HandModel
from .pose import PARTS

#: MediaPipe Hands skeleton as line strips.
SKELETON = [[0, 1, 2, 3, 4], [0, 5, 6, 7, 8], [0, 9, 10, 11, 12], [0, 13, 14, 15, 16], [0, 17, 18, 19, 20], [5, 9, 13, 17]]
ESTIMATE_COLOUR = (255, 140, 40)
TRUTH_COLOUR = (60, 200, 90)
SMOOTHED_COLOUR = (200, 90, 220)
OBSERVED_POINTS_COLOUR = (70, 160, 255)
#: JPEG quality of compressed colour frames: PSNR about 43 dB on the synthetic 640 x 480 frames,
#: ~15-25 KiB each against 830 KiB raw (LZ4); 90 costs ~1.25x and 95 ~2x the bytes for no
#: difference visible at viewing scale. The tracker never reads these back (cues come first).
JPEG_QUALITY = 85
#: Depth-tile colour range: the hand's rendered (else observed) z range widened by this (mm).
DEPTH_RANGE_MARGIN_MM = 40.0
DEPTH_TILE_KINDS = ("observed", "rendered", "residual")


def _part(name: str) -> str:
    """A camera's name as one entity-path part: spaces, slashes and the like escaped, so that
    "left cam" stays one entity and "a/b" does not nest."""
    return rr.escape_entity_path_part(name)


def blueprint(rig: CameraRig, depth_cameras: Sequence[str] = ()) -> rrb.Blueprint:
    """3D view + a grid of camera views + tiles + plots. Cameras named in ``depth_cameras`` get a
    depth view beside their image and, in the tiles grid, their observed / rendered / residual depth
    tiles in a row beside the tile."""
    depth = set(depth_cameras)
    cams, tiles = [], []
    for c in rig:
        cams.append(rrb.Spatial2DView(origin=f"world/cameras/{_part(c.name)}/image", name=c.name))
        if c.name in depth:
            cams.append(rrb.Spatial2DView(origin=f"world/cameras/{_part(c.name)}/depth", name=f"{c.name} depth"))
        tile = rrb.Spatial2DView(origin=f"tiles/{_part(c.name)}", contents=["$origin/observed", "$origin/rendered"],
                                 name=f"tile {c.name}")
        if c.name in depth:
            tiles.append(rrb.Horizontal(tile, *[rrb.Spatial2DView(origin=f"tiles/{_part(c.name)}/depth/{k}", name=f"{c.name} depth {k}")
                                               for k in DEPTH_TILE_KINDS], name=f"tiles {c.name}"))
        else:
            tiles.append(tile)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(origin="world", name="3D"),
                         rrb.Horizontal(rrb.TimeSeriesView(origin="metrics", name="metrics",
                                                           contents=["$origin/**", "- $origin/part_pixels/**"]),
                                        rrb.TimeSeriesView(origin="metrics/part_pixels", name="seen pixels per part"),
                                        rrb.TimeSeriesView(origin="timings", name="timings (ms)")),
                         row_shares=[3, 2]),
            rrb.Vertical(rrb.Grid(*cams, name="cameras"), rrb.Grid(*tiles, name="tiles"), row_shares=[3, 2]),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def _unit_meshes(n: int = 12):
    """Triangle meshes of the unit sphere and the closed unit cylinder (homogeneous vertices)."""
    th = np.linspace(0, np.pi, n // 2 + 1)
    ph = np.linspace(0, 2 * np.pi, n, endpoint=False)
    sv = np.array([[np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t), 1.0] for t in th for p in ph])
    sf = []
    for i in range(len(th) - 1):
        for j in range(n):
            a, b = i * n + j, i * n + (j + 1) % n
            sf += [[a, a + n, b], [b, a + n, b + n]]
    cv = [[np.cos(p), np.sin(p), z, 1.0] for z in (0.0, 1.0) for p in ph] + [[0, 0, 0, 1.0], [0, 0, 1, 1.0]]
    cf = []
    for j in range(n):
        a, b = j, (j + 1) % n
        cf += [[a, b, a + n], [b, b + n, a + n], [2 * n, b, a], [2 * n + 1, a + n, b + n]]
    return (np.array(sv), np.array(sf)), (np.array(cv), np.array(cf))


# ----------------------------------------------------------------------------- image encoding
def mask_u8(mask: np.ndarray) -> np.ndarray:
    """Any (H, W) map -> uint8 0 / 255 (nonzero = set)."""
    return (np.asarray(mask) > 0).astype(np.uint8) * 255


def png_image(img: np.ndarray) -> rr.EncodedImage:
    """Lossless PNG of an (H, W) grey or (H, W, 3) RGB uint8 image (masks: ~1 KiB at 640 x 480)."""
    a = np.ascontiguousarray(img, np.uint8)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", a)
    if not ok:
        raise ValueError(f"PNG encoding failed for an image of shape {img.shape}")
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/png")


def camera_image(img: np.ndarray, raw: bool = False, jpeg_quality: int = JPEG_QUALITY):
    """A camera frame as a rerun archetype: (H, W) maps are masks (0 / 255, PNG), (H, W, 3) uint8
    colour is JPEG; anything else, or ``raw``, is an uncompressed ``rr.Image``."""
    img = np.asarray(img)
    if img.ndim == 2:
        m = mask_u8(img)
        return rr.Image(m) if raw else png_image(m)
    if raw or img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        return rr.Image(img)
    return rr.Image(img).compress(jpeg_quality=jpeg_quality)


def depth_u16(depth: np.ndarray) -> np.ndarray:
    """Depth in mm (any dtype; <= 0, nan and inf = none) -> uint16 mm, 0 = none."""
    d = np.asarray(depth)
    if d.dtype == np.uint16:
        return d
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0)
    return np.clip(np.rint(d), 0, 65535).astype(np.uint16)


def depth_residual(observed: np.ndarray, rendered: np.ndarray, clamp_mm: float) -> np.ndarray:
    """(S, S) min(|o - r|, clamp) in mm where both depths exist (> 0, finite), NaN elsewhere."""
    o = np.asarray(observed, np.float64)
    r = np.asarray(rendered, np.float64)
    both = np.isfinite(o) & (o > 0) & np.isfinite(r) & (r > 0)
    with np.errstate(invalid="ignore"):
        return np.where(both, np.minimum(np.abs(o - r), clamp_mm), np.nan)


def residual_colours(residual: np.ndarray, clamp_mm: float) -> np.ndarray:
    """(S, S) residual mm (NaN = none) -> (S, S, 3) uint8 RGB: turbo over [0, clamp], black where NaN."""
    valid = np.isfinite(residual)
    level = np.where(valid, np.clip(np.nan_to_num(residual) / clamp_mm, 0.0, 1.0) * 255.0, 0.0)
    rgb = cv2.cvtColor(cv2.applyColorMap(np.rint(level).astype(np.uint8), cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb


def back_project(mask: np.ndarray, depth: np.ndarray, camera) -> np.ndarray:
    """World points (N, 3) mm of the pixels where ``mask`` is set and ``depth`` (mm of z along the
    optical axis) > 0, through the pinhole ``camera`` (OpenCV: pixel centres at integers,
    p_camera = R p_world + t; distortion ignored, as tile cameras have none)."""
    d = np.asarray(depth, np.float64)
    sel = (np.asarray(mask) > 0) & np.isfinite(d) & (d > 0)
    i, j = np.nonzero(sel)
    z = d[i, j]
    K = camera.K
    y = (i - K[1, 2]) / K[1, 1] * z
    x = (j - K[0, 2]) / K[0, 0] * z  # K has no skew (Camera checks it)
    p = np.stack([x, y, z], axis=1)
    return (p - camera.t) @ camera.R  # R^T (p - t), row-wise


class RerunLogger:
    """Streams a tracking run to a rerun recording (file, viewer or server, set up by the caller).

    raw_images: log every image uncompressed (default: JPEG colour, PNG masks and tiles).
    jpeg_quality: of the compressed colour frames. depth_clamp_mm: the residual tiles' clamp (the
    objective's ``depth_clamp_mm``). update_blueprint: when depth cameras first appear, send
    :func:`blueprint` again with their depth views (as the active and default blueprint).
    depth_preview_width: the full-frame depth maps are decimated (every k-th pixel, k an integer)
    to at most this many pixels wide (ignored with ``raw_images``).
    """

    def __init__(self, model: HandModel, rig: CameraRig, recording: rr.RecordingStream | None = None,
                 raw_images: bool = False, jpeg_quality: int = JPEG_QUALITY, depth_clamp_mm: float = 40.0,
                 update_blueprint: bool = True, depth_preview_width: int = 160):
        if not (isinstance(depth_preview_width, (int, np.integer)) and depth_preview_width >= 1):
            raise ValueError(f"depth_preview_width must be a positive integer, got {depth_preview_width!r}")
        self.depth_preview_width = int(depth_preview_width)
        self.model, self.rig, self.rec = model, rig, recording
        self.raw_images, self.jpeg_quality, self.depth_clamp_mm = raw_images, jpeg_quality, depth_clamp_mm
        self.update_blueprint = update_blueprint
        self._meshes = _unit_meshes()
        self._generation = 0
        self._depth_cameras: list[str] = []  # cameras whose depth pinhole is logged (in rig order)

    def _log(self, path, *args, **kwargs):
        rr.log(path, *args, recording=self.rec, **kwargs)

    def log_rig(self) -> None:
        """Cameras, once, as static data (so the 3D view shows them)."""
        self._log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for c in self.rig:
            self._log(f"world/cameras/{_part(c.name)}", rr.Transform3D(translation=c.centre, mat3x3=c.R.T), static=True)
            self._log(f"world/cameras/{_part(c.name)}/image", rr.Pinhole(image_from_camera=c.K, resolution=[c.width, c.height],
                                                                 camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=120.0),
                      static=True)
            self._log(f"world/cameras/{_part(c.name)}", rr.AnyValues(dist=c.dist.tolist()), static=True)

    def _depth_step(self, width: int) -> int:
        """The full-frame depth maps' decimation: every k-th pixel (nearest, no mixing of holes and
        values) so a logged map is at most ``depth_preview_width`` wide (a 640 x 480 map is 600 KiB
        raw per frame; the tracker's depth tiles and the hand's point cloud are logged at full
        detail); 1 with ``raw_images``."""
        return 1 if self.raw_images else max(1, -(-int(width) // self.depth_preview_width))

    def _note_depth_cameras(self, views: Sequence[int], shapes: dict) -> None:
        """Static pinholes for cameras seen with depth for the first time; a new blueprint if any."""
        new = [v for v in views if self.rig[v].name not in self._depth_cameras]
        if not new:
            return
        for v in new:
            c = self.rig[v]
            h, w = shapes.get(v, (c.height, c.width))
            # A depth map is registered to its colour image (same K, same pixels): the same pinhole,
            # scaled to the logged map's decimation.
            k = self._depth_step(w)
            K = np.diag([1.0 / k, 1.0 / k, 1.0]) @ c.K
            self._log(f"world/cameras/{_part(c.name)}/depth", rr.Pinhole(image_from_camera=K, resolution=[-(-w // k), -(-h // k)],
                                                                 camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=120.0),
                      static=True)
            self._depth_cameras.append(c.name)
        self._depth_cameras = [c.name for c in self.rig if c.name in self._depth_cameras]
        if self.update_blueprint:
            rr.send_blueprint(blueprint(self.rig, self._depth_cameras), make_active=True, make_default=True,
                              recording=self.rec)

    def set_frame(self, frame: int) -> None:
        rr.set_time("frame", sequence=int(frame), recording=self.rec)

    def set_model(self, model: HandModel) -> None:
        """Draw the hand with another model from now on (a calibrated shape)."""
        self.model = model

    def log_calibration(self, result, model: HandModel, hand_json: str) -> None:
        """A calibration (:class:`taichand.calibrate.CalibrationResult`), static: the fitted hand
        at rest in its own frame (``calibration/hand``), its hand.json, and the summed E per
        round on the ``calibration_round`` timeline."""
        from . import pose as P

        rest = P.rest_pose()
        kp = model.keypoints(rest)
        self._log("calibration/hand/skeleton", rr.LineStrips3D([kp[s] for s in SKELETON], colors=ESTIMATE_COLOUR,
                                                                radii=1.5), static=True)
        v, t, c = self.primitives_mesh(rest)
        self._log("calibration/hand/primitives", rr.Mesh3D(vertex_positions=v, triangle_indices=t, vertex_colors=c),
                  static=True)
        self._log("calibration/hand_json", rr.TextDocument(hand_json, media_type=rr.MediaType.TEXT), static=True)
        rr.set_time("calibration_round", sequence=0, recording=self.rec)
        self._log("calibration/E", rr.Scalars(result.initial_E))
        # Step 0: the starting shape; then the thumb sweep (when on) and each round, in order.
        for step, h in enumerate(result.history, 1):
            rr.set_time("calibration_round", sequence=step, recording=self.rec)
            self._log("calibration/E", rr.Scalars(h["E_after_poses"]))
        rr.reset_time(recording=self.rec)

    def primitives_mesh(self, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-space triangle mesh of the posed model: vertices, triangles, colours."""
        T = self.model.primitive_transforms(pose)
        verts, tris, cols = [], [], []
        off = 0
        flip = self.model.mirror < 0  # a left hand's frames mirror: reversed triangles keep faces outward
        for k, kind in enumerate(self.model.primitive_kind):
            uv, uf = self._meshes[1] if kind == CYLINDER else self._meshes[0]
            h = uv @ T[k].T
            verts.append(h[:, :3] / h[:, 3:])
            tris.append((uf[:, ::-1] if flip else uf) + off)
            off += len(uv)
            name = self.model.primitive_names[k]
            col = (200, 150, 120) if name.startswith("palm") else ((230, 120, 90) if kind == CYLINDER else (240, 190, 150))
            cols.append(np.tile(col, (len(uv), 1)))
        return np.concatenate(verts), np.concatenate(tris), np.concatenate(cols)

    def log_hand(self, path: str, keypoints: np.ndarray, colour, pose=None) -> None:
        self._log(f"{path}/skeleton", rr.LineStrips3D([keypoints[s] for s in SKELETON], colors=colour, radii=1.5))
        self._log(f"{path}/keypoints", rr.Points3D(keypoints, colors=colour, radii=3.0))
        if pose is not None:
            v, t, c = self.primitives_mesh(pose)
            self._log(f"{path}/primitives", rr.Mesh3D(vertex_positions=v, triangle_indices=t, vertex_colors=c))

    def _tile(self, img: np.ndarray):
        """A small tile image: raw, or lossless PNG (JPEG would smear one-pixel edges)."""
        return rr.Image(img) if self.raw_images else png_image(img)

    def log_depth_tiles(self, views: Sequence[int], observed: np.ndarray, rendered: np.ndarray | None) -> None:
        """Per depth view the observed and rendered depth tiles (one colour range) and their residual."""
        for v in views:
            name = self.rig[v].name
            o = np.asarray(observed[v], np.float64)
            r = None if rendered is None else np.where(np.isfinite(rendered[v]) & (rendered[v] > 0), rendered[v], 0.0)
            ref = r[r > 0] if r is not None and (r > 0).any() else o[o > 0]
            rng = None
            if ref.size:
                rng = [max(float(ref.min()) - DEPTH_RANGE_MARGIN_MM, 0.0), float(ref.max()) + DEPTH_RANGE_MARGIN_MM]
            self._log(f"tiles/{_part(name)}/depth/observed", rr.DepthImage(depth_u16(o), meter=1000.0, depth_range=rng))
            if r is not None:
                self._log(f"tiles/{_part(name)}/depth/rendered", rr.DepthImage(depth_u16(r), meter=1000.0, depth_range=rng))
                res = depth_residual(o, r, self.depth_clamp_mm)
                self._log(f"tiles/{_part(name)}/depth/residual", self._tile(residual_colours(res, self.depth_clamp_mm)))

    def log_frame(self, estimate, images: Sequence[np.ndarray] | None = None, observed_tiles: np.ndarray | None = None,
                  rendered_tiles: np.ndarray | None = None, truth_keypoints: np.ndarray | None = None,
                  error_mm: float | None = None, fps: float | None = None, depths: Sequence[np.ndarray | None] | None = None,
                  observed_depth_tiles: np.ndarray | None = None, rendered_depth_tiles: np.ndarray | None = None,
                  tile_cameras: Sequence | None = None) -> None:
        """One multiframe: images with the projected estimate, tiles, 3D hand, truth, scalars.

        Depth (all optional): ``depths`` per camera (H, W) mm of z (uint16 or float, 0 = none) or
        None for a camera without depth; ``observed_depth_tiles`` / ``rendered_depth_tiles`` (V, S, S)
        mm of z along each tile camera's axis (0, or inf for a rendered miss, = none). A view's
        depth tiles are logged when it has a depth map (or, without ``depths``, when its observed
        tile has any depth). With ``observed_tiles`` (the hand masks) and ``tile_cameras`` the
        masked depth pixels of those views go to ``world/hand/observed_points``."""
        self.set_frame(estimate.frame)
        self.log_hand("world/hand/estimate", estimate.keypoints, ESTIMATE_COLOUR, estimate.pose)
        if truth_keypoints is not None:
            self.log_hand("world/hand/truth", truth_keypoints, TRUTH_COLOUR)
        depth_views = []
        if depths is not None:
            depth_views = [v for v in range(len(self.rig)) if depths[v] is not None]
        elif observed_depth_tiles is not None:
            depth_views = [v for v in range(len(self.rig)) if np.any(observed_depth_tiles[v] > 0)]
        self._note_depth_cameras(depth_views, {v: np.shape(depths[v])[:2] for v in depth_views} if depths is not None else {})
        for v, c in enumerate(self.rig):
            base = f"world/cameras/{_part(c.name)}/image"
            if images is not None and images[v] is not None:
                self._log(base, camera_image(images[v], self.raw_images, self.jpeg_quality))
            if depths is not None and depths[v] is not None:
                k = self._depth_step(np.shape(depths[v])[1])
                self._log(f"world/cameras/{_part(c.name)}/depth", rr.DepthImage(depth_u16(depths[v])[::k, ::k], meter=1000.0))
            uv = c.project(estimate.keypoints)
            self._log(f"{base}/estimate", rr.LineStrips2D([uv[s] for s in SKELETON], colors=ESTIMATE_COLOUR, radii=1.0))
            if truth_keypoints is not None:
                tv = c.project(truth_keypoints)
                self._log(f"{base}/truth", rr.LineStrips2D([tv[s] for s in SKELETON], colors=TRUTH_COLOUR, radii=0.7))
            if observed_tiles is not None:
                self._log(f"tiles/{_part(c.name)}/observed", self._tile(mask_u8(observed_tiles[v])))
            if rendered_tiles is not None:
                self._log(f"tiles/{_part(c.name)}/rendered", self._tile(rendered_tiles[v]))
        if observed_depth_tiles is not None:
            self.log_depth_tiles(depth_views, observed_depth_tiles, rendered_depth_tiles)
            if observed_tiles is not None and tile_cameras is not None:
                pts = [back_project(observed_tiles[v], observed_depth_tiles[v], tile_cameras[v]) for v in depth_views]
                pts = np.concatenate(pts) if pts else np.zeros((0, 3))
                # Logged empty too: the last frame's cloud must not linger where no hand was seen.
                self._log("world/hand/observed_points", rr.Points3D(pts, colors=OBSERVED_POINTS_COLOUR, radii=1.0))
        if estimate.score is not None:
            self._log("metrics/E", rr.Scalars(estimate.score))
        if error_mm is not None:
            self._log("metrics/error_mm", rr.Scalars(error_mm))
        if estimate.part_pixels is not None:
            for name, n in zip(PARTS, estimate.part_pixels):
                self._log(f"metrics/part_pixels/{name}", rr.Scalars(float(n)))
        if fps is not None:
            self._log("metrics/fps", rr.Scalars(fps))
        for k, t in estimate.timings.items():
            self._log(f"timings/{k}_ms", rr.Scalars(1000.0 * t))
        self._log("status", rr.TextLog(f"frame {estimate.frame}: {estimate.status}", level="INFO" if estimate.status == "tracking" else "WARN"))
        for g, e in enumerate(estimate.generation_scores):
            rr.set_time("generation", sequence=self._generation + g, recording=self.rec)
            self._log("metrics/E_per_generation", rr.Scalars(float(e)))
        self._generation += len(estimate.generation_scores)
        rr.reset_time(recording=self.rec)

    def log_smoothed(self, estimate, error_mm: float | None = None) -> None:
        """A pose as written after smoothing over time (:mod:`taichand.smoothing`), at its own
        frame: its hand in ``world/hand/smoothed`` and, where ground truth exists, its error."""
        self.set_frame(estimate.frame)
        self.log_hand("world/hand/smoothed", estimate.keypoints, SMOOTHED_COLOUR)
        if error_mm is not None:
            self._log("metrics/error_smoothed_mm", rr.Scalars(error_mm))
        rr.reset_time(recording=self.rec)


def tile_overlay(observed_skin: np.ndarray, silhouette: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(V, S, S) maps -> (V, S, S, 3) uint8: observed skin grey, rendered silhouette orange, edges white."""
    out = np.zeros(observed_skin.shape + (3,), np.uint8)
    out[observed_skin > 0] = (90, 90, 90)
    out[silhouette > 0] = (0.5 * out[silhouette > 0] + 0.5 * np.array(ESTIMATE_COLOUR)).astype(np.uint8)
    out[edges > 0] = (255, 255, 255)
    return out


class FrameRecorder:
    """What a tracking run logs per multiframe (``apps.track``, ``taichand.batch``): every
    ``log_every``-th frame the images, depth maps, observation tiles with the estimate rendered
    over them (silhouette and edges, on a one-pose preview renderer of the tracker's tile size)
    and, in depth views, the observed / rendered depth tiles and the hand's points; scalars and
    the hand every frame (:meth:`RerunLogger.log_frame`)."""

    def __init__(self, logger: RerunLogger, model: HandModel, tracker, log_every: int = 1):
        from .objective import EdgeDetector
        from .render import TileRenderer

        s = tracker.settings
        self.logger, self.tracker, self.log_every = logger, tracker, int(log_every)
        self.preview = TileRenderer(model, 1, len(logger.rig), s.tile)
        self.edges = EdgeDetector(self.preview, s.objective)
        self.done = 0

    def set_model(self, model: HandModel) -> None:
        """Render and draw the estimate with another model from now on."""
        self.preview.kin.set_model(model)
        self.logger.set_model(model)

    def log_smoothed(self, estimate, error_mm=None) -> None:
        """:meth:`RerunLogger.log_smoothed`."""
        self.logger.log_smoothed(estimate, error_mm)

    def log_frame(self, estimate, images=None, depths=None, truth_keypoints=None, error_mm=None, fps=None) -> None:
        """One multiframe: ``images`` / ``depths`` per camera (None entries allowed), the true
        keypoints and error where ground truth exists."""
        heavy = self.done % self.log_every == 0
        self.done += 1
        obs_tiles = rendered = obs_depth = rendered_depth = tile_cams = None
        tiles = self.tracker.observation_tiles() if heavy else None
        if tiles is not None:
            p = self.preview
            p.set_views(tiles.cameras)
            p.set_poses(estimate.pose[None])
            p.render()
            buf = p.to_numpy()
            obs_tiles = tiles.skin
            rendered = tile_overlay(tiles.skin, buf.silhouette[0], self.edges.edge_map()[0])
            obs_depth = self.tracker.observed_depth_tiles()
            if obs_depth is not None:
                tile_cams = tiles.cameras
                rendered_depth = np.stack([np.where(buf.silhouette[0, v], z_along_axis(buf.depth[0, v], cam), 0.0)
                                           for v, cam in enumerate(tile_cams)])
        self.logger.log_frame(estimate, images if heavy else None, obs_tiles, rendered, truth_keypoints, error_mm, fps,
                              depths=depths if heavy else None, observed_depth_tiles=obs_depth,
                              rendered_depth_tiles=rendered_depth, tile_cameras=tile_cams)


# ---------------------------------------------------------------------- recordings to files
#: Chunk batching of recordings written to files: a chunk closes after 2 s or 16 MB (rerun's
#: defaults: 200 ms, 2 MiB). The file sink compresses chunk by chunk, so larger chunks make
#: smaller files: 60 multiframes of four 640 x 480 RGB-D views, 16.2 MB against 25.2 MB with the
#: defaults (docs/results.md, "Recording size"). A killed process loses at most the last 2 s; a live
#: viewer (--connect, --serve) keeps rerun's defaults, since the tick is its latency.
FILE_FLUSH_TICK_S, FILE_FLUSH_BYTES = 2.0, 16_000_000


def file_batcher_config() -> rr.ChunkBatcherConfig:
    from datetime import timedelta

    return rr.ChunkBatcherConfig(flush_tick=timedelta(seconds=FILE_FLUSH_TICK_S), flush_num_bytes=FILE_FLUSH_BYTES)


def prefer_file_batching() -> None:
    """The same thresholds for a recording that rerun's script helpers (``rr.script_setup``,
    which takes no batcher config) will create, through rerun's environment variables; a value
    the user set is kept. Call before the recording is created."""
    os.environ.setdefault("RERUN_FLUSH_TICK_SECS", str(FILE_FLUSH_TICK_S))
    os.environ.setdefault("RERUN_FLUSH_NUM_BYTES", str(FILE_FLUSH_BYTES))


def open_recording(path, rig: CameraRig, application_id: str, **meta) -> rr.RecordingStream:
    """A recording saved to ``path`` (file batching, :data:`FILE_FLUSH_TICK_S`) with the rig's
    default blueprint and ``meta`` as static ``world`` values (arch, budget, dataset name, ...)."""
    rec = rr.RecordingStream(application_id, batcher_config=file_batcher_config())
    rec.save(str(path), default_blueprint=blueprint(rig))
    rr.log("world", rr.AnyValues(**meta), static=True, recording=rec)
    return rec


class ScalarsLogger:
    """--log scalars: E, error, fps, timings and status per frame (no images, tiles or hand)."""

    def __init__(self, rec):
        self.rr, self.rec = rr, rec

    def log_smoothed(self, est, err=None) -> None:
        """:meth:`FrameRecorder.log_smoothed`'s signature; only the error is logged."""
        if err is not None:
            self.rr.set_time("frame", sequence=int(est.frame), recording=self.rec)
            self.rr.log("metrics/error_smoothed_mm", self.rr.Scalars(err), recording=self.rec)
            self.rr.reset_time(recording=self.rec)

    def log_frame(self, est, images=None, depths=None, truth_keypoints=None, err=None, fps=None):
        """:meth:`FrameRecorder.log_frame`'s signature; only the scalars are logged."""
        rr, rec = self.rr, self.rec
        rr.set_time("frame", sequence=int(est.frame), recording=rec)
        if est.score is not None:
            rr.log("metrics/E", rr.Scalars(est.score), recording=rec)
        if err is not None:
            rr.log("metrics/error_mm", rr.Scalars(err), recording=rec)
        if fps is not None:
            rr.log("metrics/fps", rr.Scalars(fps), recording=rec)
        for k, t in est.timings.items():
            rr.log(f"timings/{k}_ms", rr.Scalars(1000.0 * t), recording=rec)
        rr.log("status", rr.TextLog(f"frame {est.frame}: {est.status}", level="INFO" if est.status == "tracking" else "WARN"),
               recording=rec)


class ScalarsSink:
    """--rerun-scalars: every sequence's per-frame error, E and fps in one recording, entities
    sequences/<name>/error_mm, .../E, .../fps on the "frame" timeline."""

    def __init__(self, path: str | os.PathLike, partial_suffix: str = ".partial"):
        self.rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = self.path.with_name(self.path.name + partial_suffix)
        self.rec = rr.RecordingStream("taichand_batch_scalars")
        self.rec.save(self.tmp)

    def add(self, name: str, summary: dict) -> None:
        rr, rec = self.rr, self.rec
        base = f"sequences/{rr.escape_entity_path_part(name)}"
        per = summary.get("per_frame", {})
        for key, ent in (("error_mm", "error_mm"), ("E", "E"), ("fps", "fps")):
            for i, v in enumerate(per.get(key, [])):
                if v is None:
                    continue
                rr.set_time("frame", sequence=i, recording=rec)
                rr.log(f"{base}/{ent}", rr.Scalars(float(v)), recording=rec)
        rr.reset_time(recording=rec)

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
        os.replace(self.tmp, self.path)
