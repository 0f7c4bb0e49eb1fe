"""Neighbour search: a cell list feeding a Verlet list with a skin.

Candidate pairs (i < j) are those closer than Ri + Rj + skin; the list is
rebuilt only when some particle (plus the fastest wall) has moved more than
half the skin since the last build. Pairs are stored sorted by (i, j), so
the pair state of surviving pairs is carried over by a sorted merge and the
whole build is deterministic. Each particle also gets a short list of the
walls within R + skin.
"""

from __future__ import annotations


import numpy as np
from numba import njit, prange

from calib.backends.dem.config import CACHE, PARALLEL

from calib.backends.dem.walls import closest_point

MAX_WALLS_PER_PARTICLE = 6


@njit(cache=CACHE)
def build_cells(n, pos, lo, csize, nc):
    """Counting sort of particles into cells; returns (cell_of, start, items)."""
    ncell = nc[0] * nc[1] * nc[2]
    cell_of = np.empty(n, np.int64)
    counts = np.zeros(ncell + 1, np.int64)
    for i in range(n):
        cx = min(max(int((pos[i, 0] - lo[0]) / csize), 0), nc[0] - 1)
        cy = min(max(int((pos[i, 1] - lo[1]) / csize), 0), nc[1] - 1)
        cz = min(max(int((pos[i, 2] - lo[2]) / csize), 0), nc[2] - 1)
        c = (cz * nc[1] + cy) * nc[0] + cx
        cell_of[i] = c
        counts[c + 1] += 1
    for c in range(ncell):
        counts[c + 1] += counts[c]
    start = counts.copy()
    items = np.empty(n, np.int64)
    fill = counts[:-1].copy()
    for i in range(n):  # ascending i inside each cell
        c = cell_of[i]
        items[fill[c]] = i
        fill[c] += 1
    return cell_of, start, items


