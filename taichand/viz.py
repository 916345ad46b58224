"""rerun output: the only module that imports rerun.

Entity paths follow the physical hierarchy::

    world/cameras/<cam>                 camera pose (static)
    world/cameras/<cam>/image           pinhole (static) + the frame, projected skeleton on top
    world/hand/estimate/{skeleton,keypoints,primitives}
    world/hand/truth/{skeleton,keypoints}
    tiles/<cam>/{observed,rendered}     observation tile / best hypothesis over it
    metrics/{E,error_mm,fps,E_per_generation}, timings/<stage>_ms

Time lines: ``frame`` (multiframe index) and ``generation`` (global PSO generation count).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from .camera import CameraRig
from .hand import CYLINDER, HandModel

#: MediaPipe Hands skeleton as line strips.
SKELETON = [[0, 1, 2, 3, 4], [0, 5, 6, 7, 8], [0, 9, 10, 11, 12], [0, 13, 14, 15, 16], [0, 17, 18, 19, 20], [5, 9, 13, 17]]
ESTIMATE_COLOUR = (255, 140, 40)
TRUTH_COLOUR = (60, 200, 90)


def blueprint(rig: CameraRig) -> rrb.Blueprint:
    """3D view + a grid of camera views + tiles + plots."""
    cams = [rrb.Spatial2DView(origin=f"world/cameras/{c.name}/image", name=c.name) for c in rig]
    tiles = [rrb.Spatial2DView(origin=f"tiles/{c.name}", name=f"tile {c.name}") for c in rig]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(origin="world", name="3D"),
                         rrb.Horizontal(rrb.TimeSeriesView(origin="metrics", name="metrics"),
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


class RerunLogger:
    """Streams a tracking run to a rerun recording (file, viewer or server, set up by the caller)."""

    def __init__(self, model: HandModel, rig: CameraRig, recording: rr.RecordingStream | None = None):
        self.model, self.rig, self.rec = model, rig, recording
        self._meshes = _unit_meshes()
        self._generation = 0

    def _log(self, path, *args, **kwargs):
        rr.log(path, *args, recording=self.rec, **kwargs)

    def log_rig(self) -> None:
        """Cameras, once, as static data (so the 3D view shows them)."""
        self._log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for c in self.rig:
            self._log(f"world/cameras/{c.name}", rr.Transform3D(translation=c.centre, mat3x3=c.R.T), static=True)
            self._log(f"world/cameras/{c.name}/image", rr.Pinhole(image_from_camera=c.K, resolution=[c.width, c.height],
                                                                 camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=120.0),
                      static=True)
            self._log(f"world/cameras/{c.name}", rr.AnyValues(dist=c.dist.tolist()), static=True)

    def set_frame(self, frame: int) -> None:
        rr.set_time("frame", sequence=int(frame), recording=self.rec)

    def primitives_mesh(self, pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World-space triangle mesh of the posed model: vertices, triangles, colours."""
        T = self.model.primitive_transforms(pose)
        verts, tris, cols = [], [], []
        off = 0
        for k, kind in enumerate(self.model.primitive_kind):
            uv, uf = self._meshes[1] if kind == CYLINDER else self._meshes[0]
            h = uv @ T[k].T
            verts.append(h[:, :3] / h[:, 3:])
            tris.append(uf + off)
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

    def log_frame(self, estimate, images: Sequence[np.ndarray] | None = None, observed_tiles: np.ndarray | None = None,
                  rendered_tiles: np.ndarray | None = None, truth_keypoints: np.ndarray | None = None,
                  error_mm: float | None = None, fps: float | None = None) -> None:
        """One multiframe: images with the projected estimate, tiles, 3D hand, truth, scalars."""
        self.set_frame(estimate.frame)
        self.log_hand("world/hand/estimate", estimate.keypoints, ESTIMATE_COLOUR, estimate.pose)
        if truth_keypoints is not None:
            self.log_hand("world/hand/truth", truth_keypoints, TRUTH_COLOUR)
        for v, c in enumerate(self.rig):
            base = f"world/cameras/{c.name}/image"
            if images is not None and images[v] is not None:
                img = images[v]
                if img.ndim == 2:
                    img = (img > 0).astype(np.uint8) * 255
                self._log(base, rr.Image(img))
            uv = c.project(estimate.keypoints)
            self._log(f"{base}/estimate", rr.LineStrips2D([uv[s] for s in SKELETON], colors=ESTIMATE_COLOUR, radii=1.0))
            if truth_keypoints is not None:
                tv = c.project(truth_keypoints)
                self._log(f"{base}/truth", rr.LineStrips2D([tv[s] for s in SKELETON], colors=TRUTH_COLOUR, radii=0.7))
            if observed_tiles is not None:
                self._log(f"tiles/{c.name}/observed", rr.Image((observed_tiles[v] > 0).astype(np.uint8) * 255))
            if rendered_tiles is not None:
                self._log(f"tiles/{c.name}/rendered", rr.Image(rendered_tiles[v]))
        if estimate.score is not None:
            self._log("metrics/E", rr.Scalars(estimate.score))
        if error_mm is not None:
            self._log("metrics/error_mm", rr.Scalars(error_mm))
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


def tile_overlay(observed_skin: np.ndarray, silhouette: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(V, S, S) maps -> (V, S, S, 3) uint8: observed skin grey, rendered silhouette orange, edges white."""
    out = np.zeros(observed_skin.shape + (3,), np.uint8)
    out[observed_skin > 0] = (90, 90, 90)
    out[silhouette > 0] = (0.5 * out[silhouette > 0] + 0.5 * np.array(ESTIMATE_COLOUR)).astype(np.uint8)
    out[edges > 0] = (255, 255, 255)
    return out
