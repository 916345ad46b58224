"""Slow reference for taichand.capsules' ray cast: march each ray in small steps and stop at the
first sample within the capsule (distance to its segment <= radius)."""
import numpy as np


def segment_distance(points, a, b):
    """(M, 3) points -> (M,) distance to the segment a-b and (M, 3) the closest points on it."""
    ba = b - a
    u = np.clip(((points - a) @ ba) / (ba @ ba), 0.0, 1.0)
    closest = a + u[:, None] * ba
    return np.linalg.norm(points - closest, axis=1), closest


def march_capsule(origin, dirs, a, b, r, t_max, step=0.02):
    """(M, 3) unit rays from origin -> (M,) first distance along the ray inside the capsule, to
    within ``step`` (inf: none before t_max), and (M, 3) the outward normals there (0: none)."""
    t_hit = np.full(len(dirs), np.inf)
    normals = np.zeros((len(dirs), 3))
    for m, d in enumerate(dirs):
        ts = np.arange(0.0, t_max, step)
        dist, closest = segment_distance(origin + ts[:, None] * d, a, b)
        inside = np.flatnonzero(dist <= r)
        if len(inside):
            k = inside[0]
            t_hit[m] = ts[k]
            p = origin + ts[k] * d
            n = p - closest[k]
            normals[m] = n / np.linalg.norm(n)
    return t_hit, normals
