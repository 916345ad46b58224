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
