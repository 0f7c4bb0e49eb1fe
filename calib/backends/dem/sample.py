"""Steps 1-2 of the paper: generate the spheres and deposit them under gravity.

Deposition is paid once per sample, not per run: the packing it returns
depends only on what shapes it (diameters, E, nu, density, friction, the
steel walls, box, gravity, seed, fidelity), never on cohesion, eta or the
effect switches of the shear. It is deposited under the paper's model with
bonds off — so no contact carries a moment (moments act on bonded contacts
only) and the spheres roll freely — and the steel's wall friction.

The one effect of the deposition, ``deposit_friction_deg`` (packing density):
the spheres settle with that interparticle friction angle instead of the
particle's (sphere-wall: the smaller of it and the steel's), so that a lower
angle gives a denser sample. It enters the deposition key as the friction
the spheres settle with; shearing uses the particle's own angle.

Settling in bounded time (Yade's plain Cundall damping stalls at an
unbalanced force of 0.1-0.3 because the slow creep of the column keeps the
sign of the velocity):

* stage A, fall: Cundall damping FALL_DAMPING until every sphere touches
  something and the unbalanced force is below DEPOSIT_SWITCH;
* stage B, relaxation: Cundall damping DEPOSIT_DAMPING plus kinetic-energy
  quenching: each time the total kinetic energy passes a maximum every
  velocity is set to zero (a path to rest, not a change of the contact law),
  until the unbalanced force is below ``fidelity.deposit_unbalanced``.

The path to rest is not neutral: ``benchmarks/deposition.py`` deposits the
same seeds with other relaxation dampings and finds the end state (its
coordination) and tau_max moved by it beyond the seed scatter, so the
damping is part of the sample's definition, not a speed setting.

The end state is checked with the real contact law and gravity: the ratio
reported in ``Packing.meta['unbalanced_force']`` is Yade's definition.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from pathlib import Path

import numpy as np
from numba import njit

from calib.shear import Packing, ShearTest
from calib.shear import procedure as proc
from calib.backends.dem.shearbox import ENGINE_VERSION, build_walls, geometry_m, make_params, timestep
from calib.backends.dem.config import CACHE, SOURCE_DIGEST
from calib.backends.dem.contact import P_DAMP
from calib.backends.dem.engine import Simulation
from calib.errors import BackendError

DEPOSIT_DAMPING = 0.1  # Cundall lambda while relaxing (with the quench; a path choice that moves tau_max, see README)
DEPOSIT_SWITCH = 0.3  # unbalanced force that ends the fall stage
FALL_DAMPING = 0.3  # Cundall lambda while the cloud falls
CLOUD_FRACTION = 0.3  # solid fraction of the generated cloud


_MEMORY: dict[str, Packing] = {}  # in-process cache keyed by content (a few packings)
_MEMORY_SIZE = 8


def _remember(key: str, packing: Packing) -> None:
    _MEMORY[key] = packing
    while len(_MEMORY) > _MEMORY_SIZE:
        _MEMORY.pop(next(iter(_MEMORY)))


def deposit_friction_deg(test: ShearTest) -> float:
    """The interparticle friction angle the spheres settle with (effect deposit_friction_deg)."""
    e = test.effects.deposit_friction_deg
    return test.particle.friction_deg if e is None else float(e)


def deposit_key(test: ShearTest, relax_damping: float = DEPOSIT_DAMPING) -> str:
    """Content key of the deposition: everything that shapes the packing."""
    p = test.particle
    f = test.fidelity
    d = {
        "engine": ENGINE_VERSION,
        "sources": SOURCE_DIGEST[:16],  # a packing cached by older code is not reused
        # the friction the spheres settle with: the particle's, or the effect deposit_friction_deg
        "particle": [p.diameter_mm, p.diameter_std_mm, p.young_pa, p.stiffness_ratio, p.density_kg_m3, deposit_friction_deg(test)],
        "wall": [test.wall.young_pa, test.wall.stiffness_ratio, test.wall.friction_deg, test.wall.density_kg_m3],
        "box": [test.box.length_mm, test.box.width_mm, test.box.lower_height_mm, test.box.upper_height_mm],
        "fidelity": [f.box_scale, f.deposit_factor, f.deposit_unbalanced, f.deposit_max_steps],
        "timestep_s": test.timestep_s,
        "gravity": test.gravity_m_s2,
        "seed": test.seed,
        "relax_damping": relax_damping,
    }
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=float).encode()).hexdigest()[:24]


def sphere_count(test: ShearTest) -> int:
    """Spheres that fill the scaled box at the paper's solid fraction."""
    box = test.box.scaled(test.fidelity.box_scale)
    return proc.sphere_count(box.length_mm, box.width_mm, box.height_mm, test.particle.diameter_mm, test.particle.diameter_std_mm)


