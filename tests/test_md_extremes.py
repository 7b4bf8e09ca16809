"""MD at the extremes (issue 8): overlapping atoms, very high temperature, too large a time step.

Each case either works to a stated accuracy or fails with an error that names the cause and a remedy.
All runs use the same 256-atom fcc box and chunk shape, so they share one compilation.
"""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import md
from particlejax.core import ParameterError, SimulationError, replace
from particlejax.core.runner import run
from particlejax.md import verification

POS, BOX = md.fcc_lattice(4, 0.8442)  # 256 atoms, box 6.72 >= 2 (rc + skin)


def _params(dt):
    return md.MDParams.create(md.LennardJones.create(), dt=dt, cutoff=md.Cutoff(2.5, "truncate"))


def _run(state, params, steps=200):
    return run(md.step, state, params, steps, save_every=20, frames_per_chunk=5, progress=False)


# ---------------------------------------------------------------- r -> 0
def test_overlapping_atoms_are_refused_at_init_naming_the_pair():
    pos = POS.copy()
    pos[5] = pos[17] + np.array([0.3, 0.0, 0.0])
    with pytest.raises(ParameterError, match=r"particles (5 and 17|17 and 5) are 0.3 apart = 0.3 sigma.*min_separation.*Remedy"):
        md.init(pos, BOX, _params(0.005), kT=1.0)
    pos[5] = pos[17]
    with pytest.raises(ParameterError, match=r"coincide.*Remedy"):
        md.init(pos, BOX, _params(0.005), kT=1.0)
    with pytest.raises(ParameterError, match="min_separation"):
        md.init(POS, BOX, _params(0.005), kT=1.0, min_separation=-1.0)
    # the check is in units of sigma: 0.3 apart with sigma = 2 is 0.15 sigma (a lattice scaled by sigma)
    wide = md.MDParams.create(md.LennardJones.create(sigma=2.0), dt=0.005, cutoff=md.Cutoff(5.0, "truncate"))
    pos = 2.0 * POS
    pos[5] = pos[17] + np.array([0.3, 0.0, 0.0])
    with pytest.raises(ParameterError, match=r"are 0.3 apart = 0.15 sigma \(sigma_ab = 2\)"):
        md.init(pos, 2.0 * BOX, wide, kT=1.0)


def test_overlap_below_the_check_is_a_caught_blowup_not_garbage():
    # 0.45 sigma with the check switched off: U ~ 5.6e4 eps; the first step breaks energy conservation.
    pos = POS.copy()
    pos[5] = pos[17] + np.array([0.45, 0.0, 0.0])
    state = md.init(pos, BOX, _params(0.005), kT=1.0, min_separation=None)
    with pytest.raises(SimulationError, match=r"energy_conservation .* at step \d+.*dt=0.005.*suggested dt.*overlapping particles"):
        _run(state, _params(0.005))


# ---------------------------------------------------------------- very high temperature
def test_very_high_temperature_works_with_the_suggested_dt():
    params = _params(0.005)
    dt = md.suggested_dt(params, kT=50.0)
    # collision frequency ~ kT^(7/12) on the r^-12 wall
    assert dt == pytest.approx(0.005 * 50.0 ** (-7.0 / 12.0), rel=1e-12)
    hot = _params(dt)
    res = _run(md.init(POS, BOX, hot, kT=50.0), hot, steps=400)
    # Stated accuracy: |E - E0| <= 1e-3 (KE0 + |PE0|) over 400 steps (measured 1.3e-4 over 1000).
    assert float(md.energy_drift(res.state)) < 1e-3
    assert np.all(res.frames["observables/temperature"] > 20.0)  # still hot: no silent collapse


def test_very_high_temperature_with_the_default_dt_stops_naming_dt_and_a_remedy():
    params = _params(0.005)
    with pytest.raises(SimulationError, match=r"energy_conservation .* at step \d+.*max_energy_drift.*dt=0.005 is probably too large: suggested dt <= 0.000\d"):
        _run(md.init(POS, BOX, params, kT=50.0), params)


