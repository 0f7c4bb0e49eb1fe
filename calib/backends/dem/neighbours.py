"""Neighbour search: a cell list feeding a Verlet list with a skin.

Candidate pairs (i < j) are those closer than Ri + Rj + skin; the list is
rebuilt only when some particle (plus the fastest wall) has moved more than
half the skin since the last build. Pairs are stored sorted by (i, j), so
the pair state of surviving pairs is carried over by a sorted merge and the
whole build is deterministic. Each particle also gets a short list of the
walls within R + skin.

Spatial order (``cell_order``, ``remap_pairs``): the engine renumbers its
particles in the order of the cells of this grid so that the particles a
loop visits one after another, and their neighbours, lie close in memory;
``remap_pairs`` carries the pair list and its state through a renumbering.

Each kernel that loops over particles or pairs with ``prange`` also exists
as a ``*_par`` twin compiled with Numba's parallel backend (``parallel_copy``),
used when the engine runs with more than one thread; both give the same
numbers (every slot is written by one iteration only).
"""

from __future__ import annotations

import types

import numpy as np
from numba import njit, prange

from calib.backends.dem.config import CACHE, PARALLEL

from calib.backends.dem.walls import closest_point

MAX_WALLS_PER_PARTICLE = 6


def parallel_copy(kernel, name: str, parallel: bool = True, **callees):
    """A twin of the jitted ``kernel`` compiled with ``parallel=True`` under its own name.

    ``callees`` replace globals of the kernel's body (a step loop's kernels by
    their parallel twins; the loop itself, which has no parallel loop, is
    copied with ``parallel=False``). The twin has its own qualified name, so Numba's
    on-disk cache keeps it apart from the serial kernel (a cached caller embeds
    its callees), and the serial kernel's error model. It compiles on its first
    call only: a serial run never pays for it.
    """
    fn = kernel.py_func
    glb = dict(fn.__globals__)
    glb.update(callees)
    twin = types.FunctionType(fn.__code__, glb, name, fn.__defaults__, fn.__closure__)
    twin.__qualname__ = name
    twin.__doc__ = fn.__doc__
    options = {k: v for k, v in kernel.targetoptions.items() if k in ("error_model", "boundscheck")}  # as the serial kernel
    return njit(cache=CACHE, parallel=parallel, **options)(twin)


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


_count_par = parallel_copy(_count, "_count_par")
_fill_par = parallel_copy(_fill, "_fill_par")
_transfer_par = parallel_copy(_transfer, "_transfer_par")
wall_candidates_par = parallel_copy(wall_candidates, "wall_candidates_par")


def grid(pos: np.ndarray, rad: np.ndarray, skin: float) -> tuple[np.ndarray, float, np.ndarray]:
    """The cell grid over the particles: (lower corner, cell size, cells per axis)."""
    n = pos.shape[0]
    csize = 2.0 * float(rad.max()) + skin
    lo = pos.min(axis=0) - 1e-9
    hi = pos.max(axis=0) + 1e-9
    nc = np.maximum(1, np.ceil((hi - lo) / csize).astype(np.int64))
    # keep the grid bounded for dilute states
    while int(nc[0]) * int(nc[1]) * int(nc[2]) > 8 * n + 64:
        csize *= 1.25
        nc = np.maximum(1, np.ceil((hi - lo) / csize).astype(np.int64))
    return lo, csize, nc


