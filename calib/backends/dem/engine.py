"""The simulation state (all of it, in one place) and the step loop.

:class:`Simulation` holds the particles (structure of arrays), the pair and
wall-contact state, the walls and their rigid groups, and advances them with
:func:`advance`, a compiled loop that calls the small kernels of
``contact``, ``walls`` and ``integrate`` and returns whenever the Verlet list
must be rebuilt. No array is allocated inside the step loop; rebuilds
allocate the new pair arrays.

Spatial order. A large sample is stepped with its particles renumbered in
the order of the neighbour grid's cells (``neighbours.cell_order``), so that
the pair and particle loops walk memory almost in sequence: the particle
arrays, the particle-wall state and the pair list with its state (shear
springs, moments, bonds, adhesions; a pair whose ends swap has its normal,
shear force and moments negated) are all permuted together, and renumbered
again at each Verlet rebuild as the particles move. Callers never see that
order: between two ``step`` calls every array is in the caller's order (the
order of ``pos_m``), and pairs are sorted by the caller's (i, j). Only the
order of floating-point sums changes; see ``SORT_MIN_SPHERES``.

Threads. ``set_threads(k)`` with k > 1 runs the parallel twins of the
kernels (``*_par``, Numba's parallel backend, compiled on first use) on k
threads; k = 1 (the default) runs the serial kernels. Results are the same
bit for bit: every kernel writes each slot from one iteration only, and
forces are gathered per particle in a fixed order.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit

from calib.backends.dem.config import CACHE

from calib.backends.dem.contact import P_DT, bond_touching, pair_forces
from calib.backends.dem.integrate import integrate
from calib.backends.dem.neighbours import (
    MAX_WALLS_PER_PARTICLE,
    _transfer,
    _transfer_par,
    adjacency,
    build_pairs,
    cell_order,
    parallel_copy,
    remap_pairs,
    wall_candidates,
    wall_candidates_par,
)
from calib.backends.dem.walls import WallSet, group_loads, wall_forces

#: samples of at least this many spheres are stepped in spatial order (see the module
#: docstring); smaller ones fit in the cache as they are and keep their numbering, so
#: their runs are bit for bit those of the engine before the sort. 0: always, a huge
#: number: never (benchmarks/dem_speed.py compares both).
SORT_MIN_SPHERES = 4096

_THREADS = [1]  # the engine's thread count (set_threads)


def set_threads(threads: int) -> int:
    """Run the kernels on ``threads`` threads (capped at Numba's pool); returns the count used.

    1 selects the serial kernels; more, their parallel twins.
    """
    k = max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(k)
    _THREADS[0] = k
    return k


def get_threads() -> int:
    return _THREADS[0]

# rigid wall groups
G_UPPER = 0  # upper box: fixed, the shear force is read on it
G_LOWER = 1  # lower box: moves in +x during shear
G_PLATE = 2  # load plate: massless, servo-controlled in z
G_FRAME = 3  # fill frame: only during deposition
N_GROUPS = 4

# servo vector layout
S_ON, S_TARGET, S_ALPHA, S_VMAX, S_KREF = range(5)
# accumulator layout (sums over steps since the last reset)
A_UPPER_X, A_PLATE_Z, A_LOWER_X, A_STEPS = range(4)


@njit(cache=CACHE)
def advance(nmax, half_skin, quench, n, npairs, pos, vel, angvel, rad, inv_m, inv_i, m_grav, P,
            pi, pj, active, bonded, nform, fs, mb, mt, nprev, adh, fpair, tpi, tpj, fmag,
            adj_ptr, adj_pair, nwl, wlist, cand, ncand, axis, geom, group, on, goff, gvel, gdisp,
            wact, wfs, wnp, slot_f, slot_mag, slot_kn, wf, wt, fnorm, ke, disp2, pos0,
            gforce, gkn, gcount, wsum, servo, acc, ke_prev):
    """Advance up to nmax steps; returns (steps done, 1 if a rebuild is due)."""
    dt = P[P_DT]
    ng = goff.shape[0]
    for s in range(nmax):
        pair_forces(npairs, pi, pj, pos, vel, angvel, rad, P, active, bonded, nform, fs, mb, mt, nprev, adh, fpair, tpi, tpj, fmag)
        wall_forces(nwl, wlist, cand, ncand, pos, vel, angvel, rad, axis, geom, group, on, goff, gvel, P, wact, wfs, wnp,
                    slot_f, slot_mag, slot_kn, wf, wt)
        fsum, nc = group_loads(nwl, wlist, cand, ncand, group, slot_f, slot_mag, slot_kn, gforce, gkn, gcount)
        wsum[0] = fsum
        wsum[1] = nc
        integrate(n, pos, vel, angvel, inv_m, inv_i, m_grav, adj_ptr, adj_pair, pi, active, fpair, tpi, tpj, wf, wt, P, fnorm, ke, disp2, pos0)
        acc[A_UPPER_X] += gforce[G_UPPER, 0]
        acc[A_PLATE_Z] += gforce[G_PLATE, 2]
        acc[A_LOWER_X] += gforce[G_LOWER, 0]
        acc[A_STEPS] += 1.0
        # massless servo plate: velocity proportional to the force error, capped
        if servo[S_ON] > 0.0:
            err = gforce[G_PLATE, 2] - servo[S_TARGET]
            k = max(gkn[G_PLATE], servo[S_KREF])
            v = servo[S_ALPHA] * err / (k * dt)
            v = min(max(v, -servo[S_VMAX]), servo[S_VMAX])
            gvel[G_PLATE, 2] = v
        gmax = 0.0
        for g in range(ng):
            for k3 in range(3):
                goff[g, k3] += gvel[g, k3] * dt
            gdisp[g] += math.sqrt(gvel[g, 0] ** 2 + gvel[g, 1] ** 2 + gvel[g, 2] ** 2) * dt
            gmax = max(gmax, gdisp[g])
        if quench:  # kinetic-energy peak: stop everything and let it fall again
            e = 0.0
            for i in range(n):
                e += ke[i]
            if e < ke_prev[0]:
                for i in range(n):
                    for k3 in range(3):
                        vel[i, k3] = 0.0
                        angvel[i, k3] = 0.0
                ke_prev[0] = 0.0
                ke_prev[1] += 1.0
            else:
                ke_prev[0] = e
        dmax = 0.0
        for i in range(n):
            if disp2[i] > dmax:
                dmax = disp2[i]
        if math.sqrt(dmax) + gmax > half_skin:
            return s + 1, 1
    return nmax, 0


pair_forces_par = parallel_copy(pair_forces, "pair_forces_par")
wall_forces_par = parallel_copy(wall_forces, "wall_forces_par")
integrate_par = parallel_copy(integrate, "integrate_par")
# the step loop itself is serial; its twin calls the parallel kernels
advance_par = parallel_copy(advance, "advance_par", parallel=False, pair_forces=pair_forces_par, wall_forces=wall_forces_par,
                            integrate=integrate_par)

@njit(cache=CACHE)
def _gather_rows(a, order, tmp):
    """a[k] <- a[order[k]] for every row, through ``tmp`` (same shape)."""
    for r in range(a.shape[0]):
        s = order[r]
        for c in range(a.shape[1]):
            tmp[r, c] = a[s, c]
    for r in range(a.shape[0]):
        for c in range(a.shape[1]):
            a[r, c] = tmp[r, c]


@njit(cache=CACHE)
def _gather_rows_flip(a, src, flip, tmp):
    """a[q] <- a[src[q]], negated where flip[q] (a pair vector whose two ends swapped)."""
    for r in range(a.shape[0]):
        s = src[r]
        f = -1.0 if flip[r] else 1.0
        for c in range(a.shape[1]):
            tmp[r, c] = f * a[s, c]
    for r in range(a.shape[0]):
        for c in range(a.shape[1]):
            a[r, c] = tmp[r, c]


@njit(cache=CACHE)
def _gather_torques(ti, tj, src, flip, tmp):
    """The torques on the two ends follow their particle: exchanged where the ends swapped."""
    for r in range(ti.shape[0]):
        s = src[r]
        for c in range(3):
            if flip[r]:
                tmp[r, c] = tj[s, c]
                tmp[r, 3 + c] = ti[s, c]
            else:
                tmp[r, c] = ti[s, c]
                tmp[r, 3 + c] = tj[s, c]
    for r in range(ti.shape[0]):
        for c in range(3):
            ti[r, c] = tmp[r, c]
            tj[r, c] = tmp[r, 3 + c]


#: per-particle arrays of a Simulation (rows follow their particle when it is renumbered)
PARTICLE_ARRAYS = ("pos", "vel", "angvel", "rad", "mass", "inv_m", "inv_i", "m_grav", "wact", "wfs", "wnp", "cand", "ncand",
                   "slot_f", "slot_mag", "slot_kn", "wf", "wt", "fnorm", "ke", "disp2", "pos0")
#: per-pair state that is the same seen from either end
PAIR_SCALARS = ("active", "bonded", "nform", "adh", "fmag")
#: per-pair vectors defined from i to j: negated when the ends swap
PAIR_VECTORS = ("fs", "mb", "mt", "nprev", "fpair")
#: arrays derived from the numbering (rebuilt by renumber)
NUMBERED = ("ptr", "pi", "pj", "tpi", "tpj", "adj_ptr", "adj_pair", "wlist")


class _InCallerOrder:
    """A per-particle or per-pair array of a Simulation, seen in the caller's numbering.

    Reading it first puts the simulation back into the caller's order if it
    is stepping in spatial order; the engine itself reads the underlying
    ``_name`` attribute in whatever order it is in.
    """

    def __init__(self, name: str) -> None:
        self.key = "_" + name

    def __get__(self, sim: "Simulation | None", owner: type | None = None) -> np.ndarray:
        if sim is None:
            return self  # type: ignore[return-value]
        sim.caller_order()
        return sim.__dict__[self.key]

    def __set__(self, sim: "Simulation", value: np.ndarray) -> None:
        sim.caller_order()
        sim.__dict__[self.key] = value


class Simulation:
    """Particles + walls + contact state; ``step(k)`` advances k steps.

    Args:
        pos_m, rad_m: centres (n, 3) and radii (n,) [m].
        P: parameter vector (see ``contact``).
        walls: the walls (may be empty).
        density_kg_m3: particle density (true masses).
        mass_scale: inertia multiplier (gravity force unscaled).
        skin_m: Verlet skin.

    Every per-particle and per-pair attribute (``pos``, ``vel``, ``fs``,
    ``pi``, ...) reads in the caller's numbering (particle k is row k of
    ``pos_m``; pairs sorted by (i, j) of those numbers), whatever order the
    engine steps in: a large sample steps in spatial order (see the module
    docstring) and is put back only when such an attribute is read, so that
    the reductions between calls (``unbalanced``, ``contact_counts``, ...)
    cost no renumbering.
    """

    def __init__(self, pos_m, rad_m, P, walls: WallSet | None, density_kg_m3: float, mass_scale: float = 1.0, skin_m: float | None = None):
        self._spatial = False  # the arrays are in stepping order (self._perm), not the caller's
        self._perm: np.ndarray | None = None  # stepping order -> caller's index
        self._buffers: dict[str, np.ndarray] = {}  # scratch of renumber()
        #: None: step in spatial order when n >= SORT_MIN_SPHERES (read at each step call); True / False: always / never
        self.spatial_sort: bool | None = None
        self._pos = np.ascontiguousarray(pos_m, dtype=np.float64).copy()
        self._rad = np.ascontiguousarray(rad_m, dtype=np.float64).copy()
        n = self.n = self._pos.shape[0]
        self.P = np.ascontiguousarray(P, dtype=np.float64)
        self.walls = walls if walls is not None else WallSet.empty()
        self._vel = np.zeros((n, 3))
        self._angvel = np.zeros((n, 3))
        mass = density_kg_m3 * 4.0 / 3.0 * math.pi * self._rad**3
        self._mass = mass
        self._inv_m = 1.0 / (mass_scale * mass)
        self._inv_i = 1.0 / (0.4 * mass_scale * mass * self._rad**2)
        self._m_grav = mass.copy()
        self.skin = float(skin_m) if skin_m is not None else 0.15 * 2.0 * float(self._rad.mean() if n else 1e-3)
        nw = self.walls.count
        k = MAX_WALLS_PER_PARTICLE
        self._wact = np.zeros((n, max(nw, 1)), np.int8)
        self._wfs = np.zeros((n, max(nw, 1), 3))
        self._wnp = np.zeros((n, max(nw, 1), 3))
        self._cand = -np.ones((n, k), np.int64)
        self._ncand = np.zeros(n, np.int64)
        self._slot_f = np.zeros((n, k, 3))
        self._slot_mag = np.zeros((n, k))
        self._slot_kn = np.zeros((n, k))
        self._wf = np.zeros((n, 3))
        self._wt = np.zeros((n, 3))
        self._fnorm = np.zeros(n)
        self._ke = np.zeros(n)
        self._disp2 = np.zeros(n)
        self._pos0 = self._pos.copy()
        self.goff = np.zeros((N_GROUPS, 3))
        self.gvel = np.zeros((N_GROUPS, 3))
        self.gdisp = np.zeros(N_GROUPS)
        self.gforce = np.zeros((N_GROUPS, 3))
        self.gkn = np.zeros(N_GROUPS)
        self.gcount = np.zeros(N_GROUPS, np.int64)
        self.wsum = np.zeros(2)
        self.servo = np.zeros(5)
        self.acc = np.zeros(4)
        self.ke_prev = np.zeros(2)
        self.steps = 0
        self.rebuilds = 0
        self.dropped_formed = 0
        # empty pair state, then the first build
        self._ptr = np.zeros(n + 1, np.int64)
        self._pi = np.zeros(0, np.int64)
        self._pj = np.zeros(0, np.int64)
        self._alloc_pairs(0)
        self.rebuild()

    # ------------------------------------------------------------------ neighbour list
    def _alloc_pairs(self, m: int) -> None:
        self._active = np.zeros(m, np.int8)
        self._bonded = np.zeros(m, np.int8)
        self._nform = np.zeros(m, np.int64)
        self._fs = np.zeros((m, 3))
        self._mb = np.zeros((m, 3))
        self._mt = np.zeros((m, 3))
        self._nprev = np.zeros((m, 3))
        self._adh = np.zeros((m, 4))
        self._fpair = np.zeros((m, 3))
        self._tpi = np.zeros((m, 3))
        self._tpj = np.zeros((m, 3))
        self._fmag = np.zeros(m)

    def rebuild(self) -> None:
        """Rebuild the Verlet list and wall candidates, carrying contact state (in the current numbering)."""
        self._build(get_threads() > 1)

    def _build(self, parallel: bool) -> None:
        old = (self._ptr, self._pj, self._active, self._bonded, self._nform, self._fs, self._mb, self._mt, self._nprev, self._adh)
        formed_before = int(self._nform.sum())
        ptr, pi, pj = build_pairs(self._pos, self._rad, self.skin, parallel)
        self._ptr, self._pi, self._pj = ptr, pi, pj
        self._alloc_pairs(pi.shape[0])
        if old[1].shape[0] and pi.shape[0]:
            (_transfer_par if parallel else _transfer)(self.n, ptr, pj, *old, self._active, self._bonded, self._nform, self._fs,
                                                       self._mb, self._mt, self._nprev, self._adh)
        self.dropped_formed += formed_before - int(self._nform.sum())
        self._adj_ptr, self._adj_pair = adjacency(self.n, pi.shape[0], pi, pj)
        w = self.walls
        if w.count:
            (wall_candidates_par if parallel else wall_candidates)(self.n, self._pos, self._rad, self.skin, w.axis, w.geom, w.group,
                                                                   w.on, self.goff, self._cand, self._ncand, self._wact)
        else:
            self._ncand[:] = 0
        self._wlist = np.flatnonzero(self._ncand > 0).astype(np.int64)
        self._wf[:] = 0.0
        self._wt[:] = 0.0
        self._pos0[:] = self._pos
        self.gdisp[:] = 0.0
        self.rebuilds += 1

    # ------------------------------------------------------------------ spatial order
    def renumber(self, order: np.ndarray) -> None:
        """Renumber the particles in the caller's numbering: particle k becomes the one that was ``order[k]``.

        What a caller reads afterwards is in the new numbering; see ``_renumber``.
        """
        self.caller_order()
        self._renumber(order)
        self._perm = None  # the stepping order is found afresh

    def _renumber(self, order: np.ndarray) -> None:
        """Renumber the particles: the k-th particle becomes the one that was ``order[k]``.

        Every per-particle array is permuted in place (the arrays stay the same
        objects) and the pair list with its state is carried to the new numbers
        and sorted again by (i, j); a pair whose ends swap gets its normal,
        shear force and moments negated and its two torques exchanged, so that
        each pair and each particle keeps its state exactly. The Verlet list is
        not rebuilt: the same pairs, under new numbers. Acts on the arrays as
        they are (the caller's order unless a step left them in spatial order).
        """
        order = np.ascontiguousarray(order, dtype=np.int64)
        n = self.n
        d = self.__dict__
        for name in PARTICLE_ARRAYS:
            a = d["_" + name]
            _gather_rows(a.reshape(n, -1), order, self._scratch(a.dtype, a.size).reshape(n, -1))
        new_of_old = np.empty(n, np.int64)
        new_of_old[order] = np.arange(n, dtype=np.int64)
        ptr, pi, pj, src, flip = remap_pairs(n, new_of_old, self._pi, self._pj)
        self._ptr = ptr
        self._pi[:] = pi
        self._pj[:] = pj
        m = pi.shape[0]
        for name in PAIR_SCALARS:
            a = d["_" + name]
            _gather_rows(a.reshape(m, -1), src, self._scratch(a.dtype, a.size).reshape(m, -1))
        for name in PAIR_VECTORS:
            a = d["_" + name]
            _gather_rows_flip(a, src, flip, self._scratch(a.dtype, a.size).reshape(m, 3))
        _gather_torques(self._tpi, self._tpj, src, flip, self._scratch(np.float64, 6 * m).reshape(m, 6))
        self._adj_ptr, self._adj_pair = adjacency(n, m, self._pi, self._pj)
        self._wlist = np.flatnonzero(self._ncand > 0).astype(np.int64)

    def _scratch(self, dtype, size: int) -> np.ndarray:
        """A reusable flat buffer of at least ``size`` items of ``dtype``."""
        key = np.dtype(dtype).str
        buf = self._buffers.get(key)
        if buf is None or buf.size < size:
            buf = self._buffers[key] = np.empty(size, dtype)
        return buf[:size]

    def caller_order(self) -> None:
        """Put every array back into the caller's numbering (a no-op unless a step left it sorted)."""
        if self._spatial:
            back = np.empty(self.n, np.int64)
            back[self._perm] = np.arange(self.n, dtype=np.int64)
            self._spatial = False
            self._renumber(back)

    def _to_caller(self, per_particle: np.ndarray) -> np.ndarray:
        """A per-particle result computed in the current numbering, in the caller's."""
        if not self._spatial:
            return per_particle
        out = np.empty_like(per_particle)
        out[self._perm] = per_particle
        return out

    def _sorting(self) -> bool:
        return self.spatial_sort if self.spatial_sort is not None else self.n >= SORT_MIN_SPHERES

    # ------------------------------------------------------------------ stepping
    def step(self, nsteps: int, quench: bool = False) -> None:
        """Advance exactly ``nsteps`` steps (rebuilding the lists as needed).

        With spatial sorting the particles are renumbered into cell order at
        the first step and again at each Verlet rebuild; the order is kept
        between calls (and restored after a read in the caller's order), so a
        run does not depend on how its steps are split into calls.
        """
        left = int(nsteps)
        if left <= 0:
            return
        parallel = get_threads() > 1
        run = advance_par if parallel else advance
        sorting = self._sorting()
        if not sorting:
            self.caller_order()
        elif not self._spatial:
            if self._perm is None:
                self._perm = cell_order(self._pos, self._rad, self.skin)
            self._renumber(self._perm)
            self._spatial = True
        w = self.walls
        axis = w.axis if w.count else np.zeros(1, np.int64)
        geom = w.geom if w.count else np.zeros((1, 5))
        group = w.group if w.count else np.zeros(1, np.int64)
        on = w.on if w.count else np.zeros(1, np.int8)
        while left > 0:
            done, need = run(left, 0.5 * self.skin, quench, self.n, self._pi.shape[0], self._pos, self._vel, self._angvel, self._rad,
                             self._inv_m, self._inv_i, self._m_grav, self.P, self._pi, self._pj, self._active, self._bonded,
                             self._nform, self._fs, self._mb, self._mt, self._nprev, self._adh, self._fpair, self._tpi, self._tpj,
                             self._fmag, self._adj_ptr, self._adj_pair, self._wlist.shape[0], self._wlist, self._cand, self._ncand,
                             axis, geom, group, on, self.goff, self.gvel, self.gdisp,
                             self._wact, self._wfs, self._wnp, self._slot_f, self._slot_mag, self._slot_kn, self._wf, self._wt,
                             self._fnorm, self._ke, self._disp2, self._pos0, self.gforce, self.gkn, self.gcount, self.wsum,
                             self.servo, self.acc, self.ke_prev)
            left -= done
            self.steps += done
            if need:
                if sorting:  # the particles have moved: number them by cell again
                    again = cell_order(self._pos, self._rad, self.skin)
                    if not np.array_equal(again, np.arange(self.n)):
                        self._renumber(again)
                        self._perm = self._perm[again]
                self._build(parallel)

    # ------------------------------------------------------------------ measurements
    @property
    def dt(self) -> float:
        return float(self.P[P_DT])

    def bond_touching(self) -> int:
        """setCohesionNow on every touching particle pair; returns bonds made."""
        return int(bond_touching(self._pi.shape[0], self._pi, self._pj, self._pos, self._rad, self.P, self._active, self._bonded,
                                 self._nform, self._adh))

    def activate_touching(self) -> None:
        """Create contacts for all overlapping pairs (one force evaluation, no motion)."""
        pair_forces(self._pi.shape[0], self._pi, self._pj, self._pos, self._vel, self._angvel, self._rad, self.P, self._active,
                    self._bonded, self._nform, self._fs, self._mb, self._mt, self._nprev, self._adh, self._fpair, self._tpi, self._tpj,
                    self._fmag)

    def contacts_pp(self) -> int:
        return int(self._active.sum())

    def bonds_intact(self) -> int:
        return int(self._bonded.sum())

    def bonds_formed(self) -> int:
        return int(self._nform.sum()) + self.dropped_formed

    def unbalanced(self) -> float:
        """Yade's unbalanced force: mean |resultant on bodies| / mean |contact force|."""
        nc = int(self._active.sum()) + int(self.wsum[1])
        if nc == 0 or self.n == 0:
            return float("inf")
        mean_contact = (float(self._fmag.sum()) + float(self.wsum[0])) / nc
        if mean_contact <= 0.0:
            return float("inf")
        return float(self._fnorm.mean()) / mean_contact

    def coordination(self) -> float:
        """Mean number of contacts per particle (particle-particle and walls)."""
        if self.n == 0:
            return 0.0
        return (2.0 * self.contacts_pp() + float(self.wsum[1])) / self.n

    def contact_counts(self) -> np.ndarray:
        """Contacts of each particle (particles and walls), in the caller's numbering."""
        a = self._active.astype(bool)
        nc = np.bincount(self._pi[a], minlength=self.n) + np.bincount(self._pj[a], minlength=self.n)
        return self._to_caller(nc + (self._slot_kn > 0.0).sum(axis=1))

    def kinetic_energy(self) -> float:
        return float(self._ke.sum())


for _name in PARTICLE_ARRAYS + PAIR_SCALARS + PAIR_VECTORS + NUMBERED:
    setattr(Simulation, _name, _InCallerOrder(_name))
del _name
