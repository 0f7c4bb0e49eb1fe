"""Spatial order of the particles: a renumbering that changes nothing but the order of sums.

The engine steps large samples with their particles renumbered by cell of the
neighbour grid (``Simulation.spatial_sort``; by default from
``engine.SORT_MIN_SPHERES`` spheres). These tests check that a renumbering
carries every particle's and every pair's state with it (closed form: the
same pair seen from its other end has its vectors negated), that a sorted
run follows an unsorted one to rounding over a short run, and that callers
always read the arrays in their own numbering.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from calib.backends.dem import DemBackend, engine
from calib.backends.dem import contact as C
from calib.backends.dem import shearbox as SB
from calib.backends.dem.engine import G_LOWER, G_PLATE, S_ALPHA, S_KREF, S_ON, S_TARGET, S_VMAX, Simulation
from calib.backends.dem.neighbours import cell_order, grid
from calib.backends.dem.walls import WallSet
from calib.fidelity import PRESETS
from calib.shear import ParticleMaterial, ShearTest
from calib.shear import procedure as proc

from dem_helpers import RHO, make_params

VECTORS = ("fs", "mb", "mt", "nprev", "fpair")  # defined from the pair's i to its j
SCALARS = ("active", "bonded", "nform", "adh", "fmag")


def cluster(seed: int = 4, n: int = 40) -> Simulation:
    """Spheres on a jittered lattice, neighbours overlapping, some on a floor wall; random state everywhere."""
    rng = np.random.default_rng(seed)
    r = 1e-3
    side = int(math.ceil(n ** (1 / 3)))
    cells = np.array([(x, y, z) for x in range(side) for y in range(side) for z in range(side)][:n], float)
    pos = (cells * 1.9 * r + r) + rng.uniform(-0.05 * r, 0.05 * r, (n, 3))
    pos[:, 2] -= 0.02 * r  # the bottom layer presses into the floor
    rad = r * rng.uniform(0.97, 1.03, n)
    order = rng.permutation(n)  # not in spatial order
    walls = WallSet.empty()
    walls.add("floor", 2, 0.0, -1.0, 1.0, -1.0, 1.0, 0)
    P = make_params(scoh=1e5, tcoh=1e5, etar=0.3, etatw=0.3, gz=-9.81)
    sim = Simulation(pos[order], rad[order], P, walls, RHO, skin_m=0.3 * r)
    sim.spatial_sort = False
    m = sim.pi.shape[0]
    assert m > 2 * n  # a connected cluster: many candidate pairs
    sim.vel[:] = rng.normal(0.0, 1e-3, (n, 3))
    sim.angvel[:] = rng.normal(0.0, 1.0, (n, 3))
    sim.activate_touching()
    sim.bond_touching()
    assert sim.active.sum() > n and sim.bonded.sum() > n // 2
    sim.step(30)  # shear springs, moments, wall springs build up
    assert np.abs(sim.fs).max() > 0 and np.abs(sim.mb).max() > 0 and np.abs(sim.wfs).max() > 0
    return sim


def pair_state(sim: Simulation) -> dict[tuple[int, int], dict[str, np.ndarray]]:
    return {(int(i), int(j)): {k: getattr(sim, k)[q].copy() for k in VECTORS + SCALARS + ("tpi", "tpj")}
            for q, (i, j) in enumerate(zip(sim.pi, sim.pj))}


def test_cell_order_numbers_cells_with_the_longest_axis_slowest_and_keeps_order_within_a_cell():
    rad = np.full(6, 0.5)
    skin = 0.0  # cell size = 2 R + skin = 1
    # a slab: long in x (4 cells), 2 in y, 1 in z
    pos = np.array([[3.5, 0.5, 0.5], [0.5, 1.5, 0.5], [0.2, 0.5, 0.5], [0.7, 0.4, 0.5], [2.5, 1.5, 0.5], [1.5, 0.5, 0.5]])
    lo, csize, nc = grid(pos, rad, skin)
    assert csize == 1.0 and list(nc) == [4, 2, 1]
    order = cell_order(pos, rad, skin)
    # key = (cx * ny + cy) * nz + cz: cells (0,0): particles 2, 3 (in that order), (0,1): 1, (1,0): 5, (2,1): 4, (3,0): 0
    assert list(order) == [2, 3, 1, 5, 4, 0]
    assert list(cell_order(pos[order], rad, skin)) == list(range(6))  # a sorted state sorts to itself


def test_renumbering_carries_every_pair_and_particle_state_exactly():
    sim = cluster()
    before = pair_state(sim)
    particles = {k: getattr(sim, k).copy() for k in engine.PARTICLE_ARRAYS}
    n = sim.n
    order = np.random.default_rng(1).permutation(n)
    sim.renumber(order)
    for k, old in particles.items():
        np.testing.assert_array_equal(getattr(sim, k), old[order], err_msg=k)
    assert sim.pi.shape[0] == len(before)
    assert np.all(sim.pi < sim.pj) and np.all(np.diff(sim.pi * n + sim.pj) > 0)  # sorted by (i, j) again
    swapped = 0
    for q, (a, b) in enumerate(zip(sim.pi, sim.pj)):
        i, j = int(order[a]), int(order[b])
        if i < j:
            old = before[(i, j)]
            for k in VECTORS + SCALARS + ("tpi", "tpj"):
                np.testing.assert_array_equal(getattr(sim, k)[q], old[k], err_msg=k)
        else:  # the same pair seen from its other end
            swapped += 1
            old = before[(j, i)]
            for k in VECTORS:
                np.testing.assert_array_equal(getattr(sim, k)[q], -old[k], err_msg=k)
            for k in SCALARS:
                np.testing.assert_array_equal(getattr(sim, k)[q], old[k], err_msg=k)
            np.testing.assert_array_equal(sim.tpi[q], old["tpj"])
            np.testing.assert_array_equal(sim.tpj[q], old["tpi"])
    assert swapped > len(before) // 4  # the permutation did turn many pairs round
    # the adjacency lists name the same pairs in the new numbering
    for p in range(sim.pi.shape[0]):
        for end in (sim.pi[p], sim.pj[p]):
            assert p in sim.adj_pair[sim.adj_ptr[end]:sim.adj_ptr[end + 1]]


def test_a_renumbered_state_gives_the_same_forces_on_each_particle_and_pair():
    """Permute, step zero time (dt = 0: the springs are only turned to the current normals), compare per pair."""
    a, b = cluster(), cluster()
    order = np.random.default_rng(2).permutation(a.n)
    b.renumber(order)
    for sim in (a, b):
        sim.P[C.P_DT] = 0.0
        sim.step(1)
    pos_b = b.pos
    np.testing.assert_array_equal(pos_b, a.pos[order])  # nothing moved
    # every particle feels the same resultant force (only the order of its sum changed)
    np.testing.assert_allclose(b.fnorm, a.fnorm[order], rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(b.wf, a.wf[order], rtol=1e-12, atol=1e-18)
    state_a = pair_state(a)
    fscale = float(np.abs(a.fpair).max())
    mscale = float(np.abs(a.mb).max())
    for q, (i2, j2) in enumerate(zip(b.pi, b.pj)):
        i, j = int(order[i2]), int(order[j2])
        sign = 1.0 if i < j else -1.0
        ref = state_a[(min(i, j), max(i, j))]
        assert b.active[q] == ref["active"] and b.bonded[q] == ref["bonded"]
        np.testing.assert_allclose(b.fpair[q], sign * ref["fpair"], rtol=0, atol=1e-12 * fscale)
        np.testing.assert_allclose(b.fs[q], sign * ref["fs"], rtol=0, atol=1e-12 * fscale)
        np.testing.assert_allclose(b.mb[q], sign * ref["mb"], rtol=0, atol=1e-12 * mscale)
        np.testing.assert_allclose(b.mt[q], sign * ref["mt"], rtol=0, atol=1e-12 * mscale)


def test_renumbering_there_and_back_is_exact():
    sim = cluster()
    pairs = pair_state(sim)
    particles = {k: getattr(sim, k).copy() for k in engine.PARTICLE_ARRAYS}
    order = np.random.default_rng(3).permutation(sim.n)
    back = np.empty_like(order)
    back[order] = np.arange(sim.n)
    sim.renumber(order)
    sim.renumber(back)
    for k, old in particles.items():
        np.testing.assert_array_equal(getattr(sim, k), old, err_msg=k)
    after = pair_state(sim)
    assert after.keys() == pairs.keys()
    for key, old in pairs.items():
        for k, v in old.items():
            np.testing.assert_array_equal(after[key][k], v, err_msg=f"{key} {k}")


# --------------------------------------------------------------------------- a short run in the shear box


def smoke_test() -> ShearTest:
    # the material of tests/backends/dem/test_dem_shearbox.py's sample (same seed: one deposition per session)
    return ShearTest(ParticleMaterial(), 19.61, fidelity=PRESETS["smoke"], seed=3)


@pytest.fixture(scope="module")
def packing():
    return DemBackend().deposit(smoke_test())


def shear_box(packing, sort: bool) -> Simulation:
    """The smoke box with 10 kPa bonds and rolling resistance, as run_shear sets it up, the lower box moving fast."""
    test = smoke_test().replace(particle=ParticleMaterial(cohesion_normal_pa=10e3, cohesion_shear_pa=10e3, eta_roll=0.05,
                                                          eta_twist=0.05))
    L, W, hl, hu = SB.geometry_m(test)
    pos = packing.positions_mm * 1e-3
    rad = packing.radii_mm * 1e-3
    dt = SB.timestep(test, rad)
    walls = SB.build_walls(L, W, hl, hu, rim=proc.shear_rim_m(3.0, float(rad.max()), float(rad.mean())), frame_top=None,
                           extra=proc.top_extra_m(float(rad.mean())))
    sim = Simulation(pos, rad, SB.make_params(test, dt), walls, test.particle.density_kg_m3, test.fidelity.mass_scale)
    sim.spatial_sort = sort
    sim.activate_touching()
    sim.bond_touching()
    sim.goff[G_PLATE, 2] = float((sim.pos[:, 2] + sim.rad).max())
    sim.servo[S_ON] = 1.0
    sim.servo[S_TARGET] = test.normal_stress_kpa * 1e3 * L * W
    sim.servo[S_ALPHA] = proc.SERVO_ALPHA
    sim.servo[S_VMAX] = proc.load_speed_cap(0.01)
    sim.servo[S_KREF] = proc.wall_kn(float(rad.mean()), test.particle.young_pa, test.wall.young_pa)
    sim.gvel[G_LOWER, 0] = 0.1  # fast, so that the short run rebuilds its lists (and renumbers) a few times
    sim.rebuild()
    return sim


def contact_set(sim: Simulation) -> set[tuple[int, int, int]]:
    a = sim.active.astype(bool)
    return set(zip(sim.pi[a].tolist(), sim.pj[a].tolist(), sim.bonded[a].tolist()))


def test_a_sorted_run_follows_the_unsorted_run_to_rounding(packing):
    """Over 200 steps (chaos amplifies a rounding difference by ~1e3 there; a wrong sign would show at once)."""
    plain, spatial = shear_box(packing, False), shear_box(packing, True)
    rad = spatial.rad.copy()
    force_plain, force_spatial = [], []
    for _ in range(10):
        for sim, forces in ((plain, force_plain), (spatial, force_spatial)):
            sim.acc[:] = 0.0
            sim.step(20)
            forces.append(sim.acc[engine.A_UPPER_X] / sim.acc[engine.A_STEPS])
    assert spatial.rebuilds >= plain.rebuilds >= 3  # the lists were rebuilt, so the particles were renumbered again
    assert spatial._perm is not None and not np.array_equal(spatial._perm, np.arange(spatial.n))
    np.testing.assert_array_equal(spatial.rad, rad)  # read in the caller's numbering
    np.testing.assert_allclose(force_spatial, force_plain, rtol=1e-9)
    d = float(2.0 * rad.mean())
    assert np.abs(spatial.pos - plain.pos).max() < 1e-9 * d
    assert np.abs(spatial.vel - plain.vel).max() < 1e-9 * np.abs(plain.vel).max()
    assert contact_set(spatial) == contact_set(plain)
    np.testing.assert_array_equal(spatial.contact_counts(), plain.contact_counts())
    assert spatial.bonds_intact() == plain.bonds_intact() and spatial.bonds_formed() == plain.bonds_formed()
    assert spatial.unbalanced() == pytest.approx(plain.unbalanced(), rel=1e-9)


def test_a_sorted_run_does_not_depend_on_how_its_steps_are_split_or_read(packing):
    one, many = shear_box(packing, True), shear_box(packing, True)
    one.step(200)
    for _ in range(10):
        many.step(20)
        assert np.isfinite(many.pos).all()  # a read in the caller's order between calls
        many.contact_counts()
    for k in ("pos", "vel", "angvel", "fs", "mb", "mt", "wfs"):
        np.testing.assert_array_equal(getattr(many, k), getattr(one, k), err_msg=k)
    np.testing.assert_array_equal(many.acc, one.acc)


def test_a_sorted_run_is_the_same_on_two_threads(packing):
    """The parallel twins (pairs, walls, integration, neighbour build and state transfer) give the same numbers."""
    serial = shear_box(packing, True)
    serial.step(200)
    before = engine.get_threads()
    try:
        engine.set_threads(2)
        threaded = shear_box(packing, True)
        threaded.step(200)
    finally:
        engine.set_threads(before)
    assert threaded.rebuilds == serial.rebuilds
    for k in ("pos", "vel", "angvel", "fs", "mb", "mt", "wfs", "fnorm"):
        np.testing.assert_array_equal(getattr(threaded, k), getattr(serial, k), err_msg=k)


def test_the_backend_sorts_large_samples_only_and_returns_curves_of_the_same_run(packing, monkeypatch):
    """SORT_MIN_SPHERES decides; a forced sort gives a run of the same sample (counts) in the caller's order."""
    assert engine.SORT_MIN_SPHERES > packing.count  # the smoke sample keeps its numbering by default
    sim = Simulation(packing.positions_mm * 1e-3, packing.radii_mm * 1e-3, make_params(), None, RHO)
    assert not sim._sorting()
    monkeypatch.setattr(engine, "SORT_MIN_SPHERES", 0)
    assert sim._sorting()
    short = smoke_test().replace(packing=packing, fidelity=dataclasses.replace(PRESETS["smoke"], shear_distance_mm=0.1))
    r = DemBackend().run(short)
    assert r.counts["spheres"] == packing.count
    assert r.diagnostics["escaped_spheres"] == 0
    assert np.isfinite(r.shear_stress_kpa).all()
