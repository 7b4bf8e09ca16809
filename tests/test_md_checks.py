"""MD input checks: a one-link Nose-Hoover chain, tail corrections of terms that have none, the low-level box,
float species, coinciding softened-gravity particles and mistyped arguments.  Few atoms, no long runs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import md
from particlejax.core import ParameterError, precision
from particlejax.md import system

R3 = np.array([[0.0, 0.0, 0.0], [1.2, 0.0, 0.0], [0.0, 1.3, 0.0]])
IDX3 = md.brute_force_idx(3)
SP3 = jnp.zeros(3, jnp.int32)


# ---------------------------------------------------------------- Nose-Hoover chain length
def test_a_one_link_nose_hoover_chain_is_refused():
    """jax-md's substep reads p_xi[M - 1] and p_xi[1] (M = length - 1): with one link both are the thermostat itself."""
    lj = md.LennardJones.create()
    match = r"chain_length must be an integer >= 2; got 1: jax-md's Nose-Hoover chain needs at least 2 links.*tchain is 3"
    with pytest.raises(ParameterError, match=match):
        md.MDParams.create(lj, integrator="nose_hoover", chain_length=1)
    # params edited past MDParams.create are refused where the chain is built
    one = dataclasses.replace(md.MDParams.create(lj, integrator="nose_hoover", chain_length=2), chain_length=1)
    with pytest.raises(ParameterError, match=match):
        md.init(R3, 10.0, one, kT=1.0, skin=None)


def test_thermostat_settings_of_another_integrator_are_refused():
    """gamma is Langevin's, tau and chain_length the Nose-Hoover chain's: gamma = 50 with nose_hoover (or NVE) ran as
    the default, identically to gamma = 1."""
    lj = md.LennardJones.create()
    for integrator, kwargs, reader in (("nve", dict(gamma=5.0), "langevin"), ("nose_hoover", dict(gamma=50.0), "langevin"),
                                       ("langevin", dict(tau=5.0), "nose_hoover"),
                                       ("langevin", dict(chain_length=8), "nose_hoover"), ("nve", dict(tau=0.1), "nose_hoover")):
        name = next(iter(kwargs))
        with pytest.raises(ParameterError, match=rf"{name} is read by integrator='{reader}' only, not '{integrator}'"):
            md.MDParams.create(lj, integrator=integrator, **kwargs)
    assert float(md.MDParams.create(lj, integrator="langevin", gamma=2.0).gamma) == 2.0
    nh = md.MDParams.create(lj, integrator="nose_hoover", tau=0.2, chain_length=4)
    assert float(nh.tau) == pytest.approx(0.2) and nh.chain_length == 4 and float(nh.gamma) == 1.0


def test_cutoff_and_coulomb_settings_their_mode_never_reads_are_refused():
    """r_onset with a cut-off mode other than "switch" and dielectric_rf with a Coulomb method other than the reaction
    field were accepted and ignored (dielectric_rf = 1e6 with shifted_force gave the same energy as 1)."""
    with pytest.raises(ParameterError, match=r"r_onset is read by cut-off mode 'switch' only, not 'truncate'"):
        md.Cutoff(2.5, "truncate", r_onset=1.0)
    assert md.Cutoff(2.5, "switch").r_onset == 2.0 and md.Cutoff(2.5, "switch", r_onset=1.5).r_onset == 1.5
    with pytest.raises(ParameterError, match=r"dielectric_rf is read by method='reaction_field' only, not 'shifted_force'"):
        md.Coulomb.create([1.0, -1.0], dielectric_rf=1e6)
    assert float(md.Coulomb.create([1.0, -1.0], method="reaction_field").dielectric_rf) == 78.5


def test_every_accepted_chain_leaves_velocities_alone_at_the_target_temperature():
    """One half step at exactly 2 KE = DOF kT with the chain at rest: the first thermostat's force is 0, so its momentum
    stays 0 and the velocities are not rescaled.  The one-link chain (accepted before) pushed itself by -kT dt/4 and
    rescaled them by 1 + 2.8e-6."""
    with precision("float64"):
        for length in (1, 2, 3):
            try:
                params = md.MDParams.create(md.LennardJones.create(), dt=0.005, integrator="nose_hoover", kT=1.5,
                                            tau=0.2, chain_length=length)
            except ParameterError:
                assert length == 1
                continue
            thermostat = system._thermostat(params)
            dof = 3 * 10 - 3
            chain = thermostat.initialize(dof, jnp.asarray(0.5 * dof * 1.5), params.kT)
            P, chain = thermostat.half_step(jnp.ones((10, 3)), chain, params.kT)
            assert float(chain.momentum[0]) == 0.0, length
            np.testing.assert_allclose(np.asarray(P), 1.0, rtol=1e-14, err_msg=f"chain_length={length}")