# ---------------------------------------------------------------- dt too large
def test_too_large_dt_is_a_caught_energy_drift_with_a_suggested_dt():
    params = _params(0.05)  # 10x the LJ step
    with pytest.raises(SimulationError, match=r"energy_conservation check failed at step \d+ .*dt=0.05 is probably too large: suggested dt <= 0.005"):
        _run(md.init(POS, BOX, params, kT=1.0), params)


def test_energy_check_is_off_for_thermostats_and_can_be_reset_or_disabled():
    lang = md.MDParams.create(md.LennardJones.create(), dt=0.005, cutoff=md.Cutoff(2.5, "truncate"), integrator="langevin", kT=1.0)
    res = _run(md.init(POS, BOX, lang, kT=3.0), lang)  # energy flows to the bath: no false alarm
    assert np.isnan(float(res.state.reference_energy))
    params = _params(0.05)
    state = md.init(POS, BOX, params, kT=1.0, max_energy_drift=None)
    assert "energy_conservation" not in state.health()
    # Editing velocities on purpose: reset the reference, the check starts again from zero drift.
    nve = _params(0.005)
    state = md.init(POS, BOX, nve, kT=1.0)
    hotter = replace(state, velocity=2.0 * state.velocity)
    assert float(md.energy_drift(hotter)) > 0.1
    assert float(md.energy_drift(md.reset_energy_reference(hotter))) == pytest.approx(0.0, abs=1e-6)


# ---------------------------------------------------------------- input checks (108 atoms, brute-force pairs)
POS108, BOX108 = md.fcc_lattice(3, 0.8442)
N108 = len(POS108)


def test_the_default_energy_drift_limit_is_five_percent():
    # Velocities scaled by f move E by (f^2 - 1) KE0 / (KE0 + |PE0|): 0.038 for f = 1.1, 0.079 for f = 1.2
    # (108 atoms, kT = 1), so the default limit 0.05 lies between them with a margin of > 0.01 either side.
    params = md.MDParams.create(md.LennardJones.create(), dt=0.005, cutoff=md.Cutoff(2.5, "truncate"))
    state = md.init(POS108, BOX108, params, kT=1.0, skin=None)
    assert state.max_energy_drift == 0.05
    warmer, hotter = (replace(state, velocity=f * state.velocity) for f in (1.1, 1.2))
    assert 0.03 < float(md.energy_drift(warmer)) < 0.045 and 0.07 < float(md.energy_drift(hotter)) < 0.09
    assert float(warmer.health()["energy_conservation"]) == 0.0  # within the limit
    assert np.isnan(float(hotter.health()["energy_conservation"]))  # the flag the runner stops on


def test_saved_observables_include_the_tail_correction():
    params = md.MDParams.create(md.LennardJones.create(), dt=0.005, cutoff=md.Cutoff(2.5, "truncate", tail_correction=True))
    res = run(md.step, md.init(POS108, BOX108, params, kT=1.0, skin=None), params, 1, save_every=1, progress=False)
    assert res.frames["observables/potential_energy"][-1] == pytest.approx(float(md.potential_energy(res.state, params)), rel=1e-6)
    assert res.frames["observables/pressure"][-1] == pytest.approx(float(md.pressure(res.state, params)), rel=1e-6)
    assert float(md.potential_energy(res.state, params)) < float(res.state.potential_energy) - 10.0  # the tail is there


