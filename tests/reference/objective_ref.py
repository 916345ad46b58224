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
    chamfer = ch / (re + settings.eps)
    if re == 0 and obs_skin_sum > 0:
        chamfer = settings.dist_clamp
    return xor / (obs_skin_sum + rs + settings.eps) + settings.lam * chamfer


def objective(prim, normal, depth, obs_skin, obs_dist, poses, settings, view_weight=None):
    """Atlas (P, V, H, W ...) + observation tiles (V, H, W) -> E (P,), sums (P, V, 4)."""
    P, V = prim.shape[:2]
    w = np.ones(V) if view_weight is None else np.asarray(view_weight, np.float64)
    os_ = (obs_skin > 0.5).astype(np.float64)
    od = np.minimum(obs_dist, settings.dist_clamp).astype(np.float64)
    sums = np.zeros((P, V, 4))
    E = np.zeros(P)
    for p in range(P):
        for v in range(V):
            rs = (prim[p, v] >= 0).astype(np.float64)
            re = rendered_edges(prim[p, v], normal[p, v], depth[p, v], settings).astype(np.float64)
            sums[p, v] = [rs.sum(), np.logical_xor(rs > 0, os_[v] > 0).sum(), re.sum(), (od[v] * re).sum()]
            E[p] += w[v] * view_distance(os_[v].sum(), *sums[p, v], settings)
        E[p] += settings.lam_k * kc(poses[p])
    return E, sums


def part_sums(prim, normal, depth, obs_skin, obs_dist, part_of, settings):
    """Atlas (P, V, H, W ...) -> (P, V, 6, 4) sums by the hand part of the primitive at each pixel:
    r_s, sum over r_s of (1 - 2 o_s), r_e, o_d * r_e."""
    P, V = prim.shape[:2]
    os_ = (obs_skin > 0.5).astype(np.float64)
    od = np.minimum(obs_dist, settings.dist_clamp).astype(np.float64)
    out = np.zeros((P, V, 6, 4))
    for p in range(P):
        for v in range(V):
            re = rendered_edges(prim[p, v], normal[p, v], depth[p, v], settings)
            for i, j in zip(*np.nonzero(prim[p, v] >= 0)):
                g = part_of[prim[p, v, i, j]]
                out[p, v, g] += [1.0, 1.0 - 2.0 * os_[v, i, j], re[i, j], od[v, i, j] * re[i, j]]
    return out
