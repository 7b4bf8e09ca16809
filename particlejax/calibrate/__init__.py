"""Calibration of simulation parameters by gradient descent, uncertainty, and batched parameter sweeps.

Typical use::

    from particlejax.calibrate import scenes, optimize, uncertainty
    model = scenes.bouncing_sphere()
    target = {"height": height_data}              # on model.x
    result, _ = optimize.calibrate_curves(model, target, stages=(0.35, 1.0))
    print(result.table(truth=model.truth, initial=model.initial))

Modules: :mod:`~particlejax.calibrate.targets` (CSV curves with units),
:mod:`~particlejax.calibrate.losses`, :mod:`~particlejax.calibrate.spaces`
(bounds and transforms), :mod:`~particlejax.calibrate.optimize` (optax Adam /
L-BFGS, several starts vmapped), :mod:`~particlejax.calibrate.uncertainty`
(Gauss-Newton / Laplace), :mod:`~particlejax.calibrate.sweep` (grid / LHS /
Sobol designs, vmapped in chunks, sharded over devices and hosts),
:mod:`~particlejax.calibrate.scenes` (DEM test scenes), :mod:`~particlejax.calibrate.demo`,
:mod:`~particlejax.calibrate.fluids` (LBM / SPH viscosity from start-up channel profiles),
:mod:`~particlejax.calibrate.md` (Lennard-Jones epsilon, sigma from ensemble averages with the
fluctuation Jacobian), :mod:`~particlejax.calibrate.least_squares` (Levenberg-Marquardt, one compiled
residual + Jacobian program).
"""

from particlejax.calibrate.spaces import Parameter, ParameterSpace
from particlejax.calibrate.targets import TargetCurve, load_csv, load_curves, save_csv, interpolate
from particlejax.calibrate.losses import mse, relative_mse, curve_loss, multi_curve_loss
from particlejax.calibrate.optimize import CalibrationResult, calibrate, calibrate_curves
from particlejax.calibrate.uncertainty import Uncertainty, laplace

__all__ = [
    "Parameter", "ParameterSpace", "TargetCurve", "load_csv", "load_curves", "save_csv", "interpolate",
    "mse", "relative_mse", "curve_loss", "multi_curve_loss", "CalibrationResult", "calibrate", "calibrate_curves",
    "Uncertainty", "laplace",
]