@njit(cache=CACHE)
def _place(cands, rad, L, W, cell, ncx, ncy, ncz, out):
    """Random sequential addition: each sphere takes the first candidate point
    (uniform in the column) that overlaps neither a wall nor a placed sphere."""
    n = rad.shape[0]
    head = -np.ones(ncx * ncy * ncz, np.int64)
    nxt = -np.ones(n, np.int64)
    c = 0
    for i in range(n):
        r = rad[i]
        placed = False
        while c < cands.shape[0] and not placed:
            x = r + cands[c, 0] * (L - 2 * r)
            y = r + cands[c, 1] * (W - 2 * r)
            z = r + cands[c, 2] * (ncz * cell - 2 * r)
            c += 1
            cx = min(int(x / cell), ncx - 1)
            cy = min(int(y / cell), ncy - 1)
            cz = min(int(z / cell), ncz - 1)
            ok = True
            for dz in range(-1, 2):
                for dy in range(-1, 2):
                    for dx in range(-1, 2):
                        ux = cx + dx
                        uy = cy + dy
                        uz = cz + dz
                        if ux < 0 or uy < 0 or uz < 0 or ux >= ncx or uy >= ncy or uz >= ncz:
                            continue
                        k = head[(uz * ncy + uy) * ncx + ux]
                        while k >= 0 and ok:
                            d2 = (out[k, 0] - x) ** 2 + (out[k, 1] - y) ** 2 + (out[k, 2] - z) ** 2
                            if d2 < (rad[k] + r) ** 2:
                                ok = False
                            k = nxt[k]
            if ok:
                out[i, 0] = x
                out[i, 1] = y
                out[i, 2] = z
                q = (cz * ncy + cy) * ncx + cx
                nxt[i] = head[q]
                head[q] = i
                placed = True
        if not placed:
            return i
    return n


