"""Newton's law with Cundall's non-viscous damping (Yade's NewtonIntegrator).

Leapfrog: velocities live at half steps. For each particle, in fixed order,
the forces of its pairs (gathered, never scattered, so the sum's order does
not depend on the thread count), its wall forces and gravity are summed,
then

* linear:  a = F / m',  a_k <- a_k (1 - lambda sgn(a_k (v_k + a_k dt / 2)))   (Eq. 24)
* angular: alpha = T / I', alpha_k <- alpha_k (1 - lambda sgn(alpha_k (w_k + alpha_k dt / 2)))
  (the same form: Yade's NewtonIntegrator uses cundallDamp2nd for spheres' spins)
* v += a dt, x += v dt, w += alpha dt.

A particle with inv_m = inv_i = 0 is kinematic (tests drive it).

Mass scaling: m' = mass_scale m and I' = 0.4 m' R^2 are used for inertia
only; the gravity force stays m g.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from calib.backends.dem.config import CACHE, PARALLEL
from calib.shear import procedure

from calib.backends.dem.contact import P_DAMP, P_DT, P_GX, P_GZ, sgn  # noqa: F401


def critical_timestep(radii_m: np.ndarray, density_kg_m3: float, young_pa: float) -> float:
    """Eq. 23 over the smallest radius (calib.shear.procedure.critical_timestep)."""
    return procedure.critical_timestep(float(np.min(radii_m)), density_kg_m3, young_pa)


@njit(cache=CACHE, error_model="numpy")
def cundall_damp(a, v, dt, lam):
    """Eq. 24 on one component: a (1 - lambda sgn(a (v + a dt / 2)))."""
    return a * (1.0 - lam * sgn(a * (v + 0.5 * dt * a)))


@njit(cache=CACHE, parallel=PARALLEL, error_model="numpy")
def integrate(n, pos, vel, angvel, inv_m, inv_i, m_grav, adj_ptr, adj_pair, pi, active, fpair, tpi, tpj, wf, wt, P, fnorm, ke, disp2, pos0):
    """Sum forces per particle (fixed order), damp, and advance one leapfrog step."""
    dt = P[P_DT]
    lam = P[P_DAMP]
    gz = P[P_GZ]
    gx = P[P_GX]
    for i in prange(n):
        f0 = wf[i, 0] + m_grav[i] * gx
        f1 = wf[i, 1]
        f2 = wf[i, 2] + m_grav[i] * gz
        t0 = wt[i, 0]
        t1 = wt[i, 1]
        t2 = wt[i, 2]
        for k in range(adj_ptr[i], adj_ptr[i + 1]):
            p = adj_pair[k]
            if active[p] == 0:  # no contact: its force and torques are zero
                continue
            if pi[p] == i:
                f0 += fpair[p, 0]
                f1 += fpair[p, 1]
                f2 += fpair[p, 2]
                t0 += tpi[p, 0]
                t1 += tpi[p, 1]
                t2 += tpi[p, 2]
            else:
                f0 -= fpair[p, 0]
                f1 -= fpair[p, 1]
                f2 -= fpair[p, 2]
                t0 += tpj[p, 0]
                t1 += tpj[p, 1]
                t2 += tpj[p, 2]
        fnorm[i] = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        im = inv_m[i]
        a0 = cundall_damp(f0 * im, vel[i, 0], dt, lam)  # Eq. 24
        a1 = cundall_damp(f1 * im, vel[i, 1], dt, lam)
        a2 = cundall_damp(f2 * im, vel[i, 2], dt, lam)
        v0 = vel[i, 0] + a0 * dt
        v1 = vel[i, 1] + a1 * dt
        v2 = vel[i, 2] + a2 * dt
        vel[i, 0] = v0
        vel[i, 1] = v1
        vel[i, 2] = v2
        x0 = pos[i, 0] + v0 * dt
        x1 = pos[i, 1] + v1 * dt
        x2 = pos[i, 2] + v2 * dt
        pos[i, 0] = x0
        pos[i, 1] = x1
        pos[i, 2] = x2
        ii = inv_i[i]
        w0 = angvel[i, 0]
        w1 = angvel[i, 1]
        w2 = angvel[i, 2]
        b0 = cundall_damp(t0 * ii, w0, dt, lam)  # Eq. 24 on the angular acceleration
        b1 = cundall_damp(t1 * ii, w1, dt, lam)
        b2 = cundall_damp(t2 * ii, w2, dt, lam)
        w0 += b0 * dt
        w1 += b1 * dt
        w2 += b2 * dt
        angvel[i, 0] = w0
        angvel[i, 1] = w1
        angvel[i, 2] = w2
        if im > 0.0 and ii > 0.0:
            ke[i] = 0.5 * (v0 * v0 + v1 * v1 + v2 * v2) / im + 0.5 * (w0 * w0 + w1 * w1 + w2 * w2) / ii
        else:  # a kinematic particle (infinite inertia) moves at its set velocity
            ke[i] = 0.0
        d0 = x0 - pos0[i, 0]
        d1 = x1 - pos0[i, 1]
        d2 = x2 - pos0[i, 2]
        disp2[i] = d0 * d0 + d1 * d1 + d2 * d2
