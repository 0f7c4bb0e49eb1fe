"""CohFrictMat contact law between two spheres (paper section 2.3).

Semantics follow Yade 2023.02a's ``Ip2_CohFrictMat_CohFrictMat_CohFrictPhys``
and ``Law2_ScGeom6D_CohFrictPhys_CohesionMoment`` (fragile bonds,
incremental moments, ``always_use_moment_law=False``, its default):

* Pair ``p`` joins particles ``i < j``; the normal ``n`` points from i to j,
  ``un = Ri + Rj - |xj - xi|`` is the overlap, ``Fn = kn un`` (> 0 pushes
  apart). The force on i is ``-(Fn n + Fs)``, on j its opposite.
* A contact is created when ``un > 0`` (shear force and moments start at
  zero). An unbonded (or broken) contact is removed as soon as ``Fn < 0``.
* A bond (``bonded = 1``) has a normal and a shear adhesion (Eqs. 10-11).
  It breaks (fragile) when the tension exceeds the normal adhesion or when
  ``|Fs| > shear adhesion + Fn tan(phi)``; the contact is then re-evaluated
  as unbonded within the same step (the shear limit drops to Fn tan(phi)).
* Bending and twisting moments (Eqs. 12-22) act only while the contact
  holds a bond: "in the presence of cohesion bonds, the particles cannot
  roll freely and cannot twist freely" (paper, section 2.3), and Yade's law
  runs its moment block only ``if (!cohesionBroken || always_use_moment_law)``.
  A contact that never had a bond carries no moment; when a bond breaks in
  shear the moment is not applied from that very step on, and the stored
  moment stays frozen where it was (Yade neither updates nor applies it;
  the contact cannot bond again while it lasts). A bond broken in tension
  removes the contact. A bond re-formed on a new contact
  (``bond_reformation``, Yade's setCohesionOnNewContacts) is a new
  interaction: its moments start at zero.
* The effect ``rolling_resistance_unbonded`` (``P_MOMENT_ALWAYS``, Yade's
  ``always_use_moment_law=True``) applies the moments on every contact,
  bonded or not; after a bond breaks its stored moment carries on.
* Moment limits: ``eta_r min(R) |Fn|`` and ``eta_tw min(R) |Fn|`` (Eqs.
  19-20, Yade's maxRollPl * |normalForce|). Yade 2023.02a has no rolling or
  twisting adhesion on a bond and never breaks a bond by a moment; the
  adhesion slots stay in the state at 0 for a later Yade's semantics.

Everything is SI. Kernels are pure functions over arrays; the only state they
touch is the pair state passed in.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from calib.backends.dem.config import CACHE, PARALLEL

# --------------------------------------------------------------------------- parameter vector
# One float64 vector carries the scalar model parameters into every kernel.
P_E = 0  # particle Young's modulus [Pa]
P_NU = 1  # particle ks/kn ratio [-]
P_TANPHI = 2  # tan of the interparticle friction angle
P_ETAR = 3  # rolling resistance coefficient eta_r
P_ETATW = 4  # twisting resistance coefficient eta_tw
P_AKR = 5  # alpha_kr (Eq. 15)
P_AKTW = 6  # alpha_ktw (Eq. 16)
P_DT = 7  # time step [s]
P_ROLL_KN = 8  # 1: kr = R1 R2 kn alpha_kr (effect rolling_stiffness_basis="kn")
P_TWIST_SHEAR = 9  # 1: twisting limit eta_tw R |Fs| (effect twist_limit_basis="shear")
P_REFORM = 10  # 1: bond new contacts as they form (setCohesionOnNewContacts)
P_SCOH = 11  # sigma_coh [Pa]
P_TCOH = 12  # tau_coh [Pa]
P_CONSOL = 13  # consolidation cohesion c [-]: bond strength gain per N of normal force at the end of loading
P_EW = 14  # wall Young's modulus [Pa]
P_NUW = 15  # wall ks/kn ratio
P_TANPHIW = 16  # tan of the sphere-wall friction angle (min of both, as Yade)
P_DAMP = 17  # Cundall damping lambda_d
P_GZ = 18  # gravity acceleration along z [m/s^2] (negative: down)
P_GX = 19  # gravity acceleration along x [m/s^2] (tilted-gravity tests)
P_MOMENT_ALWAYS = 20  # 1: moments on every contact (effect rolling_resistance_unbonded); 0: bonded only
P_COUNT = 21


@njit(cache=CACHE, error_model="numpy")
def sgn(x):
    """sign(x) with sign(0) = 0, as Yade's math::sign."""
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@njit(cache=CACHE, error_model="numpy")
def stiffness(Ri, Rj, E, nu, akr, aktw, roll_kn):
    """kn, ks, kr, ktw of a sphere-sphere contact (same material)."""
    kn = 2.0 * E * Ri * E * Rj / (E * Ri + E * Rj)  # Eq. 3: harmonic mean of E R
    if nu > 0.0:
        ks = 2.0 * E * Ri * nu * E * Rj * nu / (E * Ri * nu + E * Rj * nu)  # Eq. 4: = nu kn
    else:
        ks = 0.0
    base = kn if roll_kn > 0.0 else ks
    kr = Ri * Rj * base * akr  # Eq. 15 (or ref. [12] with kn)
    ktw = Ri * Rj * ks * aktw  # Eq. 16
    return kn, ks, kr, ktw


