"""Shared driver of the viscosity calibrations (lbm_viscosity.py, sph_viscosity.py): fit a start-up
channel model to velocity profiles read from a CSV target, report true / initial / calibrated with
Laplace standard errors, plot the fitted profiles over the target and the loss history."""

from __future__ import annotations

import os
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.calibrate.least_squares import levenberg_marquardt
from particlejax.calibrate.optimize import calibrate, parameter_table, plot_history, save_history
from particlejax.calibrate.targets import interpolate, load_curves
from particlejax.calibrate.uncertainty import laplace


def header_values(comments, key: str) -> dict[str, float]:
    """``# key: name=value, ...`` line of a target file (spaces around ``=`` allowed: the shipped targets have them)."""
    for line in comments:
        if line.startswith(key + ":"):
            return {k: float(v) for k, v in re.findall(r"(\w+)\s*=\s*([-+0-9.eE]+)", line)}
    return {}


def fit_profiles(model, target_path: str, out_dir: str, *, method: str = "lbfgs", max_iterations: int = 60, title: str = "") -> dict:
    t0 = time.perf_counter()
    os.makedirs(out_dir, exist_ok=True)
    curves = load_curves(target_path)
    names = list(curves)
    model_names = list(jax.eval_shape(model.curves, model.truth))
    if sorted(names) != sorted(model_names):
        raise SystemExit(f"target columns {names} do not match the model's curves {model_names}")
    truth = header_values(next(iter(curves.values())).comments, "true")
    scale = max(float(np.max(np.abs(c.y))) for c in curves.values())
    x_model = jnp.asarray(model.x)
    tgt = {k: jnp.asarray(c.y) for k, c in curves.items()}

    def residual(values):  # target points, in units of the largest target velocity
        sim = model.curves(values)
        return jnp.concatenate([(interpolate(x_model, sim[k], curves[k].x) - tgt[k]) / scale for k in names])

    print(f"target: {os.path.relpath(target_path)} ({len(names)} profiles x {curves[names[0]].x.size} points; "
          f"{curves[names[0]].x_label} vs {', '.join(c.y_label for c in curves.values())})")
    print(f"model: {model.name}, {', '.join(f'{k}={v}' for k, v in model.setup.items() if isinstance(v, (int, float, list)))}")
    if method == "lm":
        result, r, jac = levenberg_marquardt(residual, model.space, model.initial, max_iterations=max_iterations,
                                             check=model.check_values)
    else:
        loss = lambda v: jnp.sum(residual(v) ** 2)  # noqa: E731
        result = calibrate(loss, model.space, dict(model.initial), method=method, max_iterations=max_iterations,
                           loss_tol=1e-14, rtol=1e-7, patience=4, check=model.check_values)
    t_cal = time.perf_counter() - t0
    unc = laplace(residual, model.space, result.values)
    stated = header_values(next(iter(curves.values())).comments, "noise").get("sigma")
    table = parameter_table(model.space.names, result.values, truth=truth or None, initial=model.initial,
                            std_errors=unc.std_errors, units={p.name: p.unit for p in model.space.parameters})
    print(table)
    note = f"residual rms {unc.sigma * scale:.3g} m/s"
    if stated:
        note += f" (target noise {stated:.3g} m/s)"
    print(f"{note}; {int(result.evaluations[0])} simulations ({result.method}, {result.iterations} iterations: {result.reason[0]}); "
          f"calibration {t_cal:.1f} s")
    if unc.correlation.shape[0] > 1:
        print("correlation:\n" + "\n".join("  " + " ".join(f"{c:+.3f}" for c in row) for row in unc.correlation))
    f = jax.jit(model.curves)
    fitted = {k: np.asarray(v) for k, v in f(result.values).items()}
    initial = {k: np.asarray(v) for k, v in f(model.initial).items()}
    _plot(model, curves, fitted, initial, os.path.join(out_dir, "fit.png"), title)
    plot_history(result, os.path.join(out_dir, "loss.png"), truth=truth or None)
    save_history(os.path.join(out_dir, "history.h5"), result)
    with open(os.path.join(out_dir, "parameters.txt"), "w") as fh:
        fh.write(table + "\n" + note + "\n")
    print(f"wrote {os.path.relpath(out_dir)}/fit.png, loss.png, history.h5, parameters.txt ({time.perf_counter() - t0:.1f} s)")
    return {"values": result.values, "std_errors": unc.std_errors, "truth": truth, "initial": dict(model.initial),
            "evaluations": int(result.evaluations[0]), "sigma": unc.sigma * scale, "seconds": time.perf_counter() - t0}


def _plot(model, curves, fitted, initial, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, (k, c) in enumerate(curves.items()):
        colour = f"C{i}"
        ax.plot(c.x, c.y, "o", ms=3, color=colour, label=f"target {k}")
        ax.plot(model.x, initial[k], ":", color=colour, lw=1)
        ax.plot(model.x, fitted[k], "-", color=colour, lw=1.5)
    ax.plot([], [], ":", color="gray", label="initial")
    ax.plot([], [], "-", color="gray", label="calibrated")
    first = next(iter(curves.values()))
    ax.set_xlabel(first.x_label)
    ax.set_ylabel(f"velocity [{first.y_unit}]")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
