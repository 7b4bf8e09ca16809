"""Input checks of the calibration library (second batch): LJ ensemble fit tables and run lengths, block
errors, the MD blow-up report, fluid save times on the step grid, batched rollout segments.

The MD is stubbed (``Sampler.sample`` / ``fluctuation_average`` / ``_sample_scan`` replaced) so only the
argument handling runs: no MD is compiled here.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from particlejax.calibrate import batching, fluids, md as cmd, scenes
from particlejax.core import ParameterError

EPS, SIG = cmd.ARGON["epsilon"], cmd.ARGON["sigma"]
T = 0.85 * EPS
SYSTEM = cmd.LJSystem(108, r_cut=2.5 * SIG, mass=EPS / SIG**2)
POINTS = [cmd.StatePoint(T, r / SIG**3) for r in (0.78, 0.82, 0.86)]
MEANS = np.array([[-800.0, 10.0]] * 3)  # what the stubbed MD returns at every point: u, p
TRUTH = {"epsilon": EPS, "sigma": SIG}


@pytest.fixture
def stub_md(monkeypatch):
    """Sampler.sample -> 20 zero configurations; fluctuation_average -> exact means MEANS[0], identity Jacobian."""
    monkeypatch.setattr(cmd.Sampler, "sample", lambda self, values, *a: np.zeros((20, 108, 3), np.float32))
    rng = np.random.default_rng(0)
    per = jnp.asarray(MEANS[0] + rng.standard_normal((20, 2)))
    monkeypatch.setattr(cmd, "fluctuation_average", lambda *a: (jnp.asarray(MEANS[0]), jnp.eye(2), per))


def _fit(target, **kw):
    kw = {"scale": np.ones((3, 2)), "iterations": 0, "progress": None, **kw}
    return cmd.gauss_newton_ensemble(SYSTEM, POINTS, target, TRUTH, **kw)


def test_ensemble_tables_must_be_points_by_two(stub_md):
    # a transposed (2, points) table (u row, p row) was silently re-paired by reshape: refused
    with pytest.raises(ParameterError, match=r"target must have shape \(len\(points\), 2\) = \(3, 2\).*got shape \(2, 3\)"):
        _fit(MEANS.T.copy())
    with pytest.raises(ParameterError, match=r"target_std must have shape \(len\(points\), 2\) = \(3, 2\).*got shape \(2, 3\)"):
        _fit(MEANS.copy(), scale=None, target_std=np.ones((2, 3)))
    with pytest.raises(ParameterError, match=r"target_std must have shape .* got shape \(6,\)"):
        _fit(MEANS.copy(), scale=None, target_std=np.ones(6))
    with pytest.raises(ParameterError, match=r"scale must be a scalar or have shape \(2,\) \(u, p\) or \(len\(points\), 2\) = "
                                             r"\(3, 2\); got shape \(2, 3\)"):
        _fit(MEANS.copy(), scale=np.ones((2, 3)))
    # (points, 2) at the stub's exact means: zero residuals; a scale per observable (2,) and a scalar work too
    for scale in (np.ones((3, 2)), np.ones(2), 1.0):
        assert np.all(_fit(MEANS.copy(), scale=scale).residual == 0)
    # NaN in target_std (no stated uncertainty) is still taken as 0
    std = np.full((3, 2), np.nan)
    res = _fit(MEANS.copy(), scale=None, target_std=std)
    assert np.all(np.isfinite(res.residual))


def test_ensemble_run_lengths_scale_and_initial_are_checked(stub_md):
    with pytest.raises(ParameterError, match=r"n_samples must be an integer >= 10; got 5"):
        _fit(MEANS.copy(), n_samples=5)
    with pytest.raises(ParameterError, match=r"every must be an integer >= 1; got 0"):
        _fit(MEANS.copy(), every=0)
    with pytest.raises(ParameterError, match=r"n_equilibrate must be an integer >= 0; got -1"):
        _fit(MEANS.copy(), n_equilibrate=-1)
    with pytest.raises(ParameterError, match=r"n_samples must be an integer >= 10; got 100.0"):
        _fit(MEANS.copy(), n_samples=100.0)
    with pytest.raises(ParameterError, match=r"scale must be in \(0, inf\); got 0"):
        _fit(MEANS.copy(), scale=np.array([1.0, 0.0]))
    # a negative start epsilon used to reach the sampler as exp(log(-119.8)) and be reported as "got nan"
    for eps in (-119.8, 0.0):
        with pytest.raises(ParameterError, match=rf"initial epsilon must be in \(0, inf\); got {eps:g}"):
            cmd.gauss_newton_ensemble(SYSTEM, POINTS, MEANS.copy(), {"epsilon": eps, "sigma": SIG}, iterations=0, progress=None)


def test_ensemble_step_controls_are_checked(stub_md):
    """A negative max_step reversed every Gauss-Newton step, 0 returned the start and NaN a NaN fit; final_repeats = 1.5
    raised a raw TypeError, points = [] a raw numpy one."""
    for value in (-0.3, 0.0, float("nan")):
        with pytest.raises(ParameterError, match=r"max_step must be (finite and )?in \(0, inf\)"):
            _fit(MEANS.copy(), max_step=value)
    with pytest.raises(ParameterError, match=r"tol must be (finite and )?in \[0, inf\)"):
        _fit(MEANS.copy(), tol=-1.0)
    with pytest.raises(ParameterError, match=r"final_repeats must be an integer >= 1; got 1.5"):
        _fit(MEANS.copy(), final_repeats=1.5)
    with pytest.raises(ParameterError, match=r"final_steps must be an integer >= 1; got 0"):
        _fit(MEANS.copy(), final_steps=0)
    with pytest.raises(ParameterError, match=r"seed must be an integer >= 0; got -1"):
        _fit(MEANS.copy(), seed=-1)
    with pytest.raises(ParameterError, match=r"points must hold at least one state point"):
        cmd.gauss_newton_ensemble(SYSTEM, [], np.zeros((0, 2)), TRUTH, iterations=0, progress=None)


def test_block_error_needs_two_to_k_blocks():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((100, 2))
    assert np.all(np.isfinite(cmd.block_error(x))) and cmd.block_error(x, blocks=100).shape == (2,)
    # 5 samples in 10 blocks gave NaN (then a LAPACK LinAlgError in the fit); 1 block gave NaN; 0 divided by zero
    with pytest.raises(ParameterError, match=r"blocks must be in \[2, number of samples = 5\]; got 10"):
        cmd.block_error(x[:5])
    for blocks in (1, 0):
        with pytest.raises(ParameterError, match=rf"blocks must be an integer >= 2; got {blocks}"):
            cmd.block_error(x, blocks=blocks)


def _fake_scan(tried, finite):
    def scan(state, params, melt, n_melt, n_equilibrate, n_samples, every):
        tried.append(float(params.dt))
        fill = 0.0 if finite else jnp.nan
        return state, (jnp.full((n_samples,) + state.position.shape, fill), jnp.full((n_samples,), fill))

    return scan


def test_sampler_checks_run_lengths(monkeypatch):
    system = cmd.LJSystem(32, r_cut=1.5 * SIG, mass=EPS / SIG**2)
    smp = cmd.Sampler(system, cmd.StatePoint(T, 0.86 / SIG**3))
    tried = []
    monkeypatch.setattr(cmd, "_sample_scan", _fake_scan(tried, True))
    assert smp.sample(TRUTH, 0, 3, 1).shape == (3, 32, 3)
    for args, match in (((10, 5, 0), r"every must be an integer >= 1; got 0"),
                        ((10, 0, 2), r"n_samples must be an integer >= 1; got 0"),
                        ((-1, 5, 2), r"n_equilibrate must be an integer >= 0; got -1")):
        with pytest.raises(ParameterError, match=match):
            smp.sample(TRUTH, *args)
    assert len(tried) == 1


def test_blow_up_reports_the_last_dt_factor_tried(monkeypatch):
    system = cmd.LJSystem(32, r_cut=1.5 * SIG, mass=EPS / SIG**2)
    smp = cmd.Sampler(system, cmd.StatePoint(T, 0.86 / SIG**3))
    tried = []
    monkeypatch.setattr(cmd, "_sample_scan", _fake_scan(tried, False))
    with pytest.raises(ParameterError, match=r"in 6 tries with dt x1 down to x0\.03125: lower dt_reduced") as info:
        smp.sample(TRUTH, 10, 5, 2)
    assert "0.015625" not in str(info.value)
    t_lj = SIG * np.sqrt(system.mass / EPS)
    factors = np.asarray(tried) / (system.dt_reduced * t_lj)
    assert factors == pytest.approx([1, 1 / 2, 1 / 4, 1 / 8, 1 / 16, 1 / 32], rel=1e-6)
    assert smp.dt_factor == 1 / 32  # the factor actually tried last, not one halving further


def test_fluid_save_times_must_be_on_the_step_grid():
    # default LBM lattice: dt = 0.390625 ms; 0.025 s = 64 steps is on the grid, 0.01 s = 25.6 steps is not
    m = fluids.lbm_channel(times=(0.025, 0.05))
    assert m.setup["steps"] == [64, 128] and m.setup["times"] == pytest.approx([0.025, 0.05], rel=1e-12)
    with pytest.raises(ParameterError, match=r"times must be whole multiples of the time step dt = 0.000390625 s.*"
                                             r"got t = 0.01 s = 25.6 steps; nearest allowed: 0.009765625 or 0.01015625 s"):
        fluids.lbm_channel(times=(0.01, 0.05))
    # non-finite or negative times: a raw ValueError / OverflowError before
    for bad, match in (((float("nan"),), r"times must be finite and in \(0, inf\); got nan"),
                       ((0.025, float("inf")), r"times must be finite and in \(0, inf\); got \[0.025, inf\]"),
                       ((-0.025,), r"times must be in \(0, inf\); got -0.025")):
        with pytest.raises(ParameterError, match=match):
            fluids.lbm_channel(times=bad)
        with pytest.raises(ParameterError, match=match):
            fluids.sph_channel(particles_across=8, times=bad)
    with pytest.raises(ParameterError, match="save times"):
        fluids.lbm_channel(times=(0.1, 0.05))
    for bad in (0.1, ["a"], [True]):  # raw TypeError / ValueError from float() before
        for build in (fluids.lbm_channel, lambda times: fluids.sph_channel(particles_across=8, times=times)):
            with pytest.raises(ParameterError, match=r"save times `times` must be a sequence of numbers"):
                build(times=bad)
    # SPH: dt puts the first time on the grid (0.05 s = 20 steps of 2.5 ms here); a later one between steps is refused
    m = fluids.sph_channel(particles_across=8, times=(0.05, 0.1))
    dt = m.setup["dt"]
    assert m.setup["times"] == pytest.approx([0.05, 0.1], rel=1e-12)
    with pytest.raises(ParameterError, match=r"times must be whole multiples of the time step .*nearest allowed"):
        fluids.sph_channel(particles_across=8, times=(0.05, 0.1 + 0.4 * dt))


def test_rollouts_need_a_positive_integer_save_every():
    observe = lambda s, p: s  # noqa: E731  (never reached: the check comes first)
    for save_every in (0, -2, 2.5):
        with pytest.raises(ParameterError, match=rf"save_every must be an integer >= 1; got {save_every}"):
            batching.batched_rollout(None, None, None, 10, save_every, observe)
        with pytest.raises(ParameterError, match=rf"save_every must be an integer >= 1; got {save_every}"):
            scenes.observed_rollout(None, None, None, 10, save_every, observe)
