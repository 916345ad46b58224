"""Slow, obvious numpy ray caster: the reference for taichand.render.

Each pixel's world ray is mapped into every primitive's unit frame with the inverse of its 4x4
transform T (projective for cones) and intersected there with the unit sphere or the closed unit
cylinder. The nearest positive hit wins. Normals are the world gradient of the unit quadric.
"""
import numpy as np

from taichand.hand import CYLINDER

NEAR = 1.0


def pixel_rays(camera):
    """World ray origin (3,) and directions (H, W, 3) with camera-frame z = 1."""
    H, W = camera.height, camera.width
    jj, ii = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    K = camera.K
    d_cam = np.stack([(jj - K[0, 2]) / K[0, 0], (ii - K[1, 2]) / K[1, 1], np.ones_like(jj)], axis=-1)
    return camera.centre, d_cam @ camera.R  # R^T d for each pixel


def render_tile(kinds, transforms, camera, capped=None):
    """kinds (K,), transforms (K, 4, 4) unit -> world, camera -> (depth, normal, prim_id) (H, W ...).
    ``capped`` (K,): whether a cylinder's end discs are closed (default: all closed)."""
    o, d = pixel_rays(camera)
    H, W = d.shape[:2]
    best = np.full((H, W), np.inf)
    best_k = np.full((H, W), -1, dtype=np.int32)
    best_n = np.zeros((H, W, 3))
    for k, (kind, T) in enumerate(zip(kinds, transforms)):
        Ti = np.linalg.inv(T)
        A = Ti @ np.append(o, 1.0)  # L(s) = A + s B
        B = d @ Ti[:, :3].T  # (H, W, 4)
        cand = []  # (s, gradient-in-unit-frame function)
        if kind == CYLINDER:
            axes = [0, 1]
        else:
            axes = [0, 1, 2]
        qa = sum(B[..., i] ** 2 for i in axes) - B[..., 3] ** 2
        qb = sum(A[i] * B[..., i] for i in axes) - A[3] * B[..., 3]
        qc = sum(A[i] ** 2 for i in axes) - A[3] ** 2
        disc = qb * qb - qa * qc
        with np.errstate(invalid="ignore", divide="ignore"):
            sq = np.sqrt(np.where(disc >= 0, disc, np.nan))
            roots = [(-qb - sq) / qa, (-qb + sq) / qa]
        for s in roots:
            L = A + s[..., None] * B
            ok = np.isfinite(s) & (s > NEAR)
            if kind == CYLINDER:
                with np.errstate(invalid="ignore", divide="ignore"):
                    z = L[..., 2] / L[..., 3]
                ok &= (z >= 0) & (z <= 1)
                grad = np.stack([L[..., 0], L[..., 1], np.zeros_like(s), -L[..., 3]], axis=-1)
            else:
                grad = np.stack([L[..., 0], L[..., 1], L[..., 2], -L[..., 3]], axis=-1)
            cand.append((np.where(ok, s, np.inf), grad))
        if kind == CYLINDER and (capped is None or capped[k]):
            for plane in (0.0, 1.0):
                # L_z - plane * L_w = 0
                num = A[2] - plane * A[3]
                den = B[..., 2] - plane * B[..., 3]
                with np.errstate(invalid="ignore", divide="ignore"):
                    s = -num / den
                L = A + s[..., None] * B
                ok = np.isfinite(s) & (s > NEAR) & (L[..., 0] ** 2 + L[..., 1] ** 2 <= L[..., 3] ** 2)
                g = np.zeros(4)
                g[2], g[3] = 1.0, -plane
                cand.append((np.where(ok, s, np.inf), np.broadcast_to(g, L.shape)))
        for s, grad in cand:
            win = s < best
            if not np.any(win):
                continue
            n = (grad @ Ti)[..., :3]  # world gradient = Ti^T g
            n /= np.linalg.norm(n, axis=-1, keepdims=True)
            flip = np.sum(n * d, axis=-1) > 0
            n[flip] *= -1
            best = np.where(win, s, best)
            best_k = np.where(win, k, best_k)
            best_n = np.where(win[..., None], n, best_n)
    depth = best * np.linalg.norm(d, axis=-1)
    return depth, best_n, best_k


def render_batch(model, poses, cameras):
    """(P, 27) poses x V cameras -> depth (P, V, H, W), normal (..., 3), prim_id."""
    T = model.primitive_transforms(poses)
    out = [[render_tile(model.primitive_kind, T[p], c, model.primitive_capped) for c in cameras] for p in range(len(poses))]
    depth = np.array([[o[0] for o in row] for row in out])
    normal = np.array([[o[1] for o in row] for row in out])
    prim = np.array([[o[2] for o in row] for row in out])
    return depth, normal, prim


def front_pixels(prim, num_primitives):
    """(V, K): per view, how many pixels of pose 0's tile show primitive k in front; ``prim``
    (P, V, H, W) front primitive ids, -1 where empty."""
    counts = np.zeros((prim.shape[1], num_primitives), np.int64)
    for v in range(prim.shape[1]):
        for k in prim[0, v].ravel():
            if k >= 0:
                counts[v, k] += 1
    return counts