def test_run_refuses_params_the_state_was_not_initialised_for():
    cut = md.Cutoff(2.5, "truncate")
    state = md.init(POS108, BOX108, md.MDParams.create(md.LennardJones.create(), cutoff=cut), kT=1.0, skin=None)
    nh = md.MDParams.create(md.LennardJones.create(), cutoff=cut, integrator="nose_hoover")
    with pytest.raises(ParameterError, match=r"integrator='nose_hoover'.*without a Nose-Hoover chain.*md.init"):
        run(md.step, state, nh, 10, save_every=10, progress=False)
    tail = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5, "truncate", tail_correction=True))
    with pytest.raises(ParameterError, match=r"tail_correction.*md.init"):
        run(md.step, state, tail, 10, save_every=10, progress=False)
    coulomb = md.MDParams.create(md.Coulomb.create([1.0, -1.0]), cutoff=cut)
    with pytest.raises(ParameterError, match=r"Coulomb charge .*\(108,\)"):
        run(md.step, state, coulomb, 10, save_every=10, progress=False)


def test_per_particle_and_species_parameters_must_match_n_and_n_species():
    none = md.Cutoff(2.5, "none")
    with pytest.raises(ParameterError, match=r"Coulomb charge .*shape \(N,\) = \(108,\); got shape \(2,\)"):
        md.init(POS108, BOX108, md.MDParams.create(md.Coulomb.create([1.0, -1.0], method="cut"), cutoff=none), kT=1.0)
    with pytest.raises(ParameterError, match=r"SoftenedGravity mass .*\(108,\); got shape \(5,\)"):
        md.init(POS108, BOX108, md.MDParams.create(md.SoftenedGravity.create(np.ones(5)), cutoff=none), kT=1.0)
    sig, eps = md.lorentz_berthelot([1.0, 1.2], [1.0, 0.5])
    p2 = md.MDParams.create(md.LennardJones.create(eps, sig), cutoff=md.Cutoff(2.5, "truncate"))
    with pytest.raises(ParameterError, match=r"LennardJones epsilon .*S >= n_species = 3.*got shape \(2, 2\)"):
        md.init(POS108, BOX108, p2, kT=1.0, species=np.arange(N108) % 3, skin=None, min_separation=None)


def test_velocity_and_mass_shapes_are_checked_at_init():
    params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5, "truncate"))
    with pytest.raises(ParameterError, match=r"velocity must have shape \(N, 3\) = \(108, 3\); got \(108, 2\)"):
        md.init(POS108, BOX108, params, velocity=np.zeros((N108, 2)), skin=None)
    with pytest.raises(ParameterError, match=r"mass must be a scalar or have shape \(N,\) = \(108,\); got shape \(109,\)"):
        md.init(POS108, BOX108, params, kT=1.0, mass=np.ones(N108 + 1), skin=None)


def test_kT_together_with_velocity_is_refused():
    params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5, "truncate"))
    with pytest.raises(ParameterError, match="velocity or kT, not both"):  # kT would be ignored
        md.init(POS108, BOX108, params, kT=5.0, velocity=np.zeros((N108, 3)), skin=None)


def test_tail_correction_with_a_species_matrix_larger_than_n_species():
    # (2, 2) epsilon/sigma (S >= n_species is allowed) for a one-species system: species 1 has no particles,
    # so the tail is that of the [0, 0] entry alone, the same as with scalar epsilon/sigma.
    pos, box = md.fcc_lattice(2, 0.45)  # 32 atoms, box 4.14 >= 2 rc
    cut = md.Cutoff(2.0, "truncate", tail_correction=True)
    sig, eps = md.lorentz_berthelot([1.0, 1.2], [1.0, 0.5])
    matrix = md.MDParams.create(md.LennardJones.create(eps, sig), dt=0.005, cutoff=cut)
    scalar = md.MDParams.create(md.LennardJones.create(1.0, 1.0), dt=0.005, cutoff=cut)
    states = {}
    for name, params in (("matrix", matrix), ("scalar", scalar)):
        state = md.init(pos, box, params, kT=1.0, n_species=1, skin=None)
        states[name] = run(md.step, state, params, 4, save_every=4, progress=False).state
    m, s = states["matrix"], states["scalar"]
    assert float(s.tail_energy) < 0.0  # the tail is there
    assert float(m.tail_energy) == pytest.approx(float(s.tail_energy), rel=1e-6)
    assert float(m.tail_pressure) == pytest.approx(float(s.tail_pressure), rel=1e-6)
    assert float(md.potential_energy(m, matrix)) == pytest.approx(float(md.potential_energy(s, scalar)), rel=1e-6)
    assert float(md.pressure(m, matrix)) == pytest.approx(float(md.pressure(s, scalar)), rel=1e-6)