@njit(cache=CACHE, error_model="numpy")
def pair_stiffness(Ri, Rj, P):
    """kn, ks, kr, ktw from the parameter vector."""
    return stiffness(Ri, Rj, P[P_E], P[P_NU], P[P_AKR], P[P_AKTW], P[P_ROLL_KN])


@njit(cache=CACHE, error_model="numpy")
def adhesions(Ri, Rj, scoh, tcoh):
    """Adhesions of a new bond (Eqs. 10-11): (exists, normal, shear).

    normal = sigma_coh r^2, shear = tau_coh r^2 with r = min(Ri, Rj). Yade
    2023.02a's CohFrictPhys has no rolling or twisting adhesion: a bond's
    moments are limited by eta R |Fn| like any contact's. A bond without any
    strength is not made. (Consolidation cohesion strengthens bonds later,
    once the normal load is on: see ``consolidated``.)
    """
    r = min(Ri, Rj)
    an = scoh * r * r  # Eq. 10
    as_ = tcoh * r * r  # Eq. 11
    if an <= 0.0 and as_ <= 0.0:
        return False, 0.0, 0.0
    return True, an, as_


@njit(cache=CACHE, error_model="numpy")
def consolidated(an, as_, Fn, consol):
    """Effect consolidation_cohesion: a bond's adhesions after consolidation.

    normal' = normal + c max(Fn, 0), shear' = shear + c max(Fn, 0) [N], with
    Fn the contact's normal force [N] once the normal load is on and c [-]
    the effect's coefficient: per unit bond area r^2, the strengths grow by
    c times the contact pressure Fn / r^2 the bond was consolidated under.
    """
    gain = consol * max(Fn, 0.0)
    return an + gain, as_ + gain


@njit(cache=CACHE, error_model="numpy")
def rotate(vx, vy, vz, ox, oy, oz, tx, ty, tz):
    """ScGeom::rotate: v -= v x orth; v -= v x twist (small-angle rotation)."""
    ax = vy * oz - vz * oy
    ay = vz * ox - vx * oz
    az = vx * oy - vy * ox
    vx -= ax
    vy -= ay
    vz -= az
    ax = vy * tz - vz * ty
    ay = vz * tx - vx * tz
    az = vx * ty - vy * tx
    return vx - ax, vy - ay, vz - az


@njit(cache=CACHE, error_model="numpy")
def limit(vx, vy, vz, vmax):
    """Scale (vx, vy, vz) down to length vmax if longer (Eqs. 8, 21, 22)."""
    v2 = vx * vx + vy * vy + vz * vz
    if v2 > vmax * vmax:
        ratio = vmax / math.sqrt(v2)
        return vx * ratio, vy * ratio, vz * ratio
    return vx, vy, vz