# ---------------------------------------------------------------- tail corrections
def test_tail_correction_is_refused_where_it_would_be_missing():
    """The tail energy and pressure of a term without tail integrals were silently 0 (Morse: U_tail/N = -10.2
    missing at rho* = 0.8442, rc = 2.5).  Morse's finite tail is not implemented: refused, alone or beside LJ.  A 1/r
    term alone has nothing to correct: refused; beside LJ it is left uncorrected (LAMMPS's ``pair_modify tail yes``
    with lj/cut/coul/cut) and the LJ tail is the one of LJ alone."""
    cut = md.Cutoff(2.5, "truncate", tail_correction=True)
    lj = md.LennardJones.create()
    morse = md.Morse.create(1.0, 1.5, 1.2)
    for terms in ((morse,), (lj, morse)):
        with pytest.raises(ParameterError, match=r"the Morse term has no tail correction \(not implemented.*LennardJones and Mie"):
            md.MDParams.create(terms, cutoff=cut)
        with pytest.raises(ParameterError, match=r"the Morse term has no tail correction"):
            md.tail_corrections(terms, cut, jnp.array([3.0]), 1000.0)
    alone = {"Coulomb": md.Coulomb.create(np.array([1.0, -1.0, 1.0]), method="cut"),
             "SoftenedGravity": md.SoftenedGravity.create(np.ones(3))}
    e_lj, p_lj = md.tail_corrections((lj,), cut, jnp.array([3.0]), 1000.0)
    assert float(e_lj) < 0.0 and float(p_lj) < 0.0
    for name, term in alone.items():
        with pytest.raises(ParameterError, match=rf"no term \({name}\) has a tail correction: .*diverges"):
            md.MDParams.create(term, cutoff=cut)
        md.MDParams.create(term, cutoff=md.Cutoff(2.5, "truncate"))  # without tail corrections: fine
        md.MDParams.create((lj, term), cutoff=cut)
        e, p = md.tail_corrections((lj, term), cut, jnp.array([3.0]), 1000.0)
        assert float(e) == float(e_lj) and float(p) == float(p_lj)


# ---------------------------------------------------------------- low-level box
def test_low_level_energy_and_forces_refuse_a_non_finite_or_non_positive_box():
    """box = inf gave E = NaN (mode 'none') or E = 0 with NaN forces (truncate); box = 0 NaN; -20 the free-space sum."""
    R = jnp.asarray(R3)
    for mode in ("none", "truncate"):
        params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5, mode))
        for box, match in ((np.inf, r"box must be finite and in \(0, inf\)"), (0.0, r"box must be in \(0, inf\); got \[0, 0, 0\]"),
                           (-20.0, r"box must be in \(0, inf\); got \[-20, -20, -20\]")):
            with pytest.raises(ParameterError, match=match):
                md.energy(R, IDX3, box, SP3, params)
            with pytest.raises(ParameterError, match=match):
                md.forces_energy_virial(R, IDX3, box, SP3, params)
    # a large box and a traced one still pass
    params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5, "none"))
    r = np.array([1.2, 1.3, np.hypot(1.2, 1.3)])
    free = np.sum(4.0 * (r**-12 - r**-6))
    assert float(md.energy(R, IDX3, 1e30, SP3, params)) == pytest.approx(free, rel=1e-5)
    assert float(jax.jit(lambda b: md.energy(R, IDX3, b, SP3, params, 1))(100.0)) == pytest.approx(free, rel=1e-5)


