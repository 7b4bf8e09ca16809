"""Fluid calibrations: LBM and SPH viscosity from start-up channel profiles.

Each scene: (1) physics against the start-up Poiseuille series (Morris, Fox & Zhu 1997, eq. 22),
(2) recovery -- a synthetic target from known parameters, a start 50% off, recovered within 1%
(Levenberg-Marquardt: one compiled residual+Jacobian program), (3) float64 jax.grad of the loss
vs central finite differences.  Small sizes: compilation dominates the run time.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax.calibrate import fluids, verification
from particlejax.calibrate.losses import parameter_error
from particlejax.calibrate.uncertainty import laplace_from_jacobian
from particlejax.core import ParameterError, precision

TOL = verification.TOLERANCE  # the 1%


def _grad_vs_fd(make, h=1e-4):
    with precision("float64"):
        model = make()
        # any fixed target away from the start: the curves at the truth
        target = {k: np.asarray(v) for k, v in jax.jit(model.curves)(model.truth).items()}
        scale = max(float(np.max(np.abs(v))) for v in target.values())

        def loss(values):
            c = model.curves(values)
            return sum(jnp.mean((c[k] - target[k]) ** 2) for k in target) / scale**2

        vg = jax.jit(jax.value_and_grad(loss))
        point = {k: jnp.asarray(v, jnp.float64) for k, v in model.initial.items()}
        value, grad = vg(point)
        assert value > 0
        for k, v in point.items():
            step = h * float(v)
            fd = (float(vg(dict(point, **{k: v + step}))[0]) - float(vg(dict(point, **{k: v - step}))[0])) / (2 * step)
            assert float(grad[k]) == pytest.approx(fd, rel=1e-5), k


def _case_rows(case, model, result):
    rows = verification._rows(case, model, result, "")
    assert rows and all(row.passed for row in rows), [(row.quantity, row.value, row.rel_error) for row in rows]


def test_lbm_startup_series_and_recovery():
    # the "lbm_viscosity_recovery" verification case at small size, with more checks of the same run
    model, result, r, jac, curves = verification.lbm_recovery("small")
    _case_rows("lbm_viscosity_recovery", model, result)
    # physics: the target curves (model at the truth) against the series.  TRT with the magic 3/16 puts the
    # walls exactly halfway, so what remains is the O(dx^2) transient lattice error: measured 2.7e-3 u_max
    # with 8 nodes; 1% of u_max leaves room for float32
    u_max = model.truth["pressure_gradient"] * model.setup["width"] ** 2 / (8 * model.setup["density"] * model.truth["viscosity"])
    for name, t in zip(curves, model.setup["times"]):
        ref = fluids.startup_poiseuille(model.x, t, model.setup["width"], model.truth["pressure_gradient"], model.truth["viscosity"],
                                        model.setup["density"])
        assert np.max(np.abs(curves[name] - ref)) < 0.01 * u_max, name
    # the same away from the truth (at the start: nu x1.5 at tau 0.95, G x0.5): the recovery's target is the model's
    # own curves, so a lattice conversion exact only at the reference tau (e.g. tau proportional to nu, without the 1/2)
    # passed everything above
    start = {k: float(v) for k, v in model.initial.items()}
    at_start = jax.jit(model.curves)(start)
    u_max0 = start["pressure_gradient"] * model.setup["width"] ** 2 / (8 * model.setup["density"] * start["viscosity"])
    for name, t in zip(curves, model.setup["times"]):
        ref = fluids.startup_poiseuille(model.x, t, model.setup["width"], start["pressure_gradient"], start["viscosity"],
                                        model.setup["density"])
        assert np.max(np.abs(np.asarray(at_start[name]) - ref)) < 0.01 * u_max0, name
    # recovery of both parameters from a start 50% off (viscosity x1.5, pressure gradient x0.5)
    assert parameter_error(result.values, model.truth) < TOL, result.values
    # Laplace from the final Jacobian (log parameters: J in z is the relative Jacobian): finite errors and the
    # positive viscosity--driving correlation (G / nu fixes the final amplitude; the transient separates them)
    unc = laplace_from_jacobian(model.space.names, [result.values[k] for k in model.space.names], r, jac, sigma=1e-3)
    assert unc.correlation[0, 1] > 0.5
    assert all(np.isfinite(v) and v > 0 for v in unc.std_errors.values())


def test_lbm_gradient_matches_finite_differences():
    _grad_vs_fd(lambda: fluids.lbm_channel(nodes=8, times=(0.0203125, 0.040625)))  # 13 and 26 steps of 1.5625 ms


def test_sph_startup_series_and_recovery():
    # the "sph_viscosity_recovery" verification case at small size
    model, result, _, _, curves = verification.sph_recovery("small")
    _case_rows("sph_viscosity_recovery", model, result)
    # physics: the SPH verification's tolerance (3% of v_max = 1, docs/sph.md) on the row-mean profile
    for name, t in zip(curves, model.setup["times"]):
        ref = fluids.startup_poiseuille(model.x, t, model.setup["width"], model.setup["force"], model.truth["viscosity"])
        assert np.max(np.abs(curves[name] - ref)) < 0.03, name
    # and at the start (nu x1.5, the driving F fixed at the truth's): a scene exact only at the truth (a force that
    # followed the trial viscosity) passed the checks above, the recovery's target being its own curves
    nu0 = float(model.initial["viscosity"])
    at_start = jax.jit(model.curves)({"viscosity": nu0})
    for name, t in zip(curves, model.setup["times"]):
        ref = fluids.startup_poiseuille(model.x, t, model.setup["width"], model.setup["force"], nu0)
        assert np.max(np.abs(np.asarray(at_start[name]) - ref)) < 0.03, name
    assert parameter_error(result.values, model.truth) < TOL, result.values


def test_sph_gradient_matches_finite_differences():
    # 16 steps: the derivative of the Morris viscous term and the fixed time grid through the SPH step
    _grad_vs_fd(lambda: fluids.sph_channel(particles_across=8, times=(0.05,)))


def test_sph_profiles_are_nan_when_the_neighbour_table_overflowed(monkeypatch):
    # a start-up channel keeps its rows, so its table never overflows: the sticky flag is injected at the start
    import dataclasses

    from jax_md import partition

    from particlejax.sph import cases

    real = cases.poiseuille

    def overflowed(*a, **k):
        state, params, force = real(*a, **k)
        error = state.nbrs.error.update(partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW, True)
        return dataclasses.replace(state, nbrs=dataclasses.replace(state.nbrs, error=error)), params, force

    clean = fluids.sph_channel(particles_across=8, times=(0.05,))
    monkeypatch.setattr(cases, "poiseuille", overflowed)
    model = fluids.sph_channel(particles_across=8, times=(0.05,))
    assert all(np.all(np.isfinite(np.asarray(c))) for c in jax.jit(clean.curves)(clean.truth).values())
    assert all(np.all(np.isnan(np.asarray(c))) for c in jax.jit(model.curves)(model.truth).values())


def test_bad_inputs_raise():
    with pytest.raises(ParameterError, match="viscosity"):
        fluids.lbm_channel(viscosity=-1.0)
    with pytest.raises(ParameterError, match="save times"):
        fluids.lbm_channel(times=(0.1, 0.05))
    with pytest.raises(ParameterError, match="dt_fraction"):
        fluids.sph_channel(dt_fraction=0.3)
    # these used to pass silently (a negative start viscosity, a misspelt name) or divide by zero
    with pytest.raises(ParameterError, match=r"initial: viscosity must be in \(0, inf\]"):
        fluids.sph_channel(initial={"viscosity": -1.0})
    with pytest.raises(ParameterError, match=r"initial must give exactly.*unknown \['visc'\]"):
        fluids.lbm_channel(initial={"visc": 1e-6, "pressure_gradient": 8.0})
    with pytest.raises(ParameterError, match=r"particles_across must be an integer >= 4; got 0"):
        fluids.sph_channel(particles_across=0)
    for name in ("width", "v_max"):
        with pytest.raises(ParameterError, match=rf"{name} must be in \(0, inf\)"):
            fluids.sph_channel(**{name: 0.0})
    with pytest.raises(ParameterError, match=r"nodes must be an integer >= 4; got 16.0"):
        fluids.lbm_channel(nodes=16.0)


def test_sph_profiles_at_a_step_cut_by_the_viscous_limit_are_refused_or_nan():
    # the step takes min(dt, limits): above nu = 0.125 h^2 / dt the viscous limit cut it, so the 16 steps ended
    # before t = 0.05 and the profiles were compared at the wrong time (plausible but wrong numbers)
    model = fluids.sph_channel(particles_across=8, times=(0.05,))
    h, dt = model.setup["state"].config.h, model.setup["dt"]
    nu_max = 0.125 * h**2 / dt
    curves = jax.jit(model.curves)
    assert all(np.all(np.isfinite(np.asarray(c))) for c in curves({"viscosity": 0.9 * nu_max}).values())
    assert all(np.all(np.isnan(np.asarray(c))) for c in curves({"viscosity": 1.5 * nu_max}).values())
    model.check_values({"viscosity": 0.9 * nu_max})
    with pytest.raises(ParameterError, match=r"sph_channel: viscosity = .* would cut the time step below dt"):
        model.check_values({"viscosity": 1.5 * nu_max})
