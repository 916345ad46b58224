"""Plain numpy canonical PSO with the same equations (Eq. 6-7, bounds rule) as taichand.pso."""
import numpy as np


def minimize(f, lower, upper, particles, generations, seed, c1=2.8, c2=1.3):
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    psi = c1 + c2
    K = 2.0 / abs(2.0 - psi - np.sqrt(psi * psi - 4 * psi))
    x = lo + rng.uniform(0, 1, (particles, lo.size)) * (hi - lo)
    v = np.zeros_like(x)
    pbest, pscore = x.copy(), np.full(particles, np.inf)
    g, gscore = x[0].copy(), np.inf
    for gen in range(generations):
        s = f(x)
        better = s < pscore
        pbest[better], pscore[better] = x[better], s[better]
        if pscore.min() < gscore:
            gscore, g = pscore.min(), pbest[np.argmin(pscore)].copy()
        if gen == generations - 1:
            break
        r1, r2 = rng.uniform(size=x.shape), rng.uniform(size=x.shape)
        v = K * (v + c1 * r1 * (pbest - x) + c2 * r2 * (g - x))
        nx = x + v
        out = (nx < lo) | (nx > hi)
        v[out] = 0.0
        x = np.where(out, x, nx)
    return g, gscore


# ----------------------------------------------------------------------------- the same random stream
def _mix(x):
    """lowbias32 on uint32 arrays (taichand.pso._mix)."""
    x = np.asarray(x, np.uint32)
    x = x ^ (x >> np.uint32(16))
    x = x * np.uint32(0x7FEB352D)
    x = x ^ (x >> np.uint32(15))
    x = x * np.uint32(0x846CA68B)
    return x ^ (x >> np.uint32(16))


def uniform01(seed, a, b, c, stream):
    """taichand.pso.uniform01 in numpy: the counter-based uniform of (seed, a, b, c, stream)."""
    with np.errstate(over="ignore"):
        u = lambda v: np.asarray(v, np.int64).astype(np.uint32)  # noqa: E731 (two's complement, as ti.u32(i32))
        inner = _mix(u(c) * np.uint32(0xC2B2AE3D) + u(stream))
        mid = _mix(u(b) * np.uint32(0x85EBCA77) + inner)
        h = _mix(np.uint32(seed) ^ _mix(u(a) * np.uint32(0x9E3779B1) + mid))
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def minimize_same_stream(f, lower, upper, particles, generations, seed, c1=2.8, c2=1.3):
    """taichand.pso.minimize step for step in float32, with its random stream: the same swarm.

    Returns (best x, best score, history of the best score, positions after each generation)."""
    f32 = np.float32
    lo, hi = np.asarray(lower, f32), np.asarray(upper, f32)
    psi = c1 + c2
    K = f32(2.0 / abs(2.0 - psi - np.sqrt(psi * psi - 4 * psi)))
    c1, c2 = f32(c1), f32(c2)
    p, d = np.meshgrid(np.arange(particles), np.arange(lo.size), indexing="ij")
    x = lo + uniform01(seed, 0, p, d, 7) * (hi - lo)
    v = np.zeros_like(x)
    pbest, pscore = x.copy(), np.full(particles, f32(3.0e38), f32)
    g, gscore = np.zeros_like(lo), f32(3.0e38)
    history, trail = [], []
    for gen in range(generations):
        s = np.asarray(f(x.astype(np.float64)), f32)
        better = s < pscore
        pbest[better], pscore[better] = x[better], s[better]
        arg = int(np.argmin(pscore))  # first of the minima, as the kernel's strict-< scan
        if pscore[arg] < gscore:
            gscore, g = pscore[arg], pbest[arg].copy()
        history.append(gscore)
        if gen == generations - 1:
            break
        r1, r2 = uniform01(seed, gen + 1, p, d, 1), uniform01(seed, gen + 1, p, d, 2)
        v = K * (v + c1 * r1 * (pbest - x) + c2 * r2 * (g - x))
        nx = x + v
        out = (nx < lo) | (nx > hi)
        v[out] = f32(0.0)
        x = np.where(out, x, nx)
        trail.append(x.copy())
    return g, gscore, np.array(history), trail