# ---------------------------------------------------------------- species
def test_non_integer_species_are_refused_not_truncated():
    """A species column read back as floats (0.999999) was cast to int32: every atom became species 0."""
    sig, eps = md.lorentz_berthelot([1.0, 1.1], [1.0, 2.0])
    params = md.MDParams.create(md.LennardJones.create(eps, sig), cutoff=md.Cutoff(2.5))
    bad = np.array([0.0, 0.999999, 0.0])
    with pytest.raises(ParameterError, match=r"species must be integers in \[0, n_species - 1\]; got 0.999999 at particle 1"):
        md.init(R3, 10.0, params, kT=1.0, skin=None, species=bad)
    with pytest.raises(ParameterError, match=r"species must be integers in \[0, 1\]; got 1.7 at particle 2"):
        md.init(R3, 10.0, params, kT=1.0, skin=None, species=np.array([0.0, 1.0, 1.7]), n_species=2)
    with pytest.raises(ParameterError, match=r"species must be integers in \[0, n_species - 1\]; got nan at particle 0"):
        md.energy(jnp.asarray(R3), IDX3, 10.0, np.array([np.nan, 1.0, 0.0]), params)
    with pytest.raises(ParameterError, match=r"species must be integers in \[0, n_species - 1\]; got 0.999999 at particle 1"):
        md.forces_energy_virial(jnp.asarray(R3), IDX3, 10.0, bad, params)
    # n_species itself is out of range (the gather would clamp it to the last species)
    with pytest.raises(ParameterError, match=r"species must be in \[0, 1\]"):
        md.init(R3, 10.0, params, kT=1.0, skin=None, species=np.array([0, 1, 2]), n_species=2)
    with pytest.raises(ParameterError, match=r"species must be in \[0, 1\] \(n_species = 2\); got values in \[0, 2\]"):
        md.energy(jnp.asarray(R3), IDX3, 10.0, np.array([0, 1, 2]), params, 2)
    # integer-valued floats are the species they name
    ints = np.array([0, 1, 0])
    state = md.init(R3, 10.0, params, kT=1.0, skin=None, species=ints.astype(float))
    np.testing.assert_array_equal(np.asarray(state.species), ints)
    assert state.n_species == 2
    e_int = float(md.energy(jnp.asarray(R3), IDX3, 10.0, ints, params))
    assert float(md.energy(jnp.asarray(R3), IDX3, 10.0, ints.astype(float), params)) == e_int  # was a raw TypeError


# ---------------------------------------------------------------- coinciding particles
def test_softened_gravity_takes_coinciding_particles():
    """Plummer softening is finite at r = 0 (U = -G m m / s, F = 0): init refused it as 'pair forces are infinite'."""
    with precision("float64"):
        R = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [2.0, 1.0, 1.0]])
        gravity = md.SoftenedGravity.create(np.ones(3), 1.0, 0.1)
        params = md.MDParams.create(gravity, cutoff=md.Cutoff(mode="none"))
        state = md.init(R, 100.0, params, kT=1.0)
        assert float(state.potential_energy) == pytest.approx(-1.0 / 0.1 - 2.0 / np.sqrt(1.0 + 0.01), rel=1e-12)
        assert np.all(np.isfinite(np.asarray(state.force)))
        with pytest.raises(ParameterError, match=r"particles 0 and 1 coincide .*pair forces are infinite"):
            md.init(R, 100.0, md.MDParams.create((gravity, md.Coulomb.create(np.ones(3), method="cut")),
                                                 cutoff=md.Cutoff(mode="none")), kT=1.0)


# ---------------------------------------------------------------- argument types
@pytest.mark.parametrize("make, match", [
    (lambda: md.MDParams.create(md.LennardJones.create(), md.Cutoff(3.0)),
     r"dt must be a number in \(0, inf\); got the cut-off Cutoff\(r_cut=3.0.*pass it by keyword.*cutoff=md.Cutoff"),
    (lambda: md.MDParams.create(md.LennardJones.create(), "0.005"), r"dt must be a number in \(0, inf\); got '0.005' of type str"),
    (lambda: md.MDParams.create(md.LennardJones.create(), kT=True), r"kT must be a number in \(0, inf\); got True of type bool"),
    (lambda: md.Cutoff("2.5"), r"r_cut must be a number in \(0, inf\); got '2.5' of type str"),
    (lambda: md.Cutoff(True), r"r_cut must be a number in \(0, inf\); got True of type bool"),  # was r_cut = 1
    (lambda: md.Cutoff(2.5, "switch", r_onset="2.0"), r"r_onset must be a number in \(0, inf\); got '2.0' of type str"),
])
def test_mistyped_arguments_are_parameter_errors(make, match):
    """They raised raw TypeErrors (float() of a Cutoff, str > int), or were taken (True as r_cut = 1)."""
    with pytest.raises(ParameterError, match=match):
        make()