@njit(cache=CACHE, parallel=PARALLEL)
def _count(n, pos, rad, skin, cell_of, start, items, nc, counts):
    for i in prange(n):
        c = cell_of[i]
        cx = c % nc[0]
        cy = (c // nc[0]) % nc[1]
        cz = c // (nc[0] * nc[1])
        m = 0
        for dz in range(-1, 2):
            z = cz + dz
            if z < 0 or z >= nc[2]:
                continue
            for dy in range(-1, 2):
                y = cy + dy
                if y < 0 or y >= nc[1]:
                    continue
                for dx in range(-1, 2):
                    x = cx + dx
                    if x < 0 or x >= nc[0]:
                        continue
                    cc = (z * nc[1] + y) * nc[0] + x
                    for k in range(start[cc], start[cc + 1]):
                        j = items[k]
                        if j <= i:
                            continue
                        r = rad[i] + rad[j] + skin
                        d0 = pos[j, 0] - pos[i, 0]
                        d1 = pos[j, 1] - pos[i, 1]
                        d2 = pos[j, 2] - pos[i, 2]
                        if d0 * d0 + d1 * d1 + d2 * d2 < r * r:
                            m += 1
        counts[i] = m


@njit(cache=CACHE, parallel=PARALLEL)
def _fill(n, pos, rad, skin, cell_of, start, items, nc, ptr, pi, pj):
    for i in prange(n):
        c = cell_of[i]
        cx = c % nc[0]
        cy = (c // nc[0]) % nc[1]
        cz = c // (nc[0] * nc[1])
        m = ptr[i]
        for dz in range(-1, 2):
            z = cz + dz
            if z < 0 or z >= nc[2]:
                continue
            for dy in range(-1, 2):
                y = cy + dy
                if y < 0 or y >= nc[1]:
                    continue
                for dx in range(-1, 2):
                    x = cx + dx
                    if x < 0 or x >= nc[0]:
                        continue
                    cc = (z * nc[1] + y) * nc[0] + x
                    for k in range(start[cc], start[cc + 1]):
                        j = items[k]
                        if j <= i:
                            continue
                        r = rad[i] + rad[j] + skin
                        d0 = pos[j, 0] - pos[i, 0]
                        d1 = pos[j, 1] - pos[i, 1]
                        d2 = pos[j, 2] - pos[i, 2]
                        if d0 * d0 + d1 * d1 + d2 * d2 < r * r:
                            pi[m] = i
                            pj[m] = j
                            m += 1
        # sort this particle's partners by j (insertion sort, short lists)
        a = ptr[i]
        b = ptr[i + 1]
        for u in range(a + 1, b):
            v = pj[u]
            w = u - 1
            while w >= a and pj[w] > v:
                pj[w + 1] = pj[w]
                w -= 1
            pj[w + 1] = v


@njit(cache=CACHE, parallel=PARALLEL)
def _transfer(n, ptr, pj, optr, opj, oactive, obonded, onform, ofs, omb, omt, onprev, oadh,
              active, bonded, nform, fs, mb, mt, nprev, adh):
    """Carry the state of pairs present in both lists (sorted merge per i)."""
    for i in prange(n):
        o = optr[i]
        oe = optr[i + 1]
        for q in range(ptr[i], ptr[i + 1]):
            j = pj[q]
            while o < oe and opj[o] < j:
                o += 1
            if o < oe and opj[o] == j:
                active[q] = oactive[o]
                bonded[q] = obonded[o]
                nform[q] = onform[o]
                for k in range(3):
                    fs[q, k] = ofs[o, k]
                    mb[q, k] = omb[o, k]
                    mt[q, k] = omt[o, k]
                    nprev[q, k] = onprev[o, k]
                for k in range(4):
                    adh[q, k] = oadh[o, k]


@njit(cache=CACHE)
def adjacency(n, npairs, pi, pj):
    """CSR list of the pairs of each particle, in ascending pair order."""
    deg = np.zeros(n + 1, np.int64)
    for p in range(npairs):
        deg[pi[p] + 1] += 1
        deg[pj[p] + 1] += 1
    for i in range(n):
        deg[i + 1] += deg[i]
    adj = np.empty(2 * npairs, np.int64)
    fill = deg[:-1].copy()
    for p in range(npairs):
        adj[fill[pi[p]]] = p
        fill[pi[p]] += 1
        adj[fill[pj[p]]] = p
        fill[pj[p]] += 1
    return deg, adj


@njit(cache=CACHE, parallel=PARALLEL)
def wall_candidates(n, pos, rad, skin, axis, geom, group, on, goff, cand, ncand, wact):
    """Walls within R + skin of each particle (at most MAX_WALLS_PER_PARTICLE)."""
    nw = axis.shape[0]
    kmax = cand.shape[1]
    for i in prange(n):
        m = 0
        for w in range(nw):
            inside = False
            if on[w] == 1:
                q0, q1, q2 = closest_point(axis, geom, w, goff[group[w]], pos[i, 0], pos[i, 1], pos[i, 2])
                d0 = pos[i, 0] - q0
                d1 = pos[i, 1] - q1
                d2 = pos[i, 2] - q2
                r = rad[i] + skin
                if d0 * d0 + d1 * d1 + d2 * d2 < r * r and m < kmax:
                    inside = True
            if inside:
                cand[i, m] = w
                m += 1
            else:
                wact[i, w] = 0
        ncand[i] = m
        for s in range(m, kmax):
            cand[i, s] = -1


def build_pairs(pos: np.ndarray, rad: np.ndarray, skin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Verlet pairs (i < j within Ri + Rj + skin), sorted; returns (ptr, pi, pj)."""
    n = pos.shape[0]
    if n == 0:
        return np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    csize = 2.0 * float(rad.max()) + skin
    lo = pos.min(axis=0) - 1e-9
    hi = pos.max(axis=0) + 1e-9
    nc = np.maximum(1, np.ceil((hi - lo) / csize).astype(np.int64))
    # keep the grid bounded for dilute states
    while int(nc[0]) * int(nc[1]) * int(nc[2]) > 8 * n + 64:
        csize *= 1.25
        nc = np.maximum(1, np.ceil((hi - lo) / csize).astype(np.int64))
    cell_of, start, items = build_cells(n, pos, lo, csize, nc)
    counts = np.zeros(n, np.int64)
    _count(n, pos, rad, skin, cell_of, start, items, nc, counts)
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=ptr[1:])
    m = int(ptr[-1])
    pi = np.empty(m, np.int64)
    pj = np.empty(m, np.int64)
    _fill(n, pos, rad, skin, cell_of, start, items, nc, ptr, pi, pj)
    return ptr, pi, pj