def generate(test: ShearTest, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Step 1: normal diameters (clipped at 3 sd), placed at random in a column.

    The cloud fills the box's footprint at solid fraction CLOUD_FRACTION (random
    sequential addition), so that no lattice is imprinted on the packing.
    Returns positions [m], radii [m] and the top of the cloud [m].
    """
    L, W, hl, hu = geometry_m(test)
    n = sphere_count(test)
    mu = test.particle.diameter_mm * 1e-3
    sd = test.particle.diameter_std_mm * 1e-3
    d = rng.normal(mu, sd, n) if sd > 0 else np.full(n, mu)
    d = np.clip(d, *proc.diameter_bounds(mu, sd))
    rad = 0.5 * d
    volume = float((math.pi / 6.0 * d**3).sum())
    cell = float(d.max())
    height = max(volume / (CLOUD_FRACTION * L * W), 2.0 * cell)
    ncx = max(1, int(L / cell))
    ncy = max(1, int(W / cell))
    ncz = max(1, int(math.ceil(height / cell)))
    out = np.zeros((n, 3))
    for _attempt in range(8):
        cands = rng.random((40 * n, 3))
        done = _place(cands, rad, L, W, cell, ncx, ncy, ncz, out)
        if done == n:
            break
        ncz = int(ncz * 1.3) + 1  # too crowded: a taller column
    else:
        raise BackendError(f"dem: could not place {n} spheres in the {L * 1e3:.1f} x {W * 1e3:.1f} mm column")
    return out, rad, float(ncz * cell)


def _fall(sim: Simulation, max_steps: int) -> float:
    """Stage A: fall with FALL_DAMPING until every sphere touches something and the
    unbalanced force is below DEPOSIT_SWITCH (or max_steps); returns the unbalanced force."""
    unb = float("inf")
    while sim.steps < max_steps:
        sim.step(proc.DEPOSIT_CHECK_STEPS)
        unb = sim.unbalanced()
        if unb < DEPOSIT_SWITCH and (sim.contact_counts() == 0).sum() == 0:
            break
    return unb


def _relax(sim: Simulation, target: float, max_steps: int, damping: float) -> float:
    """Stage B: kinetic-energy quenching with Cundall ``damping`` until the unbalanced force
    is below ``target`` (or max_steps); returns the unbalanced force."""
    sim.P[P_DAMP] = damping
    unb = float("inf")
    while sim.steps < max_steps:
        sim.step(proc.DEPOSIT_CHECK_STEPS, quench=True)
        unb = sim.unbalanced()
        if unb < target:
            break
    return unb


def _packing_from_sim(sim: Simulation, meta: dict) -> Packing:
    return Packing(sim.pos * 1e3, sim.rad * 1e3, meta)


def deposit(test: ShearTest, cache_dir: str | Path | None = None, relax_damping: float = DEPOSIT_DAMPING) -> Packing:
    """Steps 1-2: generate and deposit; optionally cached on disk by content.

    ``relax_damping``: the Cundall damping of the relaxation stage (the default
    DEPOSIT_DAMPING; another value only to compare paths to rest, as
    ``benchmarks/deposition.py`` does)."""
    key = deposit_key(test, relax_damping)
    path = None if cache_dir is None else Path(cache_dir) / f"packing-{key}.json"
    if key in _MEMORY:
        if path is not None and not path.exists():
            _store(path, _MEMORY[key])
        return _MEMORY[key]
    if path is not None:
        if path.exists():
            try:
                packing = Packing.from_dict(json.loads(path.read_text()))
                _remember(key, packing)
                return packing
            except (OSError, ValueError, KeyError):
                pass  # a damaged cache entry is recomputed
    t0 = time.perf_counter()
    rng = np.random.default_rng(test.seed)
    pos, rad, top = generate(test, rng)
    L, W, hl, hu = geometry_m(test)
    walls = build_walls(L, W, hl, hu, rim=proc.deposit_rim_m(float(rad.mean())), frame_top=proc.frame_top_m(top, float(rad.max())),
                        extra=proc.top_extra_m(float(rad.mean())))
    dt = timestep(test, rad, mass_scale=1.0, deposit=True)  # real inertia: the fall is the physical one
    phi_deposit = deposit_friction_deg(test)
    P = make_params(test, dt, eta_r=0.0, eta_tw=0.0, cohesion=False, effects=False, damping=FALL_DAMPING,
                    friction_deg=phi_deposit)
    sim = Simulation(pos, rad, P, walls, test.particle.density_kg_m3, 1.0)
    sim.walls.on[sim.walls.names.index("plate")] = 0
    sim.rebuild()
    fid = test.fidelity
    target = fid.deposit_unbalanced
    max_steps = int(fid.deposit_max_steps)
    # fall; strike off as soon as the cloud has come down (the spheres left above
    # the box would only roll about on the surface: nothing resists rolling on an
    # unbonded contact), then relax what is left to the target
    _fall(sim, max_steps)
    steps_fall = sim.steps
    keep = sim.pos[:, 2] <= hl + hu
    removed = int((~keep).sum())
    sim = Simulation(sim.pos[keep], sim.rad[keep], P, walls, test.particle.density_kg_m3, 1.0)  # at rest, struck off
    sim.walls.on[sim.walls.names.index("plate")] = 0
    sim.walls.on[[k for k, nm in enumerate(sim.walls.names) if nm.startswith("frame.")]] = 0
    sim.rebuild()
    unb = _relax(sim, target, max_steps - steps_fall, relax_damping)
    steps_total = steps_fall + sim.steps
    quenches = int(sim.ke_prev[1])
    if not unb < target:
        raise BackendError(
            f"dem: deposition did not settle: unbalanced force {unb:.3g} > {target:g} after {steps_total} steps; "
            f"raise fidelity.deposit_max_steps or deposit_unbalanced"
        )
    top_m = float((sim.pos[:, 2] + sim.rad).max())
    solid = float((4.0 / 3.0 * math.pi * sim.rad**3).sum() / (L * W * top_m))
    meta = {
        "engine": ENGINE_VERSION,
        "key": key,
        "unbalanced_force": unb,
        "coordination": sim.coordination(),
        "coordination_particles": 2.0 * sim.contacts_pp() / sim.n,
        "steps": int(steps_total),
        "removed_above_box": removed,
        "steps_fall": int(steps_fall),
        "quenches": quenches,
        "wall_s": time.perf_counter() - t0,
        "spheres": int(sim.n),
        "seed": int(test.seed),
        "deposit_damping": relax_damping,
        "top_mm": top_m * 1e3,
        "solid_fraction": solid,
        "max_speed_m_s": float(np.sqrt((sim.vel**2).sum(axis=1)).max()),
        "dt_s": float(dt),
        "box_mm": [L * 1e3, W * 1e3, hl * 1e3, hu * 1e3],
    }
    if test.effects.deposit_friction_deg is not None:
        meta["deposit_friction_deg"] = phi_deposit
    packing = _packing_from_sim(sim, meta)
    _remember(key, packing)
    if path is not None:
        _store(path, packing)
    return packing


def _store(path: Path, packing: Packing) -> None:
    """Write a packing atomically (safe for processes sharing the folder)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(packing.to_dict()))
        tmp.replace(path)
    except OSError:
        pass  # the cache is an optimisation only