def test_run_refuses_a_cutoff_beyond_the_neighbour_list_and_invalid_dynamics():
    # A state whose list holds pairs within 1.5 + skin, run with a 2.5 cut-off, used to give a silently wrong energy
    # (Langevin, 108 atoms at rho = 0.8: -593 instead of -668); params changed by dataclasses.replace bypass MDParams.create.
    import dataclasses

    short = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(1.5, "truncate"), integrator="langevin")
    state = md.init(POS108, BOX108, short, kT=1.0, skin=0.3)
    for cutoff, message in ((md.Cutoff(2.5, "truncate"), r"cutoff.r_cut = 2.5 exceeds the r_cut = 1.5"),
                            (md.Cutoff(2.5, "none"), r"cut-off mode 'none'.*neighbour list")):
        with pytest.raises(ParameterError, match=message):
            run(md.step, state, dataclasses.replace(short, cutoff=cutoff), 10, save_every=10, progress=False)
    for name in ("dt", "kT", "gamma", "tau"):
        bad = dataclasses.replace(short, **{name: -getattr(short, name)})
        with pytest.raises(ParameterError, match=rf"{name} must be in \(0, inf\)"):
            run(md.step, state, bad, 10, save_every=10, progress=False)


@pytest.mark.parametrize("make, match", [
    # argon in angstrom with the default cut-off: every pair cut at 2.5 A < sigma, an ideal gas (U = 0, W = 0)
    (lambda: md.MDParams.create(md.LennardJones.create(0.0104, sigma=3.4)),
     r"cutoff.r_cut = 2.5 is below the potential minimum r_min = 3.81637 of the LennardJones term \(sigma up to "
     r"3.4\): r_cut is a distance, not a multiple of sigma; LAMMPS's usual 2.5 sigma is md.Cutoff\(8.5\)"),
    (lambda: md.MDParams.create(md.Mie.create(sigma=2.0, n=10.0, m=5.0), cutoff=md.Cutoff(2.0)), r"r_min = 2.2974 of the Mie term .* the WCA cut md.Cutoff\(2.29739671, 'shift'\)"),
    (lambda: md.MDParams.create(md.LennardJones.create(), cutoff=3.0), r"cutoff must be an md.Cutoff .*; got 3.0"),  # raw AttributeError in init
    (lambda: md.MDParams.create(md.LennardJones.create(), cutoff=0.0), r"cutoff must be an md.Cutoff .*; got 0.0"),  # was the default
    (lambda: md.MDParams.create(md.LennardJones.create(), dt=[0.005, 0.004, 0.003]), r"dt must be a scalar; got shape \(3,\)"),
    # shifted_force, reaction_field and cut all gave the bare 1/r sum
    (lambda: md.MDParams.create(md.Coulomb.create([1.0, -1.0], method="reaction_field"), cutoff=md.Cutoff(2.5, "none")),
     r"Coulomb method 'reaction_field' needs a cut-off, but the cut-off mode is 'none'"),
    (lambda: md.lorentz_berthelot([1.0, 1.2], [1.0, 0.8, 0.5]), r"sigma and epsilon must have one value per species each, "
                                                              r"of one length; got shapes \(2,\) and \(3,\)"),
    (lambda: md.MDParams.create(md.LennardJones.create(), integrator="nose_hoover", chain_length=True),
     r"chain_length must be an integer >= 1; got True"),  # was a chain of 1
])
def test_params_that_would_run_other_physics_are_refused(make, match):
    with pytest.raises(ParameterError, match=match):
        make()


