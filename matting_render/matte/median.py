"""np.median over the first axis, the same to the bit and about 8x faster (the decoder's noise estimate takes
medians over every pixel of every bit)."""
from __future__ import annotations

import functools

import numpy as np


@functools.cache
def median_network(n: int) -> list[tuple[int, int, bool, bool]]:
    """Compare-exchange steps (i, j, min to i needed, max to j needed) that sort the middle wire(s) of n: Batcher's
    odd-even merge sort over the next power of two (wires past n hold +inf: their steps drop out), pruned to what
    the middle wires depend on."""
    m, pairs, p = 1 << max(0, (n - 1).bit_length()), [], 1
    while p < m:
        k = p
        while k >= 1:
            for j in range(k % p, m - k, 2 * k):
                pairs += [(i + j, i + j + k) for i in range(min(k, m - j - k))
                          if (i + j) // (2 * p) == (i + j + k) // (2 * p) and i + j + k < n]
            k //= 2
        p *= 2
    need, steps = {n // 2, (n - 1) // 2}, []
    for a, b in reversed(pairs):
        if a in need or b in need:
            steps.append((a, b, a in need, b in need))
            need |= {a, b}
    return steps[::-1]


def median0(planes: np.ndarray, block: int = 1 << 14) -> np.ndarray:
    """np.median(planes, axis=0), the same to the bit (NaN where any value is NaN), about 8x faster: np.median
    partitions pixel by pixel; a median network runs whole blocks of pixels, small enough to stay in the CPU cache."""
    n, flat = len(planes), planes.reshape(len(planes), -1)
    out = np.empty(flat.shape[1], planes.dtype)
    for s in range(0, flat.shape[1], block):
        w = [flat[i, s:s + block].copy() for i in range(n)]
        spare = np.empty_like(w[0])
        for a, b, lo, hi in median_network(n):
            if lo and hi:
                np.minimum(w[a], w[b], out=spare)
                np.maximum(w[a], w[b], out=w[b])
                w[a], spare = spare, w[a]
            else:
                np.minimum(w[a], w[b], out=w[a]) if lo else np.maximum(w[a], w[b], out=w[b])
        # as numpy's mean of the middle one or two: summed from 0 (so -0 comes out +0), then halved
        mid = np.add(w[(n - 1) // 2], 0.0, out=out[s:s + block])
        if n % 2 == 0:
            np.divide(np.add(mid, w[n // 2], out=mid), 2, out=mid)
    return out.reshape(planes.shape[1:])
