"""Stages run alone on buffers a test fills (taichand/buffers.py), against the numpy references.

No renderer or objective object is involved: the test writes the arrays a stage reads and calls
the stage's module-level kernel, as any replacement of a neighbouring stage would."""
import numpy as np
import pytest
import taichi as ti

from taichand import fk
from taichand.buffers import (KIND_DEPTH, KIND_RGB, ModelBuffers, ObservationBuffers, PoseBuffers, RasterBuffers,
                              ScoreBuffers, ViewBuffers)
from taichand.camera import CameraRig
from taichand.objective import ObjectiveSettings, reduce_kernel
from taichand.render import view_intrinsics

from .conftest import sample_poses, tile_cameras
from .reference.objective_ref import (hand_bins, objective as objective_ref, part_sums as part_sums_ref,
                                      rendered_z, wrist_planes)
from .reference.render_ref import render_batch


def test_forward_kinematics_alone(arch, model):
    poses = sample_poses(np.random.default_rng(4), 5, sigma_scale=2.0)
    tables, batch = ModelBuffers.allocate(), PoseBuffers.allocate(5)
    tables.upload(model)
    batch.poses.from_numpy(poses.astype(np.float32))
    fk.forward_kinematics(tables.joint_table, tables.joint_fixed, *batch)
    np.testing.assert_allclose(batch.joints.to_numpy(), model.joint_transforms(poses), atol=2e-3)


@pytest.mark.parametrize("depth_view_edges,forearm_cut", [(0.0, False), (1.0, False), (0.0, True)])
def test_reduction_alone_on_the_reference_renderers_atlas(arch, model, depth_view_edges, forearm_cut):
    """Sums, part sums and E from an atlas the numpy ray caster drew, written into the buffers by
    hand (every bin marked non-empty, since no set-up stage ran). View 0 is colour only (Eq. 4),
    view 1 has depth (BMVC 2011's D): observed depth near the rendered hand's, with holes, and a
    wall behind it. With ``forearm_cut`` each pose sees view 1's observed hand less what lies
    behind its own wrist plane (from the joint frames FK writes)."""
    rng = np.random.default_rng(17)
    P_, S = 3, 24
    poses = sample_poses(rng, P_, sigma_scale=1.5)
    cams = tile_cameras(model, poses[0], CameraRig.ring(2, width=160, height=120), S)
    depth, normal, prim = render_batch(model, poses, cams)
    V = len(cams)
    skin = (rng.uniform(size=(V, S, S)) < 0.4).astype(np.float32)
    skin[:, 6:18, 6:18] = 1.0
    dist = rng.uniform(0, 8, (V, S, S)).astype(np.float32)
    settings = ObjectiveSettings(part_sums=True, depth_view_edges=depth_view_edges, forearm_cut=forearm_cut,
                                 forearm_margin_mm=5.0)
    z0 = rendered_z(np.where(np.isfinite(depth[0, 1]), depth[0, 1], np.nan), cams[1])
    obs_z = np.where(np.isfinite(z0), z0 + rng.normal(0, 15, (S, S)), np.nanmax(z0) + 200.0)
    obs_z[rng.uniform(size=(S, S)) < 0.15] = 0.0  # holes: no measurement
    obs_depth = np.stack([np.full((S, S), np.nan), obs_z]).astype(np.float32)

    tables = ModelBuffers.allocate()
    tables.upload(model)
    views = ViewBuffers.allocate(V)
    views.intrinsics.from_numpy(np.array([view_intrinsics(c) for c in cams], np.float32))
    views.view_from_world.from_numpy(np.stack([c.camera_from_world for c in cams]).astype(np.float32))
    raster = RasterBuffers.allocate(P_, V, S, S)
    raster.depth.from_numpy(np.where(np.isfinite(depth), depth, 1e30).astype(np.float32).ravel())
    raster.normal.from_numpy(normal.astype(np.float32).reshape(-1, 3))
    raster.prim_id.from_numpy(prim.astype(np.int32).ravel())
    raster.bin_count.from_numpy(np.ones(raster.bin_count.shape, np.int32))
    obs = ObservationBuffers.allocate(V, S, S)
    obs.skin.from_numpy(skin.ravel())
    obs.dist.from_numpy(np.minimum(dist, settings.dist_clamp).ravel())
    obs.depth.from_numpy(np.nan_to_num(obs_depth, nan=0.0).ravel())
    obs.hand_bins.from_numpy(hand_bins(skin, np.nan_to_num(obs_depth, nan=0.0)).astype(np.float32))
    hand_depth = [0.0, float(((skin[1] > 0.5) & (obs_z > 0)).sum())]
    obs.view_stats.from_numpy(np.stack([skin.sum(axis=(1, 2)), np.ones(V), [KIND_RGB, KIND_DEPTH], hand_depth],
                                       axis=1).astype(np.float32))
    scores = ScoreBuffers.allocate(P_, V)
    pose_batch = PoseBuffers.allocate(P_)
    pose_batch.poses.from_numpy(poses.astype(np.float32))
    fk.forward_kinematics(tables.joint_table, tables.joint_fixed, *pose_batch)
    params = np.asarray(settings.params(1.0))
    params_nd = ti.ndarray(ti.f32, params.shape)
    params_nd.from_numpy(params)
    reduce_kernel(tables.prim_table, tables.prim_shape, views.view_from_world, views.intrinsics, raster.bin_count,
                  raster.dims, raster.depth, raster.normal, raster.prim_id, *obs, *scores, *pose_batch, params_nd, True)

    planes = wrist_planes(model, poses, cams, settings.forearm_margin_mm) if forearm_cut else None
    E_ref, sums_ref = objective_ref(prim, normal, depth, skin, dist, poses, settings, obs_depth=obs_depth, cameras=cams,
                                    planes=planes)
    parts_ref = part_sums_ref(prim, normal, depth, skin, dist, model.primitive_part, settings, obs_depth, cams,
                              planes)
    observed = skin[1].sum()
    if forearm_cut:  # the cut removed some of view 1's observed hand, and not the same for every pose
        assert sums_ref[:, 1, 7].min() < observed - 20 and sums_ref[:, 1, 7].min() > 0.3 * observed
        assert len(set(sums_ref[:, 1, 7])) > 1 and np.all(sums_ref[:, 0, 7] == skin[0].sum())
    else:
        assert np.all(sums_ref[:, 1, 7] == observed)
    assert sums_ref[:, 0, 2].min() > 0 and (prim >= 0).sum() > 300  # edges and silhouettes were there
    # a depth view takes edge sums only when its D keeps the edge term
    assert (sums_ref[:, 1, 2].min() > 0) == (depth_view_edges > 0)
    assert sums_ref[:, 1, 6].min() > 50 and np.all(sums_ref[:, 0, 4:7] == 0)  # depth counted in view 1 only
    np.testing.assert_allclose(scores.sums.to_numpy(), sums_ref, rtol=1e-4, atol=2e-2)
    np.testing.assert_allclose(scores.part_sums.to_numpy(), parts_ref, rtol=1e-4, atol=2e-2)
    np.testing.assert_allclose(scores.E.to_numpy(), E_ref, rtol=1e-4)