@pytest.mark.parametrize("call, match", [
    (lambda: md.suggested_dt(md.MDParams.create(md.LennardJones.create()), mass=-1.0), r"mass must be in \(0, inf\)"),  # math domain error
    (lambda: md.suggested_dt(md.MDParams.create(md.LennardJones.create()), kT=float("nan")), r"kT must be finite"),  # a NaN step
    (lambda: md.mie_minimum(12.0, 12.0), r"the Mie exponents need n > m > 0"),  # ZeroDivisionError
    (lambda: md.mie_prefactor(6.0, 12.0), r"the Mie exponents need n > m > 0 \(n repulsive, m attractive\); got n=6.0, m=12.0"),  # NaN
    (lambda: md.fcc_lattice(2.7, 0.8), r"cells must be an integer >= 1; got 2.7"),  # 2 cells
    (lambda: md.fcc_lattice((4, 4, 0), 0.8), r"cells must be an integer >= 1; got 0"),  # an empty lattice
    (lambda: verification.nve_drift(20.0), r"t_sim / dt must be at least 1 step; got t_sim = 5, dt = 20"),  # IndexError
    (lambda: verification.nve_drift(0.0), r"dt must be in \(0, inf\)"),  # ZeroDivisionError
    (lambda: verification.nist_error(n_prod=0), r"n_prod must be an integer >= 1; got 0"),  # unpacking ValueError
])
def test_md_helpers_refuse_out_of_range_arguments(call, match):
    with pytest.raises(ParameterError, match=match):
        call()


def test_potentials_are_built_under_grad_and_vmap():
    """LennardJones, Mie and Morse .create raised TracerArrayConversionError under jax.grad / jax.vmap (their
    symmetry and n > m checks converted the tracer); a calibration builds its terms from traced values."""
    import jax

    def energy(eps, n):
        lj = md.LennardJones.create(epsilon=eps)
        mie = md.Mie.create(epsilon=eps, n=n, m=6.0)
        r2 = jnp.asarray(1.3)
        pair = md.Pairs(jnp.zeros(()), jnp.zeros(()), jnp.zeros((), int), jnp.zeros((), int), 1)
        return lj.pair_energy(r2, pair) + mie.pair_energy(r2, pair)

    assert np.isfinite(float(jax.grad(energy, argnums=(0, 1))(1.0, 12.0)[1]))
    assert jax.vmap(energy)(jnp.array([1.0, 2.0]), jnp.array([12.0, 10.0])).shape == (2,)
    morse = jax.vmap(lambda d: md.Morse.create(well_depth=d).well_depth)(jnp.array([1.0, 2.0]))
    assert morse.shape[0] == 2


def test_run_refuses_params_the_all_pairs_state_cannot_image_and_per_particle_values():
    """An all-pairs state (skin=None) run with a longer r_cut than its box allows gave U/N = -6.924 for -7.109
    (init refuses the same params); a kT of shape (N,) ran each particle at its own temperature; NaN
    velocities were taken at init."""
    import dataclasses

    wca = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2 ** (1 / 6), "shift"), integrator="langevin")
    state = md.init(POS108, BOX108, wca, kT=1.0, skin=None)  # the WCA cut at the minimum is allowed
    for changed, match in ((dict(cutoff=md.Cutoff(4.0)), r"cutoff.r_cut = 4 needs every box edge >= 2 r_cut = 8"),
                           (dict(kT=jnp.ones(N108)), r"kT must be a scalar; got shape \(108,\)")):
        with pytest.raises(ParameterError, match=match):
            run(md.step, state, dataclasses.replace(wca, **changed), 10, save_every=10, progress=False)
    velocity = np.zeros((N108, 3))
    velocity[5, 1] = np.nan
    with pytest.raises(ParameterError, match=r"velocity must be finite"):
        md.init(POS108, BOX108, wca, velocity=velocity, skin=None)