@njit(cache=CACHE, parallel=PARALLEL, error_model="numpy")
def pair_forces(npairs, pi, pj, pos, vel, angvel, rad, P, active, bonded, nform, fs, mb, mt, nprev, adh, fout, tiout, tjout, fmag):
    """One step of the CohFrictMat law on every candidate pair p = (i, j).

    Each pair writes only its own slots: fout[p] force on i, tiout[p] torque
    on i, tjout[p] torque on j, fmag[p] = |Fn n + Fs| (for the unbalanced
    force). The body calls only scalar helpers (no array arguments), so that
    no reference counting runs in the loop.

    A candidate pair without a contact holds zeros in every slot (they are
    allocated so, and zeroed when a contact is lost); a pair that neither had
    a contact nor touches now is therefore skipped without writing, and
    ``integrate`` skips it too. Moment increments are computed only where a
    moment can act this step. Both are savings only: the numbers are those of
    the full evaluation, bit for bit.
    """
    dt = P[P_DT]
    E = P[P_E]
    nu = P[P_NU]
    akr = P[P_AKR]
    aktw = P[P_AKTW]
    roll_kn = P[P_ROLL_KN]
    tanphi = P[P_TANPHI]
    etar = P[P_ETAR]
    etatw = P[P_ETATW]
    reform = P[P_REFORM] > 0.0
    twist_shear = P[P_TWIST_SHEAR] > 0.0
    scoh = P[P_SCOH]
    tcoh = P[P_TCOH]
    moment_always = P[P_MOMENT_ALWAYS] > 0.0
    for p in prange(npairs):
        i = pi[p]
        j = pj[p]
        dx = pos[j, 0] - pos[i, 0]
        dy = pos[j, 1] - pos[i, 1]
        dz = pos[j, 2] - pos[i, 2]
        dist = math.sqrt(dx * dx + dy * dy + dz * dz)
        Ri = rad[i]
        Rj = rad[j]
        un = Ri + Rj - dist
        alive = active[p] == 1 or (un > 0.0 and dist > 0.0)
        if not alive:  # no contact before or now: its slots hold zeros already (see the docstring)
            continue
        nx = dx / dist
        ny = dy / dist
        nz = dz / dist
        kn, ks, kr, ktw = stiffness(Ri, Rj, E, nu, akr, aktw, roll_kn)
        if active[p] == 0:  # a fresh contact: springs start at zero
            active[p] = 1
            bonded[p] = 0
            for k in range(3):
                fs[p, k] = 0.0
                mb[p, k] = 0.0
                mt[p, k] = 0.0
            nprev[p, 0] = nx
            nprev[p, 1] = ny
            nprev[p, 2] = nz
            if reform:  # setCohesionOnNewContacts
                made, an, as_ = adhesions(Ri, Rj, scoh, tcoh)
                if made:
                    bonded[p] = 1
                    nform[p] += 1
                    adh[p, 0] = an
                    adh[p, 1] = as_
        # Eq. 6 (ScGeom): carry the stored shear force and moments into the
        # new tangent plane and turn them with the mean spin about the normal
        px = nprev[p, 0]
        py = nprev[p, 1]
        pz = nprev[p, 2]
        ox = py * nz - pz * ny
        oy = pz * nx - px * nz
        oz = px * ny - py * nx
        wi0 = angvel[i, 0]
        wi1 = angvel[i, 1]
        wi2 = angvel[i, 2]
        wj0 = angvel[j, 0]
        wj1 = angvel[j, 1]
        wj2 = angvel[j, 2]
        ang = 0.5 * dt * (px * (wi0 + wj0) + py * (wi1 + wj1) + pz * (wi2 + wj2))
        tx = ang * px
        ty = ang * py
        tz = ang * pz
        f0, f1, f2 = rotate(fs[p, 0], fs[p, 1], fs[p, 2], ox, oy, oz, tx, ty, tz)
        nprev[p, 0] = nx
        nprev[p, 1] = ny
        nprev[p, 2] = nz
        # Eq. 6: relative velocity at the contact (Yade's avoidGranularRatcheting form):
        # (vj - vi) alpha + wj x (-Rj n) - wi x (Ri n) = (vj - vi) alpha - (Ri wi + Rj wj) x n
        alpha = (Ri + Rj) / (Ri + Rj - un)
        sx = Ri * wi0 + Rj * wj0
        sy = Ri * wi1 + Rj * wj1
        sz = Ri * wi2 + Rj * wj2
        vx = (vel[j, 0] - vel[i, 0]) * alpha - (sy * nz - sz * ny)
        vy = (vel[j, 1] - vel[i, 1]) * alpha - (sz * nx - sx * nz)
        vz = (vel[j, 2] - vel[i, 2]) * alpha - (sx * ny - sy * nx)
        vn = vx * nx + vy * ny + vz * nz
        f0 -= ks * (vx - vn * nx) * dt
        f1 -= ks * (vy - vn * ny) * dt
        f2 -= ks * (vz - vn * nz) * dt
        # Eqs. 12-18: incremental bending and twisting moments, computed only where
        # they can act this step (a bond, or the always-on law): a bond can break
        # below but not form, and an unbonded contact's stored moments stay frozen
        rx = wj0 - wi0  # Eq. 12
        ry = wj1 - wi1
        rz = wj2 - wi2
        rn = rx * nx + ry * ny + rz * nz  # Eq. 14
        carry = bonded[p] == 1 or moment_always
        if carry and kr > 0.0:
            b0, b1, b2 = rotate(mb[p, 0], mb[p, 1], mb[p, 2], ox, oy, oz, tx, ty, tz)
            b0 -= kr * (rx - rn * nx) * dt  # Eqs. 13, 17
            b1 -= kr * (ry - rn * ny) * dt
            b2 -= kr * (rz - rn * nz) * dt
        else:
            b0 = 0.0
            b1 = 0.0
            b2 = 0.0
        if carry and ktw > 0.0:
            m0, m1, m2 = rotate(mt[p, 0], mt[p, 1], mt[p, 2], ox, oy, oz, tx, ty, tz)
            m0 -= ktw * rn * nx * dt  # Eq. 18
            m1 -= ktw * rn * ny * dt
            m2 -= ktw * rn * nz * dt
        else:
            m0 = 0.0
            m1 = 0.0
            m2 = 0.0
        Fn = kn * un  # Eq. 5
        fs2 = f0 * f0 + f1 * f1 + f2 * f2
        rmin = min(Ri, Rj)
        rollpl = etar * rmin  # Eq. 19: min(eta_r R1, eta_r R2)
        twistpl = etatw * rmin  # Eq. 20
        # failure (Yade 2023.02a's law): a broken bond re-evaluates the contact unbonded
        for _attempt in range(2):
            if bonded[p] == 0:
                if Fn < 0.0:  # no tension without a bond: the contact is lost
                    alive = False
                    break
                an = 0.0
                as_ = 0.0
            else:
                an = adh[p, 0]
                as_ = adh[p, 1]
            maxfs = max(0.0, as_ + Fn * tanphi)  # Eq. 7: Coulomb limit plus bond shear
            if bonded[p] == 1 and (-Fn > an or fs2 > maxfs * maxfs):  # fragile bond: gone for good
                bonded[p] = 0
                continue
            break
        # Yade: the moment block runs only if (!cohesionBroken || always_use_moment_law)
        moments = bonded[p] == 1 or moment_always
        afn = abs(Fn)
        maxroll = rollpl * afn  # Eq. 19: eta_r min(R) |Fn|
        if twist_shear:
            maxtwist = twistpl * min(math.sqrt(fs2), maxfs)  # ref. [12]: eta_tw min(R) |Fs|
        else:
            maxtwist = twistpl * afn  # Eq. 20: eta_tw min(R) |Fn|
        if not alive:  # the contact was lost this step: nothing stored, no force
            active[p] = 0
            bonded[p] = 0
            for k in range(3):
                fs[p, k] = 0.0
                mb[p, k] = 0.0
                mt[p, k] = 0.0
                fout[p, k] = 0.0
                tiout[p, k] = 0.0
                tjout[p, k] = 0.0
            fmag[p] = 0.0
            continue
        f0, f1, f2 = limit(f0, f1, f2, maxfs)  # Eq. 8: slide on the Coulomb limit
        fs[p, 0] = f0
        fs[p, 1] = f1
        fs[p, 2] = f2
        if moments:
            b0, b1, b2 = limit(b0, b1, b2, maxroll)  # Eq. 21
            m0, m1, m2 = limit(m0, m1, m2, maxtwist)  # Eq. 22
            mb[p, 0] = b0
            mb[p, 1] = b1
            mb[p, 2] = b2
            mt[p, 0] = m0
            mt[p, 1] = m1
            mt[p, 2] = m2
        else:  # no bond: free rolling and twisting; the stored moments stay frozen (as Yade's)
            b0 = b1 = b2 = m0 = m1 = m2 = 0.0
        # Eq. 9: total force on i; torques about each centre (lever to the contact point)
        g0 = -(Fn * nx + f0)
        g1 = -(Fn * ny + f1)
        g2 = -(Fn * nz + f2)
        fout[p, 0] = g0
        fout[p, 1] = g1
        fout[p, 2] = g2
        fmag[p] = math.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
        cx = ny * g2 - nz * g1
        cy = nz * g0 - nx * g2
        cz = nx * g1 - ny * g0
        li = Ri - 0.5 * un
        lj = Rj - 0.5 * un
        q0 = b0 + m0
        q1 = b1 + m1
        q2 = b2 + m2
        tiout[p, 0] = li * cx - q0
        tiout[p, 1] = li * cy - q1
        tiout[p, 2] = li * cz - q2
        tjout[p, 0] = lj * cx + q0
        tjout[p, 1] = lj * cy + q1
        tjout[p, 2] = lj * cz + q2