def test_shifted_cut_off_energy_is_the_truncated_one_minus_u_rc_per_pair_within_it():
    # forces are the same in both modes, so nothing else sees the shift (a mutation dropping it passed all MD tests):
    # E_shift = E_truncate - n_pairs(r < rc) U_LJ(rc), U_LJ(rc) = 4 (rc^-12 - rc^-6), counted by hand in numpy
    with precision("float64"):
        pos, box = md.fcc_lattice(3, 0.8442)
        rng = np.random.default_rng(0)
        R = np.mod(pos + rng.normal(0, 0.08, pos.shape), box)
        rc = 2.5
        idx = system.brute_force_idx(R.shape[0])
        species = jnp.zeros(R.shape[0], jnp.int32)
        e = {mode: float(md.energy(jnp.asarray(R), idx, jnp.asarray(box), species,
                                   md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(rc, mode))))
             for mode in ("truncate", "shift")}
        d = R[:, None, :] - R[None, :, :]
        d -= np.asarray(box) * np.round(d / np.asarray(box))
        r = np.sqrt(np.sum(d * d, -1))[np.triu_indices(R.shape[0], 1)]
        n_within = int(np.sum(r < rc))
        u_rc = 4.0 * (rc**-12 - rc**-6)
        assert n_within > 1000
        np.testing.assert_allclose(e["shift"], e["truncate"] - n_within * u_rc, rtol=1e-10)


def test_low_level_energy_refuses_nan_or_two_dimensional_positions():
    """md.energy dropped a particle with a NaN position (its pairs counted as beyond the cut-off: a finite energy)
    and read (N, 2) positions with z := y (JAX clamps the out-of-range gather)."""
    from particlejax import md
    from particlejax.core import precision

    with precision("float64"):
        params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5))
        idx, species = md.brute_force_idx(3), jnp.zeros(3, jnp.int32)
        positions = jnp.array([[0.0, 0, 0], [1.2, 0, 0], [0, 1.3, 0]])
        with pytest.raises(ParameterError, match=r"positions must be finite"):
            md.energy(positions.at[0, 0].set(jnp.nan), idx, 10.0, species, params)
        with pytest.raises(ParameterError, match=r"positions must have shape \(N, 3\); got \(3, 2\)"):
            md.energy(positions[:, :2], idx, 10.0, species, params)
        assert np.isfinite(float(md.energy(positions, idx, 10.0, species, params)))


def test_md_settings_that_were_misread_are_refused():
    """tail_correction="no" applied the tail (truthy), MDParams.create(()) ran an ideal gas and create(3.0) failed
    later with a raw AttributeError, init's n_species=2.9 became 2 and seed=1.5 raised a raw TypeError."""
    from particlejax import md

    with pytest.raises(ParameterError, match=r"tail_correction must be True or False; got 'no'"):
        md.Cutoff(2.5, tail_correction="no")
    for terms in ((), 3.0):
        with pytest.raises(ParameterError, match=r"terms must be one or more pair potentials"):
            md.MDParams.create(terms)
    params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5))
    positions, box = md.fcc_lattice(3, 0.8442)
    with pytest.raises(ParameterError, match=r"n_species must be an integer >= 1; got 2.9"):
        md.init(positions, box, params, kT=1.0, n_species=2.9)
    with pytest.raises(ParameterError, match=r"seed must be an integer >= 0; got 1.5"):
        md.init(positions, box, params, kT=1.0, seed=1.5)


def test_neighbour_builder_settings_and_rdf_shapes_are_checked():
    """builder='nonsense' was stored when skin=None, min_capacity was ignored with builder='jax_md', and
    radial_distribution of (N, 2) positions raised a raw numpy error."""
    from particlejax import md

    params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5))
    positions, box = md.fcc_lattice(3, 0.8442)
    with pytest.raises(ParameterError, match=r"builder must be 'particlejax' or 'jax_md'; got 'nonsense'"):
        md.init(positions, box, params, kT=1.0, skin=None, builder="nonsense")
    with pytest.raises(ParameterError, match=r"min_capacity and min_cell_capacity apply to builder='particlejax' only"):
        md.init(positions, box, params, kT=1.0, builder="jax_md", min_capacity=200)
    with pytest.raises(ParameterError, match=r"positions must have shape \(F, N, 3\) or \(N, 3\); got \(108, 2\)"):
        md.radial_distribution(np.asarray(positions)[:, :2], box, 2.0)
    # all pairs (skin=None) has no table to size, and a thermostat no energy check: both were stored and never read
    for kwargs in (dict(capacity_multiplier=7.0), dict(min_capacity=500), dict(min_cell_capacity=9)):
        with pytest.raises(ParameterError, match=r"size a neighbour list, but this state uses all pairs \(skin=None\)"):
            md.init(positions, box, params, kT=1.0, skin=None, **kwargs)
    langevin = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5), integrator="langevin")
    with pytest.raises(ParameterError, match=r"max_energy_drift is the NVE energy check; integrator='langevin'"):
        md.init(positions, box, langevin, kT=1.0, skin=None, max_energy_drift=1e-9)
