"""Slow, obvious numpy version of the greedy finger recombination (taichand/recombine.py)."""
import numpy as np

from taichand.recombine import PART_PARAMS

from .objective_ref import kc, view_distance


def approx_E(total, obs_skin_sum, weights, pose, settings):
    """E of combined sums total (V, 4) (XOR sum without sum o_s) and a pose's abductions."""
    e = 0.0
    for v in range(len(weights)):
        rs, xo, re, ch = total[v]
        e += weights[v] * view_distance(obs_skin_sum[v], rs, obs_skin_sum[v] + xo, round(re), ch, settings)
    return e + settings.lam_k * kc(pose)


def propose(x, E, part_sums, obs_skin_sum, weights, settings):
    """x (P, D), E (P,), part_sums (P, V, 6, 4) -> proposal (D,), choice (6,), predicted E.

    Start from the best particle; for each finger in turn take the particle whose finger sums
    (and angles) give the lowest approximate E of the combination so far."""
    b = int(np.argmin(E))
    choice = [b] * 6
    prop = x[b].copy()
    total = part_sums[b].sum(axis=1)
    value = approx_E(total, obs_skin_sum, weights, prop, settings)
    for g in range(1, 6):
        lo, hi = PART_PARAMS[g]
        arg = choice[g]
        for q in range(len(x)):
            cand = prop.copy()
            cand[lo:hi] = x[q, lo:hi]
            e = approx_E(total - part_sums[choice[g], :, g] + part_sums[q, :, g], obs_skin_sum, weights, cand, settings)
            if e < value:
                value, arg = e, q
        if arg != choice[g]:
            total = total - part_sums[choice[g], :, g] + part_sums[arg, :, g]
            prop[lo:hi] = x[arg, lo:hi]
            choice[g] = arg
    return prop, np.array(choice), value
