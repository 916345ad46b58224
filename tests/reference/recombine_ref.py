"""Slow, obvious numpy version of the greedy finger recombination (taichand/recombine.py)."""
import numpy as np

from taichand.recombine import PART_PARAMS

from .objective_ref import chamfer_mean, kc, view_distance


def depth_view_distance_from_sums(o_sum, o_depth, rs, xor, re, ch, dsum, dboth, dvalid, settings):
    """BMVC 2011's D of a depth view from its sums (objective_ref.depth_view_distance per pixel)."""
    e = settings.eps
    both, either = 0.5 * (o_sum + rs - xor), 0.5 * (o_sum + rs + xor)
    unmatched = max(o_depth - dboth, 0.0)
    out = (dsum + settings.depth_clamp_mm * unmatched) / (dvalid + unmatched + e)
    out += settings.lam_d * (1.0 - 2.0 * both / (both + either + e))
    if settings.depth_view_edges > 0:
        out += settings.depth_view_edges * settings.lam * chamfer_mean(o_sum, round(re), ch, settings)
    return out


def approx_E(total, obs_skin_sum, weights, pose, settings, kinds=None, hand_depth=None):
    """E of combined sums total (V, 9 or 7) (XOR sum without sum o_s) and a pose's abductions;
    ``kinds`` (V,) 1 for a depth view, ``hand_depth`` its sum (o_m AND o_z > 0)."""
    e = 0.0
    for v in range(len(weights)):
        rs, xo, re, ch, dsum, dboth, dvalid = total[v][:7]
        if kinds is not None and kinds[v] == 1:
            e += weights[v] * depth_view_distance_from_sums(obs_skin_sum[v], hand_depth[v], rs, obs_skin_sum[v] + xo, re,
                                                            ch, dsum, dboth, dvalid, settings)
        else:
            e += weights[v] * view_distance(obs_skin_sum[v], rs, obs_skin_sum[v] + xo, round(re), ch, settings)
    return e + settings.lam_k * kc(pose)


def propose(x, E, part_sums, obs_skin_sum, weights, settings, kinds=None, hand_depth=None):
    """x (P, D), E (P,), part_sums (P, V, 6, 9) -> proposal (D,), choice (6,), predicted E.

    Start from the best particle; for each finger in turn take the particle whose finger sums
    (and angles) give the lowest approximate E of the combination so far. ``obs_skin_sum`` and
    ``hand_depth``: per view (V,), or per particle and view (P, V) when each particle sees its
    own observed hand (the forearm cut): the best particle's are used, its palm is kept."""
    b = int(np.argmin(E))
    if np.ndim(obs_skin_sum) == 2:
        obs_skin_sum = obs_skin_sum[b]
        hand_depth = None if hand_depth is None else np.asarray(hand_depth)[b]
    choice = [b] * 6
    prop = x[b].copy()
    total = part_sums[b].sum(axis=1)
    value = approx_E(total, obs_skin_sum, weights, prop, settings, kinds, hand_depth)
    for g in range(1, 6):
        lo, hi = PART_PARAMS[g]
        arg = choice[g]
        for q in range(len(x)):
            cand = prop.copy()
            cand[lo:hi] = x[q, lo:hi]
            e = approx_E(total - part_sums[choice[g], :, g] + part_sums[q, :, g], obs_skin_sum, weights, cand, settings, kinds,
                         hand_depth)
            if e < value:
                value, arg = e, q
        if arg != choice[g]:
            total = total - part_sums[choice[g], :, g] + part_sums[arg, :, g]
            prop[lo:hi] = x[arg, lo:hi]
            choice[g] = arg
    return prop, np.array(choice), value