def test_non_finite_or_misshapen_inputs_are_refused_naming_the_parameter():
    params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5, "truncate"))
    with pytest.raises(ParameterError, match=r"skin must be finite"):  # NaN skin: an empty list, no forces at all
        md.init(POS108, BOX108, params, kT=1.0, skin=float("nan"))
    with pytest.raises(ParameterError, match=r"box must be a scalar or have shape \(3,\); got shape \(2,\)"):
        md.init(POS108, BOX108[:2], params, kT=1.0, skin=None)
    with pytest.raises(ParameterError, match=r"species must be integers >= 0; got -1"):
        md.init(POS108, BOX108, params, kT=1.0, skin=None, species=-np.ones(N108, int))
    for n in (np.nan, np.inf):
        with pytest.raises(ParameterError, match=r"n \(repulsive exponent\) must be finite"):
            md.Mie.create(n=n)
    for r_max in (0.0, -1.0, 0.5 * BOX108[0] + 1e-3):  # the minimum image counts pairs up to box/2 only
        with pytest.raises(ParameterError, match=r"r_max must be in \(0, box/2 = 2.519"):
            md.radial_distribution(POS108, BOX108, r_max)
    from particlejax.core.neighbors import neighbor_list
    from jax_md import space

    with pytest.raises(ParameterError, match=r"dr_threshold \(skin\) must be finite"):
        neighbor_list(space.periodic(BOX108)[0], BOX108, 2.5, float("nan"))


# ---------------------------------------------------------------- centre-of-mass motion and the minimum image
POS32, BOX32 = md.fcc_lattice(2, 0.8442)  # 32 atoms, box 3.36 >= 2 rc for rc = 1.6
N32 = len(POS32)


def test_langevin_temperature_is_unbiased_and_a_drift_is_not_heat():
    """BAOAB thermalises all 3N velocity components, the centre of mass included: 2 KE / (3N - 3) averaged
    3N / (3N - 3) kT = 1.032 for 32 atoms.  md.temperature takes the kinetic energy relative to the centre of
    mass over 3N - 3 (the same number at zero momentum).  gamma = 50 resamples the velocities in a few steps, so
    40,000 steps (float64) give a standard error ~0.0017: the old estimator, computed from the same frames, is
    > 4 SE high (the test can tell), the new one within 3 SE of kT."""
    import jax

    from particlejax.core import precision
    from particlejax.core.runner import rollout

    with precision("float64"):
        params = md.MDParams.create(md.LennardJones.create(), dt=0.005, cutoff=md.Cutoff(1.6, "shift"),
                                    integrator="langevin", kT=1.0, gamma=50.0)
        state = md.init(POS32, BOX32, params, kT=1.0, skin=None, seed=2)
        frames = jax.jit(lambda s: rollout(md.step, s, params, 40_000, 5, checkpoint=False).frames)(state)
        T = np.asarray(frames["observables/temperature"])[200:]
        T_total = 2.0 * np.asarray(frames["observables/kinetic_energy"])[200:] / (3 * N32 - 3)
        se, se_total = verification.block_standard_error(T), verification.block_standard_error(T_total)
        assert se < 0.004 and T_total.mean() - 1.0 > 4.0 * se_total  # resolves the 3N / (3N - 3) bias
        assert abs(T.mean() - 1.0) < 3.0 * se, (T.mean(), se)

        # exactly: a drift of the whole system adds to the kinetic energy, not to the temperature
        nve = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(1.6, "shift"))
        still = md.init(POS32, BOX32, nve, kT=1.0, skin=None, seed=3, mass=np.linspace(1.0, 2.0, N32))
        drifting = md.init(POS32, BOX32, nve, velocity=np.asarray(still.velocity) + [0.7, -0.2, 0.4], skin=None,
                           mass=np.linspace(1.0, 2.0, N32))
        assert float(md.temperature(still)) == pytest.approx(1.0, rel=1e-12)
        assert float(md.temperature(drifting)) == pytest.approx(1.0, rel=1e-12)
        ke_cm = 0.5 * np.sum(np.linspace(1.0, 2.0, N32)) * (0.7**2 + 0.2**2 + 0.4**2)
        assert float(md.kinetic_energy(drifting)) == pytest.approx(float(md.kinetic_energy(still)) + ke_cm, rel=1e-12)
        # the pressure's kinetic term is 2 KE / 3 V with the total KE (LAMMPS, GROMACS): unchanged at zero momentum
        V = float(np.prod(BOX32))
        assert float(md.pressure(still)) == pytest.approx((2.0 * float(md.kinetic_energy(still)) + float(still.virial)) / (3 * V), rel=1e-12)


