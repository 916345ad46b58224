"""Tiled batch ray caster vs the numpy reference, analytic scenes, culling, clipping, backends."""
import numpy as np
import pytest

import taichand
from taichand.camera import Camera, CameraRig
from taichand.hand import CYLINDER, SPHERE, shape_matrix, translation, NUM_PRIMITIVES
from taichand.render import TileRenderer

from .conftest import sample_poses, tile_cameras
from .reference.render_ref import front_pixels, render_batch, render_tile


def boundary_band(prim):
    """Pixels whose 3x3 neighbourhood holds more than one primitive id (incl. background)."""
    pad = np.pad(prim, [(0, 0)] * (prim.ndim - 2) + [(1, 1), (1, 1)], mode="edge")
    H, W = prim.shape[-2:]
    band = np.zeros(prim.shape, bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            band |= pad[..., 1 + di:1 + di + H, 1 + dj:1 + dj + W] != prim
    return band


def posed_renderer(model, seed, n, views, tile, sigma_scale):
    """A renderer with ``n`` random poses and ``views`` ring cameras zoomed on the first pose."""
    poses = sample_poses(np.random.default_rng(seed), n, sigma_scale=sigma_scale)
    rig = CameraRig.ring(views, width=320, height=240)
    r = TileRenderer(model, n, views, tile)
    r.set_views(tile_cameras(model, poses[0], rig, tile))
    r.set_poses(poses)
    return r


@pytest.fixture(scope="module")
def scene(model):
    rng = np.random.default_rng(7)
    poses = sample_poses(rng, 3, sigma_scale=2.0)
    rig = CameraRig.ring(3, width=320, height=240)
    cams = tile_cameras(model, poses[0], rig, 32)
    return poses, cams


def test_matches_reference(arch, model, scene):
    poses, cams = scene
    r = TileRenderer(model, len(poses), len(cams), 32)
    r.set_views(cams)
    r.set_poses(poses)
    r.render()
    out = r.to_numpy()
    depth, normal, prim = render_batch(model, poses, cams)
    assert (prim >= 0).sum() > 500  # the scene is not empty
    away = ~boundary_band(prim)
    assert np.array_equal(out.primitive[away], prim[away])
    assert np.array_equal(out.silhouette[away], (prim >= 0)[away])
    both = away & (prim >= 0)
    assert np.allclose(out.depth[both], depth[both], rtol=1e-3)
    assert np.abs(out.normal[both] - normal[both]).max() < 1e-3
    # Disagreements are confined to the band and rare.
    assert (out.primitive != prim).mean() < 0.02


def test_front_pixels_count_the_first_poses_visible_primitives(arch, model):
    """TileRenderer.front_pixels against counting the read-back primitive ids of pose 0; other
    poses do not count (pose 1 is moved so its tiles differ)."""
    r = posed_renderer(model, 3, 2, 3, 32, 1.0)
    r.render()
    prim = r.to_numpy().primitive
    assert not np.array_equal(prim[0], prim[1])
    counts = r.front_pixels()
    assert counts.shape == (3, NUM_PRIMITIVES) and counts.sum() > 300
    assert np.array_equal(counts, front_pixels(prim, NUM_PRIMITIVES))


def _single_primitive_scene(r, kind, C, z):
    """One primitive at the world origin in front of a camera at (0, 0, -z); the other 35 lie behind it."""
    kinds = np.full(NUM_PRIMITIVES, SPHERE)
    shapes = np.stack([translation([0, 0, -z - 500]) @ shape_matrix(1, 1, 1)] * NUM_PRIMITIVES)
    kinds[0], shapes[0] = kind, C
    r.kin.set_primitives(kinds, shapes)
    r.set_poses(taichand.pose.rest_pose()[None])
    r.render()
    return r.to_numpy()


def test_sphere_closed_form(arch, model):
    S, f, z, rad = 96, 200.0, 400.0, 40.0
    cam = Camera("c", S, S, [[f, 0, (S - 1) / 2], [0, f, (S - 1) / 2], [0, 0, 1]], np.eye(3), [0, 0, z])
    r = TileRenderer(model, 1, 1, S)
    r.set_views([cam])
    out = _single_primitive_scene(r, SPHERE, shape_matrix(rad, rad, rad), z)
    rho = f * rad / np.sqrt(z * z - rad * rad)
    area = out.silhouette[0, 0].sum()
    assert abs(area - np.pi * rho * rho) < 2 * np.pi * rho  # within one perimeter of pixels
    c = (S - 1) // 2
    d = np.array([(c - (S - 1) / 2) / f, (c - (S - 1) / 2) / f, 1.0])
    d /= np.linalg.norm(d)
    centre = np.array([0, 0, z])  # sphere centre in the camera frame
    s = d @ centre - np.sqrt((d @ centre) ** 2 - centre @ centre + rad * rad)
    n = (s * d - centre) / rad  # the camera frame is the world frame here
    assert out.depth[0, 0, c, c] == pytest.approx(s, rel=1e-5)
    assert np.allclose(out.normal[0, 0, c, c], n, atol=1e-4)
    assert set(np.unique(out.primitive)) == {-1, 0}


def test_cone_radii_shrink_by_e(arch, model):
    S, f, z = 128, 1200.0, 2000.0  # far and narrow: nearly orthographic
    cam = Camera("c", S, S, [[f, 0, (S - 1) / 2], [0, f, (S - 1) / 2], [0, 0, 1]], np.eye(3), [0, 0, z])
    r = TileRenderer(model, 1, 1, S)
    r.set_views([cam])
    e, rad, length = 0.5, 40.0, 160.0
    # Axis along world +x, centred at the origin.
    C = translation([-length / 2, 0, 0]) @ np.array([[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1.0]]) @ shape_matrix(rad, rad, length, e)
    out = _single_primitive_scene(r, CYLINDER, C, z)
    sil = out.silhouette[0, 0]
    cols = np.where(sil.any(axis=0))[0]
    w_base = sil[:, cols[0] + 2].sum()
    w_top = sil[:, cols[-1] - 2].sum()
    assert w_base > 0 and w_top / w_base == pytest.approx(e, abs=0.06)
    assert (cols[-1] - cols[0] + 1) == pytest.approx(f * length / z, abs=2)


def test_occluded_primitive_never_shows(arch, model):
    S, f, z = 64, 150.0, 500.0
    cam = Camera("c", S, S, [[f, 0, (S - 1) / 2], [0, f, (S - 1) / 2], [0, 0, 1]], np.eye(3), [0, 0, z])
    r = TileRenderer(model, 1, 1, S)
    r.set_views([cam])
    kinds = np.full(NUM_PRIMITIVES, SPHERE)
    shapes = np.stack([translation([0, 0, -z - 500]) @ shape_matrix(1, 1, 1)] * NUM_PRIMITIVES)
    shapes[3] = translation([0, 0, 60]) @ shape_matrix(30, 30, 30)  # behind
    shapes[7] = translation([0, 0, -60]) @ shape_matrix(40, 40, 40)  # in front, larger on screen
    r.kin.set_primitives(kinds, shapes)
    r.set_poses(taichand.pose.rest_pose()[None])
    r.render()
    out = r.to_numpy()
    assert (out.primitive == 7).sum() > 100
    assert not np.any(out.primitive == 3)


def test_culled_equals_unculled_bitwise(arch, model):
    r = posed_renderer(model, seed=3, n=6, views=4, tile=48, sigma_scale=4.0)
    r.render(cull=False)
    b = r.to_numpy()
    assert b.silhouette.sum() > 1000
    for schedule in ("bins", "pixels"):
        r.render(cull=True, schedule=schedule)
        a = r.to_numpy()
        assert np.array_equal(a.primitive, b.primitive), schedule
        assert np.array_equal(a.depth.view(np.uint32), b.depth.view(np.uint32)), schedule
        assert np.array_equal(a.normal.view(np.uint32), b.normal.view(np.uint32)), schedule


def test_tiles_do_not_bleed(arch, model):
    rng = np.random.default_rng(4)
    poses = sample_poses(rng, 2, sigma_scale=0.0)
    poses[1, :3] += [0, 0, 5000]  # far out of every view
    rig = CameraRig.ring(2, width=320, height=240)
    r = TileRenderer(model, 2, 2, 32)
    r.set_views(tile_cameras(model, poses[0], rig, 32))
    r.set_poses(poses)
    r.render()
    out = r.to_numpy()
    assert out.silhouette[0].sum() > 200
    assert out.silhouette[1].sum() == 0


def test_full_frame_same_path(arch, model):
    """A full-frame render is one large tile; it matches the reference too."""
    rng = np.random.default_rng(5)
    pose = sample_poses(rng, 1)
    cam = Camera.look_at("c", [0, -450, 300], [0, 0, 0], 80, 60, 45)
    r = TileRenderer(model, 1, 1, 60, 80)
    r.set_views([cam])
    r.set_poses(pose)
    r.render()
    out = r.to_numpy()
    _, _, prim = render_tile(model.primitive_kind, model.primitive_transforms(pose[0]), cam, model.primitive_capped)
    away = ~boundary_band(prim)
    assert out.silhouette.sum() > 100 and np.array_equal(out.primitive[0, 0][away], prim[away])


def test_bad_views(cpu, model):
    r = TileRenderer(model, 1, 2, 32)
    with pytest.raises(ValueError, match="expected 2 cameras"):
        r.set_views([Camera.look_at("a", [0, -500, 0], [0, 0, 0], 32, 32)])
    with pytest.raises(ValueError, match="tiles are 32x32"):
        r.set_views([Camera.look_at(n, [0, -500, 0], [0, 0, 0], 64, 32) for n in "ab"])


def test_backends_agree(model):
    """Same scene on cpu and vulkan: identical ids away from boundaries, depths within float tolerance."""
    rng = np.random.default_rng(9)
    poses = sample_poses(rng, 2)
    rig = CameraRig.ring(2, width=320, height=240)
    cams = tile_cameras(model, poses[0], rig, 32)
    outs = {}
    for arch in ("cpu", "vulkan"):
        try:
            taichand.init(arch)
        except taichand.BackendUnavailable as e:
            pytest.skip(f"{arch} backend unavailable here: {e}")
        r = TileRenderer(model, 2, 2, 32)
        r.set_views(cams)
        r.set_poses(poses)
        r.render()
        outs[arch] = r.to_numpy()
    a, b = outs["cpu"], outs["vulkan"]
    away = ~boundary_band(a.primitive)
    assert np.array_equal(a.primitive[away], b.primitive[away])
    both = away & a.silhouette
    assert np.allclose(a.depth[both], b.depth[both], rtol=1e-4)


def test_open_caps_render_like_closed_caps(arch, model):
    """The model's open cylinder ends are hidden inside joint spheres / palm caps: closing every
    cap changes no pixel's primitive and no depth beyond float noise."""
    r = posed_renderer(model, seed=8, n=4, views=3, tile=48, sigma_scale=3.0)
    r.render()
    a = r.to_numpy()
    r.kin.set_primitives(model.primitive_kind, model.primitive_shape, model.primitive_joint, capped=np.ones(36))
    r.render()
    b = r.to_numpy()
    assert a.silhouette.sum() > 1000
    assert (a.primitive != b.primitive).mean() < 1e-4
    both = a.silhouette & b.silhouette
    assert np.allclose(a.depth[both], b.depth[both], rtol=1e-5)


def test_screen_boxes_are_tight_and_conservative(cpu, model):
    """Every covered pixel lies inside its primitive's box, and the boxes are far tighter than the tile."""
    r = posed_renderer(model, seed=12, n=4, views=4, tile=64, sigma_scale=3.0)
    r.render(cull=False)
    prim = r.to_numpy().primitive
    rect = r.raster.rect.to_numpy()
    ii, jj = np.meshgrid(np.arange(64), np.arange(64), indexing="ij")
    for p in range(4):
        for v in range(4):
            for k in np.unique(prim[p, v]):
                if k < 0:
                    continue
                m = prim[p, v] == k
                i0, i1, j0, j1 = rect[p, v, k]
                assert ii[m].min() >= i0 and ii[m].max() <= i1 and jj[m].min() >= j0 and jj[m].max() <= j1
    area = np.clip(rect[..., 1] - rect[..., 0] + 1, 0, None) * np.clip(rect[..., 3] - rect[..., 2] + 1, 0, None)
    assert area.mean() < 0.1 * 64 * 64


def test_default_schedule_follows_taichis_own_arch(arch, monkeypatch):
    """A program that calls ti.init itself (taichand.backend never told) still gets the bins
    schedule on the CPU and the pixel schedule on a GPU backend."""
    from taichand import backend
    from taichand.render import default_schedule

    monkeypatch.setattr(backend, "_current", None)
    assert default_schedule() == ("bins" if arch == "cpu" else "pixels")


@pytest.mark.parametrize("b_rigid", [True, False])
def test_rigid_products_equal_full_products_bit_for_bit(arch, b_rigid):
    """The set-up's products that skip a rigid factor's known zeros and ones (fk.rigid_product,
    fk.times_rigid) give the full 4x4 products' values bit for bit (up to a zero's sign), on
    random rigid and projective factors."""
    import taichi as ti

    from taichand.fk import rigid_product, times_rigid

    rng = np.random.default_rng(4)
    n = 64

    def rigid(k):
        q, _ = np.linalg.qr(rng.normal(size=(k, 3, 3)))
        m = np.zeros((k, 4, 4), np.float32)
        m[:, :3, :3], m[:, :3, 3], m[:, 3, 3] = q, rng.normal(0, 100, (k, 3)), 1.0
        return m

    A = rigid(n)
    B = rigid(n) if b_rigid else rng.normal(size=(n, 4, 4)).astype(np.float32)
    mats = ti.types.ndarray(dtype=ti.math.mat4, ndim=1)

    @ti.kernel
    def products(a: mats, b: mats, fast: mats, full: mats, fast_r: mats, full_r: mats):
        for i in range(a.shape[0]):
            fast[i] = rigid_product(a[i], b[i], b_rigid)
            full[i] = a[i] @ b[i]
            fast_r[i] = times_rigid(b[i], a[i])
            full_r[i] = b[i] @ a[i]

    arrays = [ti.ndarray(ti.math.mat4, (n,)) for _ in range(6)]
    arrays[0].from_numpy(A)
    arrays[1].from_numpy(B)
    products(*arrays)
    fast, full, fast_r, full_r = (a.to_numpy() for a in arrays[2:])
    for got, want in ((fast, full), (fast_r, full_r)):
        assert np.array_equal(got, want)  # equal values; bits too, but a zero's sign may differ
        nonzero = want != 0
        assert np.array_equal(got[nonzero].view(np.uint32), want[nonzero].view(np.uint32))
    np.testing.assert_allclose(full, A @ B, rtol=1e-5, atol=1e-3)  # and both are the product
