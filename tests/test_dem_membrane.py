"""Bonded-particle membrane (particlejax.dem.membrane): follower pressure load, a confined sample at rest, gradients."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError, precision
from particlejax.core.runner import run
from particlejax.dem import membrane as mem
from particlejax.dem.generate import hexagonal_lattice


def test_straight_chain_load_is_p_times_length_along_the_normal():
    p, length, k = 3.0e6, 0.02, 11
    pts = mem.chain(k, (0.0, 0.0), (0.0, length))  # along +y, sample on the +x side
    m = mem.make_membrane([pts], 0, p, centre=(1.0, 0.01), anchored=False)
    loads = np.asarray(mem.membrane_loads(jnp.asarray(pts), m))
    spacing = length / (k - 1)
    expected = np.full(k, p * spacing)
    expected[[0, -1]] = 0.5 * p * spacing  # an end carries half a spacing
    np.testing.assert_allclose(loads[:, 0], expected, rtol=1e-6)  # along the inward normal +x
    np.testing.assert_allclose(loads[:, 1], 0.0, atol=1e-9 * p * spacing)
    np.testing.assert_allclose(loads[:, 0].sum(), p * length, rtol=1e-6)
    # the same chain with the sample on the other side pushes the other way
    m2 = mem.make_membrane([pts], 0, p, centre=(-1.0, 0.01), anchored=False)
    np.testing.assert_allclose(np.asarray(mem.membrane_loads(jnp.asarray(pts), m2))[:, 0], -expected, rtol=1e-6)


def test_zigzag_chain_load_sums_to_p_times_the_projected_length():
    """A chain nested in a rough surface (zigzag): the lumped loads sum to p rot90(x_last - x_first), the
    pressure resultant on the polyline, not p x chain length (the tributary-length form overloaded it by the
    ratio chain length / projected length: +8.7 % in the hexagonal test block)."""
    p, k = 1.0e6, 15
    pts = mem.chain(k, (0.0, 0.0), (0.0, 0.01))
    pts[1::2, 0] += 0.6e-3  # every other node 0.6 mm towards the sample: chain 1.3x longer than its span
    m = mem.make_membrane([pts], 0, p, centre=(1.0, 0.005), anchored=False)
    loads = np.asarray(mem.membrane_loads(jnp.asarray(pts), m))
    np.testing.assert_allclose(loads.sum(0), [p * 0.01, 0.0], rtol=1e-6, atol=1e-6 * p * 0.01)
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() > 1.25 * 0.01


def test_circular_chain_load_is_p_times_side_radially_inward():
    # closed regular K-gon of circumradius R: every node gets the pressure on its two half sides,
    # p * side * cos(pi/K) (side 2R sin(pi/K)), towards the centre
    p, radius, k = 2.0e5, 0.01, 24
    phi = 2 * np.pi * np.arange(k) / k
    pts = radius * np.stack([np.cos(phi), np.sin(phi)], 1) + np.array([0.3, -0.2])
    m = mem.make_membrane([pts], 0, p, closed=True, centre=(0.3, -0.2))
    loads = np.asarray(mem.membrane_loads(jnp.asarray(pts), m))
    side = 2 * radius * math.sin(math.pi / k)
    inward = -(pts - np.array([0.3, -0.2])) / radius
    node_load = p * side * math.cos(math.pi / k)
    np.testing.assert_allclose(np.linalg.norm(loads, axis=1), node_load, rtol=1e-5)
    np.testing.assert_allclose(np.einsum("kd,kd->k", loads, inward), node_load, rtol=1e-5)
    np.testing.assert_allclose(loads.sum(0), 0.0, atol=1e-5 * k * p * side)  # closed: no net force (float32 sum)
    np.testing.assert_allclose(float(mem.enclosed_area(jnp.asarray(pts), m)), 0.5 * k * radius**2 * math.sin(2 * np.pi / k),
                               rtol=1e-6)
    # an open arc (half circle) with its ends: the loads still follow the normal of the local chord
    arc = pts[: k // 2 + 1]
    m_arc = mem.make_membrane([arc], 0, p, centre=(0.3, -0.2), anchored=False)
    arc_loads = np.asarray(mem.membrane_loads(jnp.asarray(arc), m_arc))
    np.testing.assert_allclose(np.linalg.norm(arc_loads[1:-1], axis=1), node_load, rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(arc_loads[[0, -1]], axis=1), 0.5 * p * side, rtol=1e-5)


def test_bad_input_raises():
    with pytest.raises(ParameterError, match="pressure"):
        mem.make_membrane([mem.chain(3, (0, 0), (0, 1))], 0, -1.0)
    with pytest.raises(ParameterError, match="n_nodes"):
        mem.chain(1, (0, 0), (0, 1))
    # a negative first index was stored as sample_count = -5; a NaN node picked the inward side silently
    with pytest.raises(ParameterError, match=r"first_index must be an integer >= 0; got -5"):
        mem.make_membrane([mem.chain(3, (0, 0), (0, 1))], -5, 1.0)
    with pytest.raises(ParameterError, match=r"chains\[0\] must hold finite node positions"):
        mem.make_membrane([[[0.0, 0.0], [np.nan, 0.5], [0.0, 1.0]]], 0, 1.0)
    with pytest.raises(ParameterError, match="ends"):
        _confined_sample(2e5, nx=2, ny=3, ends="glued")
    state, _ = _confined_sample(2e5, nx=2, ny=3)
    with pytest.raises(ParameterError, match=r"membrane pressure must be in \[0, inf\); got -1"):
        mem.with_pressure(state, -1.0)
    assert float(mem.with_pressure(state, 3e5).membrane.pressure) == 3e5
    with pytest.raises(ParameterError, match="with_pressure needs a state with a membrane"):
        mem.with_pressure(dataclasses.replace(state, membrane=None), 1e5)


R = 0.5e-3  # disc radius of the test sample [m]


def _confined_sample(pressure, nx=6, ny=12, ends="sliding"):
    """A bonded hexagonal block of discs between fixed platens, wrapped in the membrane at ``pressure``."""
    pos = hexagonal_lattice((nx, ny), 2 * R * (1 - 1e-6))
    lo = pos.min(0) - R
    hi = pos.max(0) + R
    e_c = 1e8  # soft (fast equilibrium, overlaps resolved in float32 too)
    contact = dem.LinearContact.create(normal_stiffness=2 * e_c, shear_stiffness=0.8 * e_c, friction=0.5, local_damping=0.7,
                                       gravity=(0.0, 0.0))
    bond = dem.ParallelBond.create(normal_stiffness=e_c / (2 * R), shear_stiffness=e_c / (5 * R))
    params = dem.DEMParams(contact, bond=bond)
    density = 2650.0
    dt = 0.1 * math.sqrt(density * math.pi * R**2 / (2 * e_c))
    state = dem.init(pos, R, contact, dt=dt, density=density, walls=dem.box_walls(lo, hi), local_damping=True,
                     wall_friction=False, rotation=True)
    state = dem.bond_contacts(state, params, gap=1e-6 * R)
    return mem.add_membrane(state, params, pressure, ends=ends), params


def test_bonding_a_state_that_has_a_membrane_is_refused():
    """bond_contacts replaced the bonds wholesale: the membrane's chain bonds were dropped and its bond mask kept
    the old length (a raw broadcasting error at the next step, or the mask on the wrong bonds)."""
    state, params = _confined_sample(2e5, nx=2, ny=3)
    with pytest.raises(ParameterError, match=r"bond_contacts on a state with a membrane would replace"):
        dem.bond_contacts(state, params, gap=1e-6 * R)


@pytest.fixture(scope="module")
def confined():
    """The confined block at p = 2e5 Pa, run to rest (2500 steps; one compilation shared by the tests below)."""
    p = 2.0e5
    state, params = _confined_sample(p, nx=4, ny=10)
    rest = run(dem.step, state, params, 2500, save_every=1250, keep_frames=False).state
    return p, state, rest, params


def test_membrane_confined_sample_at_rest_carries_the_pressure(confined):
    """Sliding ends (free in x, loaded): at rest the membrane's lateral force on the sample per platen gap H is
    p (H - 2 r_m) / H exactly (x balance of every chain node, ends included: the loads sum to p times the span of
    the node line, which stops r_m short of each platen); 1 % for the residual settling.  (Kinematic ends read
    0.84 p here: the half spacing next to each end goes to the constraint.)  The Love-Weber stress then reads p
    within 2 r_m / H + R / W + 1 %: the hexagonal block's rows alternate by R at its sides, and the membrane
    (discs of R/2 spaced 1.1 R) bridges the indented rows, so the contact arms exceed the mean inner width V/H
    by up to R (measured 1.008 p).  The volume: straight chains just placed enclose W x H exactly (inner sides on
    the old wall planes, platen strips included: 2 r_m / H too small, 6 %, without the strips)."""
    p, start, state, params = confined
    assert start.membrane.node.shape[0] > 20 and start.bonds.count > start.membrane.node.shape[0]
    at_start = np.asarray(start.position)
    chains = np.asarray(start.membrane.node)
    r_start = float(np.asarray(start.radius)[chains[0]])
    left_chain, right_chain = chains[: chains.size // 2], chains[chains.size // 2:]
    inner_width = at_start[right_chain, 0].mean() - at_start[left_chain, 0].mean() - 2 * r_start
    gap = float(np.ptp(np.asarray(start.walls.point)[:, 1]))
    area = float(mem.inner_area(start.position, start.membrane, r_start, start.walls))
    assert area == pytest.approx(inner_width * gap, rel=1e-6)
    with pytest.raises(ParameterError, match=r"needs walls=state.walls"):
        mem.inner_area(start.position, start.membrane, r_start)
    pos = np.asarray(state.position)
    nodes = np.asarray(state.membrane.node)
    height = float(np.ptp(np.asarray(state.walls.point)[:, 1]))
    r_m = float(np.asarray(state.radius)[nodes[0]])
    traction = mem.lateral_traction(state, params)
    assert traction == pytest.approx(p * (1 - 2.002 * r_m / height), rel=0.01), (traction / p, 1 - 2 * r_m / height)
    sigma = mem.sample_stress(state, params)
    n_s = state.membrane.sample_count
    width = float(np.ptp(pos[:n_s, 0])) + 2 * R
    assert abs(sigma[0, 0] - p) <= (2 * r_m / height + R / width + 0.01) * p, (sigma / p)
    # the ends slid laterally (free in x) and stayed at their platen height (fixed in y, platens at rest)
    ends = np.asarray(state.membrane.ends)
    np.testing.assert_array_equal(pos[ends, 1], np.asarray(start.position)[ends, 1])
    assert np.max(np.abs(pos[ends, 0] - np.asarray(start.position)[ends, 0])) > 0.05 * R
    assert abs(sigma[0, 1]) < 0.1 * p  # no shear from a symmetric confinement (small, lattice-scale asymmetry)
    # at rest: no disc moves more than 1e-4 of its radius per step (settling creep of the membrane discs)
    assert float(np.max(np.linalg.norm(np.asarray(state.velocity), axis=1)) * float(state.dt)) < 1e-4 * R
    # the membrane bonds are intact; the membrane stays outside the sample (chains left/right of every sample disc)
    assert bool(np.all(np.asarray(state.bonds.intact)[np.asarray(state.membrane.bond_mask)]))
    n_s = state.membrane.sample_count
    left, right = nodes[: nodes.size // 2], nodes[nodes.size // 2:]
    assert pos[left, 0].max() < pos[:n_s, 0].min() and pos[right, 0].min() > pos[:n_s, 0].max()
    frame = state.frame()
    assert float(frame["observables/membrane_pressure"]) == pytest.approx(p)
    assert float(frame["observables/membrane_area"]) > 0


def test_set_platen_velocity_moves_sliding_ends_along_the_platen_normal_only(confined):
    _, start, state, _ = confined
    ends = np.asarray(state.membrane.ends)
    moved = mem.set_platen_velocity(state, np.array([[0.0, 0.2], [0.0, -0.2]]))
    v = np.asarray(moved.velocity)
    np.testing.assert_allclose(v[ends, 1], 0.2 * np.where(np.asarray(state.membrane.end_wall) == 0, 1, -1))
    np.testing.assert_array_equal(v[ends, 0], np.asarray(state.velocity)[ends, 0])  # lateral motion kept
    np.testing.assert_array_equal(np.asarray(moved.fixed_axes)[ends], [[False, True]] * len(ends))


def test_membrane_bonds_do_not_break_and_are_soft(confined):
    _, state, _, params = confined
    weak = dataclasses.replace(params, bond=dataclasses.replace(params.bond, tensile_strength=jnp.asarray(0.0),
                                                                  shear_strength=jnp.asarray(0.0)))
    # stretch the right chain: sample bonds (strength 0) may break, membrane bonds must not
    m = state.membrane
    right = np.asarray(m.node)[np.asarray(m.node).size // 2:]
    pos = state.position.at[right[1:-1], 1].add(1e-3 * R * np.arange(1, right.size - 1))
    pulled = dataclasses.replace(state, position=pos)
    from particlejax.dem.bonds import bond_forces, bond_loads

    _, _, new = bond_forces(pulled, weak.bond)
    mask = np.asarray(m.bond_mask)
    assert bool(np.all(np.asarray(new.intact)[mask]))
    assert not bool(np.any(np.asarray(new.intact)[~mask]))  # every sample bond is loaded in float32 noise: breaks at 0
    # stiffness: the membrane bond tension is stiffness_scale x the plain bond's
    loads = bond_loads(pulled, params.bond)
    plain = bond_loads(dataclasses.replace(pulled, membrane=None), params.bond)
    stretched = mask & (np.abs(np.asarray(plain["normal_force"])) > 0)
    assert stretched.any()
    np.testing.assert_allclose(np.asarray(loads["normal_force"])[stretched],
                               float(m.stiffness_scale) * np.asarray(plain["normal_force"])[stretched], rtol=1e-5)
    # the shear and bending stiffnesses too: the right chain's nodes slide across the chain (x) and spin, in
    # alternate senses; from zero stored loads the shear and bending moment are this pass's increments alone
    b = pulled.bonds
    quiet = dataclasses.replace(pulled, bonds=dataclasses.replace(b, shear_force=jnp.zeros_like(b.shear_force),
                                                                  bend_moment=jnp.zeros_like(b.bend_moment)))
    sense = (-1.0) ** np.arange(right.size)
    velocity = jnp.zeros_like(state.position).at[right, 0].set(1e-2 * sense)
    spin = jnp.zeros(state.n_particles).at[right].set(1e-1 * sense)
    loads = bond_loads(quiet, params.bond, velocity=velocity, spin=spin)
    plain = bond_loads(dataclasses.replace(quiet, membrane=None), params.bond, velocity=velocity, spin=spin)
    for name in ("shear_force", "bend_moment"):
        moved = mask & np.any(np.abs(np.asarray(plain[name])) > 0, axis=0)
        assert moved.any(), name
        # the same products in another order: float32 rounding, ~1e-7
        scaled = float(m.stiffness_scale) * np.asarray(plain[name])[:, moved]
        np.testing.assert_allclose(np.asarray(loads[name])[:, moved], scaled, rtol=1e-5, err_msg=name)


def test_grad_of_membrane_deflection_wrt_pressure_matches_fd():
    """A lone membrane chain (bonded, ends fixed, no contacts) bulging under p: d(mid-node deflection after
    150 steps)/dp by jax.grad through dem.step vs central FD, float64.  No contact opens or closes (the discs
    are spaced 10 % beyond touching), so the trajectory is smooth in p."""
    with precision("float64"):
        k, r_m = 9, 0.25e-3
        pts = mem.chain(k, (0.0, 0.0), (0.0, 2 * r_m * 1.1 * (k - 1)))
        e_c = 1e8
        # frictionless contacts (none ever touch here): no shear history to trace, a smaller graph to compile
        contact = dem.LinearContact.create(normal_stiffness=2 * e_c, shear_stiffness=0.8 * e_c, friction=0.0,
                                           gravity=(0.0, 0.0))
        params = dem.DEMParams(contact, bond=dem.ParallelBond.create(normal_stiffness=e_c / (2 * r_m),
                                                                     shear_stiffness=e_c / (5 * r_m)))
        dt = 0.1 * math.sqrt(2650.0 * math.pi * r_m**2 / (2 * e_c))
        fixed = np.zeros(k, bool)
        fixed[[0, -1]] = True
        state = dem.init(pts, r_m, contact, dt=dt, density=2650.0, rotation=True, fixed=fixed)
        state = dem.bond_contacts(state, params, pairs=np.stack([np.arange(k - 1), np.arange(1, k)], 1))
        m = mem.make_membrane([pts], 0, 0.0, centre=(1.0, 0.0), bond_mask=jnp.ones(k - 1, bool), stiffness_scale=1.0)
        state = dataclasses.replace(state, membrane=m)

        def deflection(p):
            s = dataclasses.replace(state, membrane=dataclasses.replace(m, pressure=p))
            s = jax.lax.fori_loop(0, 150, lambda _, x: dem.step(x, params), s)
            return s.position[k // 2, 0]

        vg = jax.jit(jax.value_and_grad(deflection))
        p0, h = 1.0e5, 1.0
        (f_plus, _), (f_minus, _), (_, grad) = vg(p0 + h), vg(p0 - h), vg(p0)
        fd = (f_plus - f_minus) / (2 * h)
        assert float(fd) > 0  # pushed towards the sample side (+x)
        np.testing.assert_allclose(float(grad), float(fd), rtol=1e-5)
        # stiffness_scale = 0 (allowed) stores no moment: the elastic energy is 0, not 0 / (k_n I = 0) = NaN
        soft = dataclasses.replace(state, membrane=dataclasses.replace(m, stiffness_scale=jnp.zeros_like(m.stiffness_scale)))
        assert float(dem.energy(soft, params)["elastic"]) == 0.0


def test_a_membrane_radius_too_large_for_three_spaced_nodes_is_refused():
    """add_membrane clamped a chain to 3 nodes: at radius 0.2 in a platen gap of 1 they were spaced 0.30 < 2 r_m and
    started 50 % of r_m into each other, at the contact stiffness.  Now refused with the largest radius that fits."""
    with precision("float64"):
        contact = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, gravity=(0.0, 0.0))
        params = dem.DEMParams(contact, bond=dem.ParallelBond.create(1e6, 4e5))
        state = dem.init(np.array([[0.5, 0.5], [1.5, 0.5]]), 0.5, params, dt=1e-5, rotation=True,
                         walls=dem.box_walls([0.0, 0.0], [2.0, 1.0]), box=[4, 3], origin=[-1, -1])
        largest = 1.0 / (2.002 + 4 * 1.1)  # platen gap H = 1 and the default spacing gap 0.1
        with pytest.raises(ParameterError, match=r"membrane radius must be in \(0, 0\.1562\] .* got 0\.2"):
            mem.add_membrane(state, params, 1.0, radius=0.2, allow_unstable_dt=True)
        held = mem.add_membrane(state, params, 1.0, radius=0.999 * largest, allow_unstable_dt=True)
        pos = np.asarray(held.position)[np.asarray(held.membrane.node)]
        spacing = np.linalg.norm(np.diff(pos[:3], axis=0), axis=1)
        assert np.all(spacing >= 2 * 0.999 * largest * 1.1 * (1 - 1e-9))


def test_make_membrane_refuses_node_counts_for_chains():
    """Its docstring offered 'a list of node counts': a count crashed with a numpy error (no geometry to pick the
    inward side from).  It takes node positions only, and says so."""
    with pytest.raises(ParameterError, match=r"chains\[0\] must be a \(K, 2\) array of node positions; got shape \(\)"):
        mem.make_membrane([3, 4], 0, 1.0)


def test_add_membrane_keeps_the_rolling_and_platen_contact_histories():
    """Only the pair shear springs were carried over: the rolling springs and the platens' shear and rolling
    histories restarted at zero (a resting sample lost its rolling moments and platen friction)."""
    with precision("float64"):
        contact = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=5e3, friction=0.5, gravity=(0.0, -9.81))
        params = dem.DEMParams(contact, bond=dem.ParallelBond.create(1e6, 4e5), rolling=dem.RollingResistance.create(0.1))
        x = np.array([[0.5, 0.49], [1.49, 0.49], [1.0, 1.35]])  # two discs on the floor, touching, one on top
        state = dem.init(x, 0.5, params, dt=1e-4, rotation=True, walls=dem.box_walls([0.0, 0.0], [2.0, 2.0]),
                         velocity=[[0.1, 0.0], [-0.1, 0.0], [0.0, 0.0]])
        step = jax.jit(dem.step)  # one compiled step: eager calls cost ~0.8 s each on a 2-core CPU
        for _ in range(50):
            state = step(state, params)
        n = state.n_particles
        platens = [2, 3]  # box_walls order: x-lower, x-upper, y-lower, y-upper
        assert np.abs(np.asarray(state.wall_shear)[:, :, platens]).max() > 0
        assert np.abs(np.asarray(state.rolling)).max() > 0 and np.abs(np.asarray(state.wall_rolling)).max() > 0
        out = mem.add_membrane(state, params, 1.0, allow_unstable_dt=True)
        np.testing.assert_array_equal(np.asarray(out.wall_shear)[:, :n], np.asarray(state.wall_shear)[:, :, platens])
        np.testing.assert_array_equal(np.asarray(out.wall_rolling)[:, :n], np.asarray(state.wall_rolling)[:, :, platens])
        # pair rolling springs, matched by partner id (the neighbour slots differ in the rebuilt list)
        for i in range(n):
            for slot_old, j in enumerate(np.asarray(state.neighbors.idx)[i]):
                if j < n:
                    slot_new = int(np.nonzero(np.asarray(out.neighbors.idx)[i] == j)[0][0])
                    np.testing.assert_array_equal(np.asarray(out.rolling)[:, i, slot_new], np.asarray(state.rolling)[:, i, slot_old])
        assert np.all(np.asarray(out.rolling)[:, n:] == 0) and np.all(np.asarray(out.wall_shear)[:, n:] == 0)
