"""Walls: finite, double-sided, axis-aligned rectangles (steel, FrictMat-like).

A wall ``w`` lies in the plane ``x[axis] = coord`` and spans
``[lo_b, hi_b] x [lo_c, hi_c]`` along the two other axes
``b = (axis+1) % 3`` and ``c = (axis+2) % 3``. Each wall belongs to a rigid
group (upper box, lower box, load plate, fill frame) whose offset and
velocity move all its walls together.

The sphere-wall law is Yade's ``Ip2_FrictMat_FrictMat_FrictPhys`` +
``Law2_ScGeom_FrictPhys_CundallStrack`` on an ``Ig2_Box_Sphere_ScGeom``
geometry: the wall's "radius" is the sphere's radius, so
kn = 2 Ew R Es R / (Ew R + Es R) and ks = 2 Ew R nuw Es R nus / (Ew R nuw + Es R nus);
friction angle = min(sphere, wall); no bond, no rolling or twisting moment;
the contact is removed when it separates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from calib.backends.dem.config import CACHE, PARALLEL

from calib.backends.dem.contact import P_DT, P_E, P_EW, P_NU, P_NUW, P_TANPHIW, limit, rotate


@dataclass
class WallSet:
    """Geometry of all walls (SoA). Offsets/velocities are per group."""

    axis: np.ndarray  # (nw,) int64
    geom: np.ndarray  # (nw, 5) coord, lo_b, hi_b, lo_c, hi_c  [m], group frame
    group: np.ndarray  # (nw,) int64
    on: np.ndarray  # (nw,) int8: 1 active, 0 removed
    names: list[str]

    @classmethod
    def empty(cls) -> "WallSet":
        return cls(np.zeros(0, np.int64), np.zeros((0, 5)), np.zeros(0, np.int64), np.zeros(0, np.int8), [])

    def add(self, name: str, axis: int, coord: float, lo_b: float, hi_b: float, lo_c: float, hi_c: float, group: int) -> int:
        self.axis = np.append(self.axis, np.int64(axis))
        self.geom = np.vstack([self.geom, np.array([[coord, lo_b, hi_b, lo_c, hi_c]], dtype=np.float64)])
        self.group = np.append(self.group, np.int64(group))
        self.on = np.append(self.on, np.int8(1))
        self.names.append(name)
        return len(self.names) - 1

    @property
    def count(self) -> int:
        return len(self.names)


def wall_stiffness_py(R: float, Es: float, nus: float, Ew: float, nuw: float) -> tuple[float, float]:
    """kn, ks of a sphere-wall contact (Yade: wall radius = sphere radius)."""
    kn = 2.0 * Ew * R * Es * R / (Ew * R + Es * R)
    ks = 2.0 * Ew * R * nuw * Es * R * nus / (Ew * R * nuw + Es * R * nus) if nuw > 0 and nus > 0 else 0.0
    return kn, ks


@njit(cache=CACHE, error_model="numpy")
def _clamp(x, lo, hi):
    return min(max(x, lo), hi)


@njit(cache=CACHE, error_model="numpy")
def closest(a, coord, lob, hib, loc, hic, o0, o1, o2, x0, x1, x2):
    """Closest point of a wall (axis a, shifted by (o0, o1, o2)) to (x0, x1, x2)."""
    if a == 0:  # b = y, c = z
        return coord + o0, _clamp(x1, lob + o1, hib + o1), _clamp(x2, loc + o2, hic + o2)
    if a == 1:  # b = z, c = x
        return _clamp(x0, loc + o0, hic + o0), coord + o1, _clamp(x2, lob + o2, hib + o2)
    return _clamp(x0, lob + o0, hib + o0), _clamp(x1, loc + o1, hic + o1), coord + o2  # a == 2: b = x, c = y


@njit(cache=CACHE, error_model="numpy")
def closest_point(axis, geom, w, off, x0, x1, x2):
    """Closest point of wall w (shifted by its group offset) to (x0, x1, x2)."""
    return closest(axis[w], geom[w, 0], geom[w, 1], geom[w, 2], geom[w, 3], geom[w, 4], off[0], off[1], off[2], x0, x1, x2)


@njit(cache=CACHE, parallel=PARALLEL, error_model="numpy")
def wall_forces(nwl, wlist, cand, ncand, pos, vel, angvel, rad, axis, geom, group, on, goff, gvel, P, wact, wfs, wnp, slot_f, slot_mag, slot_kn, wf, wt):
    """The sphere-wall law for every particle that has candidate walls.

    Writes the force of each (particle, candidate slot) into slot_f (on the
    sphere), |F| into slot_mag, kn into slot_kn (0: no contact), and the sums
    into wf, wt. Scalar helpers only inside the loop (no reference counting).
    """
    dt = P[P_DT]
    Es = P[P_E]
    Ew = P[P_EW]
    nus = P[P_NU]
    nuw = P[P_NUW]
    tanw = P[P_TANPHIW]
    for k in prange(nwl):
        i = wlist[k]
        F0 = 0.0
        F1 = 0.0
        F2 = 0.0
        T0 = 0.0
        T1 = 0.0
        T2 = 0.0
        x0 = pos[i, 0]
        x1 = pos[i, 1]
        x2 = pos[i, 2]
        R = rad[i]
        for s in range(ncand[i]):
            w = cand[i, s]
            slot_f[i, s, 0] = 0.0
            slot_f[i, s, 1] = 0.0
            slot_f[i, s, 2] = 0.0
            slot_mag[i, s] = 0.0
            slot_kn[i, s] = 0.0
            g = group[w]
            q0, q1, q2 = closest(axis[w], geom[w, 0], geom[w, 1], geom[w, 2], geom[w, 3], geom[w, 4],
                                 goff[g, 0], goff[g, 1], goff[g, 2], x0, x1, x2)
            dx = x0 - q0
            dy = x1 - q1
            dz = x2 - q2
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            un = R - dist
            if on[w] == 0 or un <= 0.0 or dist == 0.0:  # no contact; a separating one is removed
                wact[i, w] = 0
                continue
            nx = dx / dist  # from the wall to the sphere
            ny = dy / dist
            nz = dz / dist
            if wact[i, w] == 0:  # fresh contact
                wact[i, w] = 1
                wfs[i, w, 0] = 0.0
                wfs[i, w, 1] = 0.0
                wfs[i, w, 2] = 0.0
                wnp[i, w, 0] = nx
                wnp[i, w, 1] = ny
                wnp[i, w, 2] = nz
            # Eq. 6 (ScGeom): rotate the stored shear force into the new tangent plane
            px = wnp[i, w, 0]
            py = wnp[i, w, 1]
            pz = wnp[i, w, 2]
            ang = 0.5 * dt * (px * angvel[i, 0] + py * angvel[i, 1] + pz * angvel[i, 2])
            fx, fy, fz = rotate(wfs[i, w, 0], wfs[i, w, 1], wfs[i, w, 2], py * nz - pz * ny, pz * nx - px * nz, px * ny - py * nx,
                                ang * px, ang * py, ang * pz)
            wnp[i, w, 0] = nx
            wnp[i, w, 1] = ny
            wnp[i, w, 2] = nz
            kn = 2.0 * Ew * R * Es * R / (Ew * R + Es * R)  # Eq. 3 with the wall's E and R
            if nus > 0.0 and nuw > 0.0:
                ks = 2.0 * Ew * R * nuw * Es * R * nus / (Ew * R * nuw + Es * R * nus)  # Eq. 4
            else:
                ks = 0.0
            # velocity of the sphere's contact point relative to the wall
            lev = R - 0.5 * un
            rx = -lev * nx
            ry = -lev * ny
            rz = -lev * nz
            vx = vel[i, 0] + (angvel[i, 1] * rz - angvel[i, 2] * ry) - gvel[g, 0]
            vy = vel[i, 1] + (angvel[i, 2] * rx - angvel[i, 0] * rz) - gvel[g, 1]
            vz = vel[i, 2] + (angvel[i, 0] * ry - angvel[i, 1] * rx) - gvel[g, 2]
            vn = vx * nx + vy * ny + vz * nz
            fx -= ks * (vx - vn * nx) * dt  # Eq. 6
            fy -= ks * (vy - vn * ny) * dt
            fz -= ks * (vz - vn * nz) * dt
            Fn = kn * un  # Eq. 5
            fx, fy, fz = limit(fx, fy, fz, Fn * tanw)  # Eqs. 7-8, no bond at walls
            wfs[i, w, 0] = fx
            wfs[i, w, 1] = fy
            wfs[i, w, 2] = fz
            Fx = Fn * nx + fx
            Fy = Fn * ny + fy
            Fz = Fn * nz + fz
            slot_f[i, s, 0] = Fx
            slot_f[i, s, 1] = Fy
            slot_f[i, s, 2] = Fz
            slot_mag[i, s] = math.sqrt(Fx * Fx + Fy * Fy + Fz * Fz)
            slot_kn[i, s] = kn
            F0 += Fx
            F1 += Fy
            F2 += Fz
            T0 += ry * Fz - rz * Fy
            T1 += rz * Fx - rx * Fz
            T2 += rx * Fy - ry * Fx
        wf[i, 0] = F0
        wf[i, 1] = F1
        wf[i, 2] = F2
        wt[i, 0] = T0
        wt[i, 1] = T1
        wt[i, 2] = T2


@njit(cache=CACHE, error_model="numpy")
def group_loads(nwl, wlist, cand, ncand, group, slot_f, slot_mag, slot_kn, gforce, gkn, gcount):
    """Force the particles exert on each wall group, in fixed particle order.

    gforce[g] = -(sum of wall forces on the particles); gkn[g] = sum of the
    contacts' kn; gcount[g] = contacts; returns (sum |F|, contacts) over all walls.
    """
    for g in range(gforce.shape[0]):
        gforce[g, 0] = 0.0
        gforce[g, 1] = 0.0
        gforce[g, 2] = 0.0
        gkn[g] = 0.0
        gcount[g] = 0
    fsum = 0.0
    nc = 0
    for k in range(nwl):
        i = wlist[k]
        for s in range(ncand[i]):
            if slot_kn[i, s] > 0.0:
                g = group[cand[i, s]]
                gforce[g, 0] -= slot_f[i, s, 0]
                gforce[g, 1] -= slot_f[i, s, 1]
                gforce[g, 2] -= slot_f[i, s, 2]
                gkn[g] += slot_kn[i, s]
                gcount[g] += 1
                fsum += slot_mag[i, s]
                nc += 1
    return fsum, nc