def build_pairs(pos: np.ndarray, rad: np.ndarray, skin: float, parallel: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Verlet pairs (i < j within Ri + Rj + skin), sorted; returns (ptr, pi, pj)."""
    n = pos.shape[0]
    if n == 0:
        return np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64)
    lo, csize, nc = grid(pos, rad, skin)
    cell_of, start, items = build_cells(n, pos, lo, csize, nc)
    counts = np.zeros(n, np.int64)
    (_count_par if parallel else _count)(n, pos, rad, skin, cell_of, start, items, nc, counts)
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(counts, out=ptr[1:])
    m = int(ptr[-1])
    pi = np.empty(m, np.int64)
    pj = np.empty(m, np.int64)
    (_fill_par if parallel else _fill)(n, pos, rad, skin, cell_of, start, items, nc, ptr, pi, pj)
    return ptr, pi, pj


# --------------------------------------------------------------------------- spatial order


@njit(cache=CACHE)
def _cell_keys(n, pos, lo, csize, nc, slow, mid, fast):
    """Each particle's cell, numbered with axis ``fast`` varying fastest and ``slow`` slowest."""
    key = np.empty(n, np.int64)
    for i in range(n):
        c0 = min(max(int((pos[i, slow] - lo[slow]) / csize), 0), nc[slow] - 1)
        c1 = min(max(int((pos[i, mid] - lo[mid]) / csize), 0), nc[mid] - 1)
        c2 = min(max(int((pos[i, fast] - lo[fast]) / csize), 0), nc[fast] - 1)
        key[i] = (c0 * nc[mid] + c1) * nc[fast] + c2
    return key


@njit(cache=CACHE)
def _counting_order(n, key, nkeys):
    """Stable counting sort: the particles by key, ascending index within a key."""
    counts = np.zeros(nkeys + 1, np.int64)
    for i in range(n):
        counts[key[i] + 1] += 1
    for c in range(nkeys):
        counts[c + 1] += counts[c]
    order = np.empty(n, np.int64)
    for i in range(n):
        order[counts[key[i]]] = i
        counts[key[i]] += 1
    return order


def cell_order(pos: np.ndarray, rad: np.ndarray, skin: float) -> np.ndarray:
    """The particles in the order of the neighbour grid's cells: ``order[k]`` is the k-th particle.

    Cells are numbered with the grid's shortest axis varying fastest and its
    longest slowest (a shear box is a slab: its height is the short axis), so
    that the 27 cells around a particle span the fewest particles in index
    space. Within a cell the particles keep their current relative order: the
    result depends only on the state, and a sorted state sorts to itself.
    """
    n = pos.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    lo, csize, nc = grid(pos, rad, skin)
    slow, mid, fast = (int(a) for a in np.argsort(-nc, kind="stable"))
    key = _cell_keys(n, pos, lo, csize, nc, slow, mid, fast)
    return _counting_order(n, key, int(nc[0] * nc[1] * nc[2]))


@njit(cache=CACHE)
def remap_pairs(n, new_of_old, pi, pj):
    """Renumber a sorted pair list: particle i becomes ``new_of_old[i]``.

    Returns (ptr, pi, pj, src, flip): the renumbered pairs sorted by (i, j)
    with i < j again, the old pair each new one comes from, and 1 where the
    two ends swapped (the pair's normal, shear force and moments change sign).
    """
    m = pi.shape[0]
    a = np.empty(m, np.int64)
    b = np.empty(m, np.int64)
    sw = np.zeros(m, np.int8)
    ptr = np.zeros(n + 1, np.int64)
    for p in range(m):
        x = new_of_old[pi[p]]
        y = new_of_old[pj[p]]
        if x > y:
            x, y = y, x
            sw[p] = 1
        a[p] = x
        b[p] = y
        ptr[x + 1] += 1
    for i in range(n):
        ptr[i + 1] += ptr[i]
    fill = ptr[:-1].copy()
    src = np.empty(m, np.int64)
    for p in range(m):
        src[fill[a[p]]] = p
        fill[a[p]] += 1
    for i in range(n):  # each particle's partners by j (insertion sort, short lists)
        for u in range(ptr[i] + 1, ptr[i + 1]):
            v = src[u]
            w = u - 1
            while w >= ptr[i] and b[src[w]] > b[v]:
                src[w + 1] = src[w]
                w -= 1
            src[w + 1] = v
    npi = np.empty(m, np.int64)
    npj = np.empty(m, np.int64)
    flip = np.empty(m, np.int8)
    for q in range(m):
        npi[q] = a[src[q]]
        npj[q] = b[src[q]]
        flip[q] = sw[src[q]]
    return ptr, npi, npj, src, flip
