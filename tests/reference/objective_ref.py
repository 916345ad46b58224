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


def wrist_planes(model, poses, cameras, margin_mm):
    """(P, V) wrist planes (a (3,), c) of ObjectiveSettings.forearm_cut in each camera's frame:
    a the palm's long axis (the root frame's +y), c = a . wrist keypoint - margin."""
    M = model.joint_transforms(poses)
    wrist = model.keypoints(poses, M)[:, 0]
    out = []
    for p in range(len(poses)):
        row = []
        for cam in cameras:
            a = cam.R @ M[p, 0, :3, 1]
            w = cam.R @ wrist[p] + cam.t
            row.append((a, float(a @ w) - margin_mm))
        out.append(row)
    return out


def hand_bins(obs_skin, obs_depth, bin_size=8):
    """(V, H, W) observation tiles -> (V, BY, BX, 4): per bin the observed hand pixels without
    and with a measurement, and the least and greatest measured z (1e30 / 0 when none)."""
    V, H, W = obs_skin.shape
    BY, BX = -(-H // bin_size), -(-W // bin_size)
    out = np.zeros((V, BY, BX, 4))
    for v in range(V):
        for by in range(BY):
            for bx in range(BX):
                s = obs_skin[v, by * bin_size:(by + 1) * bin_size, bx * bin_size:(bx + 1) * bin_size] > 0.5
                z = obs_depth[v, by * bin_size:(by + 1) * bin_size, bx * bin_size:(bx + 1) * bin_size]
                zs = z[s & (z > 0)]
                out[v, by, bx] = ((s & ~(z > 0)).sum(), len(zs), zs.min() if len(zs) else 1e30,
                                  zs.max() if len(zs) else 0.0)
    return out


def forearm_cut(os_, oz, camera, plane):
    """The observed hand o_s (H, W) less the pixels whose measured point (oz > 0, mm of z)
    lies behind ``plane`` (a, c): a . point < c."""
    H, W = os_.shape
    K = camera.K
    x = (np.arange(W) - K[0, 2]) / K[0, 0]
    y = (np.arange(H) - K[1, 2]) / K[1, 1]
    a, c = plane
    along = oz * (a[0] * x[None, :] + a[1] * y[:, None] + a[2])
    return np.where((oz > 0) & (along < c), 0.0, os_)


def seen(prim, depth, oz, camera, settings, arm=None):
    """(H, W) the rendered pixels of one tile that count: all of them, except in a depth view
    with ObjectiveSettings.occlusion_margin_mm > 0 those whose observed point the pose takes for
    forearm (``arm``: observed hand the forearm cut removed) and that lie more than the margin
    nearer than the rendered z (hidden by the arm)."""
    rs = prim >= 0
    m = settings.occlusion_margin_mm
    if oz is None or arm is None or m <= 0:
        return rs
    return rs & ~(arm & (oz < rendered_z(depth, camera) - m))


def _pixel_sums(prim, normal, depth, os_, od, oz, camera, settings, arm=None):
    """Per-pixel contributions (H, W, 9) of one tile to the kernels' sums (the observed sums,
    the last two, are per tile: 0 here); a pixel that is not :func:`seen` adds nothing."""
    rs = seen(prim, depth, oz, camera, settings, arm)
    re = rendered_edges(prim, normal, depth, settings).astype(np.float64) * rs
    if oz is not None and settings.depth_view_edges == 0:
        re[:] = 0.0  # a depth view without the edge term takes no edge sums
    out = np.zeros(prim.shape + (9,))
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


def _observed(os_, obs_depth, v, cameras, planes, p):
    """View v's observed hand (H, W) as pose p sees it, its depth tile (None without depth) and
    the observed hand that pose p takes for forearm (None without the cut)."""
    oz = arm = None
    o = os_[v]
    if obs_depth is not None and not np.isnan(obs_depth[v]).all():
        oz = np.asarray(obs_depth[v], np.float64)
        if planes is not None:
            o = forearm_cut(o, oz, cameras[v], planes[p][v])
            arm = (os_[v] > 0) & (o == 0)
    return o, oz, arm


def objective(prim, normal, depth, obs_skin, obs_dist, poses, settings, view_weight=None, obs_depth=None, cameras=None,
              planes=None, prior=None):
    """Atlas (P, V, H, W ...) + observation tiles (V, H, W) -> E (P,), sums (P, V, 9).

    obs_depth: None (colour only) or (V, H, W) mm, 0 = no measurement, NaN everywhere in a view
    without depth; ``cameras`` the V tile cameras (for z along the optical axis). ``planes``:
    :func:`wrist_planes` to cut each pose's observed hand in the depth views (forearm_cut).
    ``prior``: (finger angles (20,), weight): E gains weight x the squared distance of each
    pose's 20 finger angles from them (Objective.set_prior)."""
    P, V = prim.shape[:2]
    w = np.ones(V) if view_weight is None else np.asarray(view_weight, np.float64)
    os_ = (obs_skin > 0.5).astype(np.float64)
    od = np.minimum(obs_dist, settings.dist_clamp).astype(np.float64)
    sums = np.zeros((P, V, 9))
    E = np.zeros(P)
    for p in range(P):
        for v in range(V):
            o, oz, arm = _observed(os_, obs_depth, v, cameras, planes, p)
            px = _pixel_sums(prim[p, v], normal[p, v], depth[p, v], o, od[v], oz,
                             None if cameras is None else cameras[v], settings, arm)
            rs = px[..., 0] > 0  # the rendered pixels that count (seen)
            sums[p, v] = px.reshape(-1, 9).sum(axis=0)
            sums[p, v, 1] = np.logical_xor(rs, o > 0).sum()
            sums[p, v, 7] = o.sum()
            sums[p, v, 8] = 0.0 if oz is None else ((o > 0) & (oz > 0)).sum()
            if oz is None:
                E[p] += w[v] * view_distance(o.sum(), *sums[p, v, :4], settings)
            else:
                E[p] += w[v] * depth_view_distance(o > 0, oz, rs, rendered_z(depth[p, v], cameras[v]),
                                                   sums[p, v, 2], sums[p, v, 3], settings)
        E[p] += settings.lam_k * kc(poses[p])
        if prior is not None:
            angles, weight = prior
            E[p] += weight * float(np.sum((np.asarray(poses[p], np.float64)[7:] - np.asarray(angles, np.float64)) ** 2))
    return E, sums


def part_sums(prim, normal, depth, obs_skin, obs_dist, part_of, settings, obs_depth=None, cameras=None, planes=None):
    """Atlas (P, V, H, W ...) -> (P, V, 6, 9) sums by the hand part of the primitive at each pixel:
    r_s, sum over r_s of (1 - 2 o_s), r_e, o_d * r_e, and the depth sums (see :func:`objective`);
    the observed sums' columns 0."""
    P, V = prim.shape[:2]
    os_ = (obs_skin > 0.5).astype(np.float64)
    od = np.minimum(obs_dist, settings.dist_clamp).astype(np.float64)
    out = np.zeros((P, V, 6, 9))
    for p in range(P):
        for v in range(V):
            o, oz, arm = _observed(os_, obs_depth, v, cameras, planes, p)
            px = _pixel_sums(prim[p, v], normal[p, v], depth[p, v], o, od[v], oz,
                             None if cameras is None else cameras[v], settings, arm)
            for i, j in zip(*np.nonzero(prim[p, v] >= 0)):
                out[p, v, part_of[prim[p, v, i, j]]] += px[i, j]
    return out
