"""Slow, obvious numpy versions of the rendered-edge rule and of Eq. 3-5."""
import math

import numpy as np

from taichand.objective import ABDUCTION_INDEX


def rendered_edges(prim, normal, depth, settings):
    """prim (H, W) int, normal (H, W, 3), depth (H, W) -> (H, W) uint8 edge map."""
    H, W = prim.shape
    cos_t = math.cos(math.radians(settings.edge_angle_deg))
    out = np.zeros((H, W), np.uint8)
    for i in range(H):
        for j in range(W):
            k = prim[i, j]
            if k < 0:
                continue
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                ni, nj = i + di, j + dj
                if not (0 <= ni < H and 0 <= nj < W):
                    continue
                kn = prim[ni, nj]
                if kn < 0:
                    out[i, j] = 1
                elif kn != k and (np.dot(normal[i, j], normal[ni, nj]) < np.float32(cos_t)
                                  or abs(depth[i, j] - depth[ni, nj]) > settings.edge_depth_mm):
                    out[i, j] = 1
    return out


def kc(poses):
    abd = np.asarray(poses, np.float64)[..., list(ABDUCTION_INDEX)]
    phi = abd[..., :-1] - abd[..., 1:]
    return np.where(phi < 0, -phi, 0.0).sum(axis=-1)


def view_distance(obs_skin_sum, rs, xor, re, ch, settings):
    """Eq. 4 for one view from its sums (no rendered edge where skin is seen: the clamp as mean)."""
    return xor / (obs_skin_sum + rs + settings.eps) + settings.lam * chamfer_mean(obs_skin_sum, re, ch, settings)


def chamfer_mean(obs_skin_sum, re, ch, settings):
    if re == 0 and obs_skin_sum > 0:
        return settings.dist_clamp
    return ch / (re + settings.eps)


def rendered_z(depth, camera):
    """Depth along each pixel's ray (H, W) -> z along the optical axis, for a pinhole ``camera``
    whose integer pixel coordinates are pixel centres."""
    H, W = depth.shape
    K = camera.K
    x = (np.arange(W) - K[0, 2]) / K[0, 0]
    y = (np.arange(H) - K[1, 2]) / K[1, 1]
    return depth / np.sqrt(1.0 + x[None, :] ** 2 + y[:, None] ** 2)


def depth_view_distance(o_m, o_z, r_m, r_z, re_sum, ch_sum, settings):
    """BMVC 2011's D of one depth view from whole maps, pixel by pixel: the clamped depth
    difference over the pixels with a measurement that are hand in either map (an unrendered
    pixel's difference is the clamp), lam_d (1 - Dice) of the masks, the edge term if kept."""
    e = settings.eps
    valid = o_z > 0
    either = (o_m | r_m)
    diff = np.where(r_m, np.minimum(np.abs(o_z - r_z), settings.depth_clamp_mm), settings.depth_clamp_mm)
    depth_term = diff[valid & either].sum() / ((valid & either).sum() + e)
    both = (o_m & r_m).sum()
    dice = 1.0 - 2.0 * both / (both + either.sum() + e)
    out = depth_term + settings.lam_d * dice
    if settings.depth_view_edges > 0:
        out += settings.depth_view_edges * settings.lam * chamfer_mean(o_m.sum(), re_sum, ch_sum, settings)
    return out


def _pixel_sums(prim, normal, depth, os_, od, oz, camera, settings):
    """Per-pixel contributions (H, W, 7) of one tile to the kernels' sums."""
    rs = prim >= 0
    re = rendered_edges(prim, normal, depth, settings).astype(np.float64) * rs
    if oz is not None and settings.depth_view_edges == 0:
        re[:] = 0.0  # a depth view without the edge term takes no edge sums
    out = np.zeros(prim.shape + (7,))
    out[..., 0] = rs
    out[..., 1] = np.where(rs, 1.0 - 2.0 * os_, 0.0)
    out[..., 2] = re
    out[..., 3] = od * re
    if oz is not None:
        m = rs & (oz > 0)
        out[..., 4] = np.where(m, np.minimum(np.abs(oz - rendered_z(depth, camera)), settings.depth_clamp_mm), 0.0)
        out[..., 5] = np.where(m, os_, 0.0)
        out[..., 6] = m
    return out


def objective(prim, normal, depth, obs_skin, obs_dist, poses, settings, view_weight=None, obs_depth=None, cameras=None):
    """Atlas (P, V, H, W ...) + observation tiles (V, H, W) -> E (P,), sums (P, V, 7).

    obs_depth: None (colour only) or (V, H, W) mm, 0 = no measurement, NaN everywhere in a view
    without depth; ``cameras`` the V tile cameras (for z along the optical axis)."""
    P, V = prim.shape[:2]
    w = np.ones(V) if view_weight is None else np.asarray(view_weight, np.float64)
    os_ = (obs_skin > 0.5).astype(np.float64)
    od = np.minimum(obs_dist, settings.dist_clamp).astype(np.float64)
    sums = np.zeros((P, V, 7))
    E = np.zeros(P)
    for p in range(P):
        for v in range(V):
            oz = None
            if obs_depth is not None and not np.isnan(obs_depth[v]).all():
                oz = np.asarray(obs_depth[v], np.float64)
            px = _pixel_sums(prim[p, v], normal[p, v], depth[p, v], os_[v], od[v], oz,
                             None if cameras is None else cameras[v], settings)
            rs = prim[p, v] >= 0
            sums[p, v] = px.reshape(-1, 7).sum(axis=0)
            sums[p, v, 1] = np.logical_xor(rs, os_[v] > 0).sum()
            if oz is None:
                E[p] += w[v] * view_distance(os_[v].sum(), *sums[p, v, :4], settings)
            else:
                E[p] += w[v] * depth_view_distance(os_[v] > 0, oz, rs, rendered_z(depth[p, v], cameras[v]),
                                                   sums[p, v, 2], sums[p, v, 3], settings)
        E[p] += settings.lam_k * kc(poses[p])
    return E, sums


def part_sums(prim, normal, depth, obs_skin, obs_dist, part_of, settings, obs_depth=None, cameras=None):
    """Atlas (P, V, H, W ...) -> (P, V, 6, 7) sums by the hand part of the primitive at each pixel:
    r_s, sum over r_s of (1 - 2 o_s), r_e, o_d * r_e, and the depth sums (see :func:`objective`)."""
    P, V = prim.shape[:2]
    os_ = (obs_skin > 0.5).astype(np.float64)
    od = np.minimum(obs_dist, settings.dist_clamp).astype(np.float64)
    out = np.zeros((P, V, 6, 7))
    for p in range(P):
        for v in range(V):
            oz = None
            if obs_depth is not None and not np.isnan(obs_depth[v]).all():
                oz = np.asarray(obs_depth[v], np.float64)
            px = _pixel_sums(prim[p, v], normal[p, v], depth[p, v], os_[v], od[v], oz,
                             None if cameras is None else cameras[v], settings)
            for i, j in zip(*np.nonzero(prim[p, v] >= 0)):
                out[p, v, part_of[prim[p, v, i, j]]] += px[i, j]
    return out