@njit(cache=CACHE, error_model="numpy")
def overlap(pos, rad, i, j):
    """Overlap of spheres i and j (> 0 when they touch) [m]."""
    dx = pos[j, 0] - pos[i, 0]
    dy = pos[j, 1] - pos[i, 1]
    dz = pos[j, 2] - pos[i, 2]
    return rad[i] + rad[j] - math.sqrt(dx * dx + dy * dy + dz * dz)


@njit(cache=CACHE, error_model="numpy")
def bond_touching(npairs, pi, pj, pos, rad, P, active, bonded, nform, adh):
    """setCohesionNow: bond every touching particle pair (Eqs. 10-11)."""
    made = 0
    for p in range(npairs):
        i = pi[p]
        j = pj[p]
        un = overlap(pos, rad, i, j)
        if active[p] == 1 and un > 0.0:
            ok, an, as_ = adhesions(rad[i], rad[j], P[P_SCOH], P[P_TCOH])
            if ok:
                if bonded[p] == 0:
                    nform[p] += 1
                bonded[p] = 1
                adh[p, 0] = an
                adh[p, 1] = as_
                made += 1
    return made


@njit(cache=CACHE, error_model="numpy")
def consolidate(npairs, pi, pj, pos, rad, P, active, bonded, adh):
    """Effect consolidation_cohesion: strengthen every intact bond by c times its
    present normal force (``consolidated``); called once, at the end of loading.

    Bonds are not made by it: a contact without a bond stays unbonded. Returns
    the number of bonds strengthened.
    """
    consol = P[P_CONSOL]
    done = 0
    for p in range(npairs):
        if active[p] != 1 or bonded[p] != 1:
            continue
        i = pi[p]
        j = pj[p]
        un = overlap(pos, rad, i, j)
        kn, ks, kr, ktw = pair_stiffness(rad[i], rad[j], P)
        an, as_ = consolidated(adh[p, 0], adh[p, 1], kn * un, consol)
        adh[p, 0] = an
        adh[p, 1] = as_
        done += 1
    return done


def new_params() -> np.ndarray:
    """A zeroed parameter vector of the right length."""
    return np.zeros(P_COUNT, dtype=np.float64)