def test_nose_hoover_refuses_a_given_velocity_whose_centre_of_mass_moves():
    """The chain thermostats the total kinetic energy as 3N - 3 degrees of freedom: a drift of 1 per particle
    (32 atoms, kT = 1) counted as heat, and the internal motion ran at T = 0.59.  Langevin damps a drift, NVE
    conserves it: both still take one.  Round-off (a previous run's velocities) passes."""
    nh = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(1.6, "shift"), integrator="nose_hoover")
    thermal = np.asarray(md.init(POS32, BOX32, nh, kT=1.0, skin=None, seed=5).velocity, float)
    with pytest.raises(ParameterError, match=r"velocity: the centre of mass moves .*allowed with integrator='nose_hoover': "
                                             r"<= 1e-06 of it.*Subtract the centre-of-mass velocity"):
        md.init(POS32, BOX32, nh, velocity=thermal + [1.0, 0.0, 0.0], skin=None)
    kicked = thermal.copy()
    kicked[0, 0] += 0.5  # one particle kicked: KE_cm / KE ~ 8e-5
    with pytest.raises(ParameterError, match="centre of mass moves"):
        md.init(POS32, BOX32, nh, velocity=kicked, skin=None)
    md.init(POS32, BOX32, nh, velocity=thermal + 1e-6, skin=None)  # KE_cm / KE ~ 1e-12: round-off passes
    md.init(POS32, BOX32, nh, velocity=np.zeros((N32, 3)), skin=None)  # at rest
    for integrator in ("nve", "langevin"):
        other = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(1.6, "shift"), integrator=integrator)
        md.init(POS32, BOX32, other, velocity=thermal + [1.0, 0.0, 0.0], skin=None)


def test_energy_and_forces_refuse_a_box_below_twice_the_cutoff():
    """Two atoms 1.8 apart in a box of 4 with r_cut = 2.5: the second image at 2.2 is inside the cut-off too, but
    md.energy counted the nearest only (U = -0.114 for -0.149), without the check md.init makes."""
    import jax

    params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5, "truncate"))
    R = jnp.asarray([[0.0, 0.0, 0.0], [1.8, 0.0, 0.0]])
    idx, species = md.brute_force_idx(2), jnp.zeros(2, jnp.int32)
    match = r"every box edge must be >= 2 r_cut = 5 \(cutoff.r_cut = 2.5\) for the minimum-image convention; got box edges \[4.0, 5.0, 6.0\]"
    with pytest.raises(ParameterError, match=match):
        md.energy(R, idx, [4.0, 5.0, 6.0], species, params)
    with pytest.raises(ParameterError, match=match):
        md.forces_energy_virial(R, idx, [4.0, 5.0, 6.0], species, params)
    assert np.isfinite(float(md.energy(R, idx, 5.0, species, params)))  # 2 r_cut itself is allowed
    # cut-off mode 'none' (every pair through its nearest image, by definition) and a traced box are not checked
    assert np.isfinite(float(md.energy(R, idx, 4.0, species, dataclasses.replace(params, cutoff=md.Cutoff(2.5, "none")))))
    assert np.isfinite(float(jax.jit(lambda b: md.energy(R, idx, b, species, params, 1))(4.0)))
