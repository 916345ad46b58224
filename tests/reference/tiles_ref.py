"""Slow, obvious numpy version of the observation tiles (taichand.tiles.TileSampler)."""
import numpy as np

OUTSIDE_DISTANCE = 1e6


def distance_map(edges):
    """(H, W) 0/1 -> (H, W) exact distance (pixels) to the nearest edge pixel, by brute force over
    all edge pixels; OUTSIDE_DISTANCE where the map has none."""
    H, W = edges.shape
    ey, ex = np.nonzero(edges)
    if len(ey) == 0:
        return np.full((H, W), OUTSIDE_DISTANCE)
    yy, xx = np.mgrid[0:H, 0:W]
    yy, xx = yy.ravel(), xx.ravel()
    best = np.full(H * W, np.inf)
    for k in range(0, len(ey), 256):
        d2 = (yy[:, None] - ey[None, k:k + 256]) ** 2 + (xx[:, None] - ex[None, k:k + 256]) ** 2
        best = np.minimum(best, d2.min(axis=1))
    return np.sqrt(best).reshape(H, W)


def bilinear(image, x, y, outside):
    """Sample (H, W) at float pixel (x, y) (pixel centres at integers); ``outside`` beyond it."""
    H, W = image.shape
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - x0, y - y0

    def at(xx, yy):
        return image[yy, xx] if 0 <= xx < W and 0 <= yy < H else outside

    return ((1 - fy) * ((1 - fx) * at(x0, y0) + fx * at(x0 + 1, y0))
            + fy * ((1 - fx) * at(x0, y0 + 1) + fx * at(x0 + 1, y0 + 1)))


def tiles(skin, edges, box, tile, clamp, dist=None):
    """One view's (tile, tile) skin 0/1 and clamped distance (tile pixels) tiles of box
    (x0, y0, size): tile pixel (i, j) samples the frame at ((j + 0.5) size / tile + x0 - 0.5,
    (i + 0.5) size / tile + y0 - 0.5); skin >= 0.5 is skin. ``dist``: the whole frame's distance
    map, when already computed."""
    x0, y0, size = box
    d = distance_map(edges) if dist is None else dist
    s_tile = np.zeros((tile, tile), np.float32)
    d_tile = np.zeros((tile, tile), np.float32)
    skin = np.asarray(skin, np.float64)
    for i in range(tile):
        for j in range(tile):
            x = (j + 0.5) * size / tile + x0 - 0.5
            y = (i + 0.5) * size / tile + y0 - 0.5
            s_tile[i, j] = 1.0 if bilinear(skin, x, y, 0.0) >= 0.5 else 0.0
            d_tile[i, j] = min(bilinear(d, x, y, OUTSIDE_DISTANCE) * tile / size, clamp)
    return s_tile, d_tile


def depth_tile(depth, box, tile):
    """One view's (tile, tile) observed depth tile: tile pixel (i, j) takes the frame pixel nearest
    to its sample point (as in :func:`tiles`), 0 outside the frame (no measurement)."""
    x0, y0, size = box
    H, W = depth.shape
    out = np.zeros((tile, tile), np.float32)
    for i in range(tile):
        for j in range(tile):
            x = (j + 0.5) * size / tile + x0 - 0.5
            y = (i + 0.5) * size / tile + y0 - 0.5
            xi, yi = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
            if 0 <= xi < W and 0 <= yi < H:
                out[i, j] = depth[yi, xi]
    return out
