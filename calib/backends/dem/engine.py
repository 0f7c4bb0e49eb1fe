"""The simulation state (all of it, in one place) and the step loop.

:class:`Simulation` holds the particles (structure of arrays), the pair and
wall-contact state, the walls and their rigid groups, and advances them with
:func:`advance`, a compiled loop that calls the small kernels of
``contact``, ``walls`` and ``integrate`` and returns whenever the Verlet list
must be rebuilt. No array is allocated inside the step loop; rebuilds
allocate the new pair arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from calib.backends.dem.config import CACHE

from calib.backends.dem.contact import P_DT, bond_touching, pair_forces
from calib.backends.dem.integrate import integrate
from calib.backends.dem.neighbours import MAX_WALLS_PER_PARTICLE, _transfer, adjacency, build_pairs, wall_candidates
from calib.backends.dem.walls import WallSet, group_loads, wall_forces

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
        integrate(n, pos, vel, angvel, inv_m, inv_i, m_grav, adj_ptr, adj_pair, pi, fpair, tpi, tpj, wf, wt, P, fnorm, ke, disp2, pos0)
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


class Simulation:
    """Particles + walls + contact state; ``step(k)`` advances k steps.

    Args:
        pos_m, rad_m: centres (n, 3) and radii (n,) [m].
        P: parameter vector (see ``contact``).
        walls: the walls (may be empty).
        density_kg_m3: particle density (true masses).
        mass_scale: inertia multiplier (gravity force unscaled).
        skin_m: Verlet skin.
    """

    def __init__(self, pos_m, rad_m, P, walls: WallSet | None, density_kg_m3: float, mass_scale: float = 1.0, skin_m: float | None = None):
        self.pos = np.ascontiguousarray(pos_m, dtype=np.float64).copy()
        self.rad = np.ascontiguousarray(rad_m, dtype=np.float64).copy()
        n = self.n = self.pos.shape[0]
        self.P = np.ascontiguousarray(P, dtype=np.float64)
        self.walls = walls if walls is not None else WallSet.empty()
        self.vel = np.zeros((n, 3))
        self.angvel = np.zeros((n, 3))
        mass = density_kg_m3 * 4.0 / 3.0 * math.pi * self.rad**3
        self.mass = mass
        self.inv_m = 1.0 / (mass_scale * mass)
        self.inv_i = 1.0 / (0.4 * mass_scale * mass * self.rad**2)
        self.m_grav = mass.copy()
        self.skin = float(skin_m) if skin_m is not None else 0.15 * 2.0 * float(self.rad.mean() if n else 1e-3)
        nw = self.walls.count
        k = MAX_WALLS_PER_PARTICLE
        self.wact = np.zeros((n, max(nw, 1)), np.int8)
        self.wfs = np.zeros((n, max(nw, 1), 3))
        self.wnp = np.zeros((n, max(nw, 1), 3))
        self.cand = -np.ones((n, k), np.int64)
        self.ncand = np.zeros(n, np.int64)
        self.slot_f = np.zeros((n, k, 3))
        self.slot_mag = np.zeros((n, k))
        self.slot_kn = np.zeros((n, k))
        self.wf = np.zeros((n, 3))
        self.wt = np.zeros((n, 3))
        self.fnorm = np.zeros(n)
        self.ke = np.zeros(n)
        self.disp2 = np.zeros(n)
        self.pos0 = self.pos.copy()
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
        self.ptr = np.zeros(n + 1, np.int64)
        self.pi = np.zeros(0, np.int64)
        self.pj = np.zeros(0, np.int64)
        self._alloc_pairs(0)
        self.rebuild()

    # ------------------------------------------------------------------ neighbour list
    def _alloc_pairs(self, m: int) -> None:
        self.active = np.zeros(m, np.int8)
        self.bonded = np.zeros(m, np.int8)
        self.nform = np.zeros(m, np.int64)
        self.fs = np.zeros((m, 3))
        self.mb = np.zeros((m, 3))
        self.mt = np.zeros((m, 3))
        self.nprev = np.zeros((m, 3))
        self.adh = np.zeros((m, 4))
        self.fpair = np.zeros((m, 3))
        self.tpi = np.zeros((m, 3))
        self.tpj = np.zeros((m, 3))
        self.fmag = np.zeros(m)

    def rebuild(self) -> None:
        """Rebuild the Verlet list and wall candidates, carrying contact state."""
        old = (self.ptr, self.pj, self.active, self.bonded, self.nform, self.fs, self.mb, self.mt, self.nprev, self.adh)
        formed_before = int(self.nform.sum())
        ptr, pi, pj = build_pairs(self.pos, self.rad, self.skin)
        self.ptr, self.pi, self.pj = ptr, pi, pj
        self._alloc_pairs(pi.shape[0])
        if old[1].shape[0] and pi.shape[0]:
            _transfer(self.n, ptr, pj, *old, self.active, self.bonded, self.nform, self.fs, self.mb, self.mt, self.nprev, self.adh)
        self.dropped_formed += formed_before - int(self.nform.sum())
        self.adj_ptr, self.adj_pair = adjacency(self.n, pi.shape[0], pi, pj)
        w = self.walls
        if w.count:
            wall_candidates(self.n, self.pos, self.rad, self.skin, w.axis, w.geom, w.group, w.on, self.goff, self.cand, self.ncand, self.wact)
        else:
            self.ncand[:] = 0
        self.wlist = np.flatnonzero(self.ncand > 0).astype(np.int64)
        self.wf[:] = 0.0
        self.wt[:] = 0.0
        self.pos0[:] = self.pos
        self.gdisp[:] = 0.0
        self.rebuilds += 1

    # ------------------------------------------------------------------ stepping
    def step(self, nsteps: int, quench: bool = False) -> None:
        """Advance exactly ``nsteps`` steps (rebuilding the lists as needed)."""
        left = int(nsteps)
        w = self.walls
        axis = w.axis if w.count else np.zeros(1, np.int64)
        geom = w.geom if w.count else np.zeros((1, 5))
        group = w.group if w.count else np.zeros(1, np.int64)
        on = w.on if w.count else np.zeros(1, np.int8)
        while left > 0:
            done, need = advance(left, 0.5 * self.skin, quench, self.n, self.pi.shape[0], self.pos, self.vel, self.angvel, self.rad,
                                 self.inv_m, self.inv_i, self.m_grav, self.P, self.pi, self.pj, self.active, self.bonded, self.nform,
                                 self.fs, self.mb, self.mt, self.nprev, self.adh, self.fpair, self.tpi, self.tpj, self.fmag,
                                 self.adj_ptr, self.adj_pair, self.wlist.shape[0], self.wlist, self.cand, self.ncand,
                                 axis, geom, group, on, self.goff, self.gvel, self.gdisp,
                                 self.wact, self.wfs, self.wnp, self.slot_f, self.slot_mag, self.slot_kn, self.wf, self.wt,
                                 self.fnorm, self.ke, self.disp2, self.pos0, self.gforce, self.gkn, self.gcount, self.wsum,
                                 self.servo, self.acc, self.ke_prev)
            left -= done
            self.steps += done
            if need:
                self.rebuild()

    # ------------------------------------------------------------------ measurements
    @property
    def dt(self) -> float:
        return float(self.P[P_DT])

    def bond_touching(self) -> int:
        """setCohesionNow on every touching particle pair; returns bonds made."""
        return int(bond_touching(self.pi.shape[0], self.pi, self.pj, self.pos, self.rad, self.P, self.active, self.bonded, self.nform, self.adh))

    def activate_touching(self) -> None:
        """Create contacts for all overlapping pairs (one force evaluation, no motion)."""
        pair_forces(self.pi.shape[0], self.pi, self.pj, self.pos, self.vel, self.angvel, self.rad, self.P, self.active, self.bonded,
                    self.nform, self.fs, self.mb, self.mt, self.nprev, self.adh, self.fpair, self.tpi, self.tpj, self.fmag)

    def contacts_pp(self) -> int:
        return int(self.active.sum())

    def bonds_intact(self) -> int:
        return int(self.bonded.sum())

    def bonds_formed(self) -> int:
        return int(self.nform.sum()) + self.dropped_formed

    def unbalanced(self) -> float:
        """Yade's unbalanced force: mean |resultant on bodies| / mean |contact force|."""
        nc = int(self.active.sum()) + int(self.wsum[1])
        if nc == 0 or self.n == 0:
            return float("inf")
        mean_contact = (float(self.fmag.sum()) + float(self.wsum[0])) / nc
        if mean_contact <= 0.0:
            return float("inf")
        return float(self.fnorm.mean()) / mean_contact

    def coordination(self) -> float:
        """Mean number of contacts per particle (particle-particle and walls)."""
        if self.n == 0:
            return 0.0
        return (2.0 * self.contacts_pp() + float(self.wsum[1])) / self.n

    def contact_counts(self) -> np.ndarray:
        """Contacts of each particle (particles and walls)."""
        a = self.active.astype(bool)
        nc = np.bincount(self.pi[a], minlength=self.n) + np.bincount(self.pj[a], minlength=self.n)
        return nc + (self.slot_kn > 0.0).sum(axis=1)

    def kinetic_energy(self) -> float:
        return float(self.ke.sum())
