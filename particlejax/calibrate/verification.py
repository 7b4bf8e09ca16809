"""Recovery cases: synthetic targets from known parameters, a start 50% off, recovered within 1%.

``particlejax verify calibrate`` runs them at full size; the test suite at "small".
The reference value of every row is the parameter that generated the target;
the tolerance is the issue's 1% recovery requirement.

DEM (bouncing sphere, compression): L-BFGS on the curve loss (tests/test_calibrate_recovery.py).
Fluids (LBM and SPH start-up channels): Levenberg-Marquardt on the profile residuals, one compiled
residual+Jacobian program (tests/test_calibrate_fluids.py calls the same functions at "small").
LJ: Gauss-Newton with the fluctuation Jacobian against a target from MD at the truth with its own
seed (tests/test_calibrate_md.py, "small").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.calibrate import scenes
from particlejax.calibrate.optimize import calibrate_curves
from particlejax.core.verify import Case, Row

TOLERANCE = 0.01


def recover(model, stages, method="lbfgs", loss_tol=1e-10, max_iterations=60):
    """Calibrate ``model`` against its own noise-free curves at ``model.truth`` from ``model.initial``."""
    target = {k: np.asarray(v) for k, v in jax.jit(model.curves)(model.truth).items()}
    result, _ = calibrate_curves(model, target, stages=stages, method=method, loss_tol=loss_tol,
                                 max_iterations=max_iterations, progress=False)
    return result


def _rows(case: str, model, result, source: str) -> list[Row]:
    rows = []
    for name in model.space.names:
        rows.append(Row.compare("calibrate", case, f"{name} (start {model.initial[name]:g})", model.truth[name],
                                result.values[name], TOLERANCE, source))
    return rows


def bouncing_sphere_case(size: str) -> list[Row]:
    """Restitution and stiffness from the height curve of a sphere bouncing on a floor (start: e -50%, k +50%)."""
    if size == "small":
        model = scenes.bouncing_sphere(duration=0.5, dt=1e-3, save_every=5)
        stages = (0.7, 1.0)
    else:
        model = scenes.bouncing_sphere()
        stages = (0.35, 1.0)
    result = recover(model, stages, loss_tol=1e-8 if size == "small" else 1e-10)
    return _rows("bouncing_sphere_recovery", model, result, "synthetic target from the true parameters (issue: within 1%)")


def compression_case(size: str) -> list[Row]:
    """Stiffness, friction and damping from axial and lateral stress of a load-unload test (start: 50% off).

    Full size: L-BFGS on the relative curve loss (the batched reverse-mode path).  Small size (the test
    suite): Levenberg-Marquardt on the same curves, one compiled forward-mode residual+Jacobian program
    (3 tangents) -- the vmapped L-BFGS step inlines the batched rollout and its gradient several times
    (zoom line search) and took ~140 s to compile and run on 2 cores; L-BFGS with a batched DEM loss stays
    tested on the bouncing sphere (tests/test_calibrate_lbfgs_batched.py) and here at full size.
    """
    if size == "small":
        model = scenes.compression(n_side=3, load_time=0.2, n_points=20)
        result = recover_profiles(model, max_iterations=30)[0]
    else:
        model = scenes.compression()
        result = recover(model, (1.0,), loss_tol=1e-10)
    return _rows("compression_recovery", model, result, "synthetic target from the true parameters (issue: within 1%)")


# ------------------------------------------------------------------------------------------- fluids

FLUID_SIZES = {
    "lbm": {"small": dict(nodes=8, times=(0.05, 0.1)), "full": dict()},  # full: 16 nodes, 4 profiles (the script's)
    "sph": {"small": dict(particles_across=8, times=(0.25, 0.5)), "full": dict(times=(0.25, 0.5, 1.0))},  # full: 10 across
}


def recover_profiles(model, max_iterations: int = 20):
    """Levenberg-Marquardt from ``model.initial`` against the model's own curves at ``model.truth``.

    Returns ``(result, residual, jacobian, target)`` (residuals scaled by the largest target value)."""
    from particlejax.calibrate.least_squares import levenberg_marquardt

    target = {k: np.asarray(v) for k, v in jax.jit(model.curves)(model.truth).items()}
    scale = max(float(np.max(np.abs(v))) for v in target.values())

    def residual(values):
        c = model.curves(values)
        return jnp.concatenate([(c[k] - target[k]) / scale for k in target])

    result, r, jac = levenberg_marquardt(residual, model.space, model.initial, max_iterations=max_iterations,
                                         check=model.check_values)
    return result, r, jac, target


def lbm_recovery(size: str):
    from particlejax.calibrate import fluids

    model = fluids.lbm_channel(**FLUID_SIZES["lbm"][size])
    return (model,) + recover_profiles(model)


def sph_recovery(size: str):
    from particlejax.calibrate import fluids

    model = fluids.sph_channel(**FLUID_SIZES["sph"][size])
    return (model,) + recover_profiles(model)


def lbm_case(size: str) -> list[Row]:
    """LBM (D2Q9 TRT) viscosity and driving pressure gradient from start-up channel profiles (start: nu x1.5, G x0.5)."""
    model, result, _, _, _ = lbm_recovery(size)
    return _rows("lbm_viscosity_recovery", model, result, "synthetic target from the true parameters (issue: within 1%)")


def sph_case(size: str) -> list[Row]:
    """WCSPH viscosity from start-up channel profiles (start: nu x1.5)."""
    model, result, _, _, _ = sph_recovery(size)
    return _rows("sph_viscosity_recovery", model, result, "synthetic target from the true parameters (issue: within 1%)")


# ----------------------------------------------------------------------------------------------- LJ

def lj_setup(size: str):
    """(system, state points, sampling settings) of the LJ recovery: N = 108, r_c = 2.5 sigma at rho* 0.8, 0.86
    (small: the test's 200 samples per point and iteration; full: N = 256, r_c = 3 sigma, rho* 0.78, 0.86, 0.9,
    the NIST script's set-up, 200 samples)."""
    from particlejax.calibrate import md as cmd

    eps, sig = cmd.ARGON["epsilon"], cmd.ARGON["sigma"]
    temperature = 0.85 * eps
    if size == "small":
        system = cmd.LJSystem(108, r_cut=2.5 * sig, mass=eps / sig**2)
        densities = (0.8, 0.86)
    else:
        system = cmd.LJSystem(256, r_cut=3.0 * sig, mass=eps / sig**2)
        densities = (0.78, 0.86, 0.9)
    points = [cmd.StatePoint(temperature, rho / sig**3) for rho in densities]
    return system, points, dict(n_samples=200, final_repeats=6)


def lj_recovery(size: str):
    """Target from MD at the truth (seed 101); Gauss-Newton from epsilon x0.5, sigma x1.5 (seed 7).  Returns the result."""
    from particlejax.calibrate import md as cmd

    eps, sig = cmd.ARGON["epsilon"], cmd.ARGON["sigma"]
    system, points, kw = lj_setup(size)
    ref = cmd.gauss_newton_ensemble(system, points, np.zeros((len(points), 2)), {"epsilon": eps, "sigma": sig},
                                    scale=np.ones((len(points), 2)), iterations=0, seed=101, progress=None, **kw)
    return cmd.gauss_newton_ensemble(system, points, ref.means, {"epsilon": 0.5 * eps, "sigma": 1.5 * sig},
                                     target_std=ref.errors, iterations=20, tol=0.005, seed=7, progress=None, **kw)


def lj_case(size: str) -> list[Row]:
    """LJ epsilon and sigma from <u> and <p> at two or three liquid densities (start: epsilon x0.5, sigma x1.5)."""
    from particlejax.calibrate import md as cmd

    res = lj_recovery(size)
    rows = []
    for name in cmd.NAMES:
        start = 0.5 if name == "epsilon" else 1.5
        rows.append(Row.compare("calibrate", "lj_recovery", f"{name} (start x{start:g})", cmd.ARGON[name], res.values[name],
                                TOLERANCE, "synthetic target from MD at the true parameters, own seed (issue: within 1%)"))
    return rows


CASES = [
    Case("calibrate", "bouncing_sphere_recovery", bouncing_sphere_case),
    Case("calibrate", "compression_recovery", compression_case),
    Case("calibrate", "lbm_viscosity_recovery", lbm_case),
    Case("calibrate", "sph_viscosity_recovery", sph_case),
    Case("calibrate", "lj_recovery", lj_case),
]
# the test suite runs these three through tests/test_calibrate_fluids.py and tests/test_calibrate_md.py
# (which check more of the same run); tests/test_calibrate_recovery.py runs the DEM cases
TESTED_ELSEWHERE = ("lbm_viscosity_recovery", "sph_viscosity_recovery", "lj_recovery")
