"""The calibration demo behind ``particlejax demo``.

Simulate a sphere bouncing on a floor, calibrate its restitution coefficient
and contact stiffness against the height curve shipped in
``calibration/targets/bouncing_sphere.csv`` (synthetic data with known true
parameters and 1 mm Gaussian noise), show progress, print the parameter table
with Laplace standard errors, and save the fitted-curve, loss and scan plots
and the H5MD trajectory of the calibrated run.

Why the pipeline has a scan (docs/calibration.md, "Demo: the k_n sawtooth"):
the time-stepped contact lasts an integer number of steps, so the loss is
piecewise smooth in k_n with a jump each time the first contact gains or loses
a step (every ~2.2 % of k_n at dt = 5e-4) -- each piece holds its own local
minimum in the tilted e--k_n valley, and a gradient method cannot cross the
jumps.  So:

1. L-BFGS on the early window (first impact and rebound) from several starts
   around the initial guess, vmapped in one program: finds the valley;
2. a forward-only scan (one batched program, a few thousand runs) of the whole
   curve on a grid around that point, spanning several pieces: ranks the pieces;
3. L-BFGS on the whole curve from the best grid points of distinct pieces,
   vmapped in one program (the same compiled program as step 1: same loss,
   same number of starts, the window is a traced weight vector);
4. Gauss-Newton steps from the best start, and the Laplace errors there.
"""

from __future__ import annotations

import dataclasses
import os
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.calibrate import scenes
from particlejax.calibrate.losses import relative_mse
from particlejax.calibrate.optimize import calibrate, merge_stages, parameter_table, plot_fit, plot_history, save_history
from particlejax.calibrate.targets import load_csv
from particlejax.calibrate.uncertainty import gauss_newton
from particlejax.core import ParameterError
from particlejax.core.validation import check_out_dir

TARGET = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "calibration", "targets",
                      "bouncing_sphere.csv")

# Defaults of the full run and of --quick (the test's configuration).  ``scan`` is the grid around the
# early-window result: half-widths of ln e and ln k_n and the number of points along each.
FULL = dict(stages=(0.35, 1.0), starts=4, iterations=(40, 15), scan_e=0.05, scan_k=0.08, scan_points=(61, 41), chunk=512,
            start_spread=0.25, min_separation=0.015)
QUICK = dict(stages=(0.7, 1.0), starts=4, iterations=(20, 10), scan_e=0.05, scan_k=0.08, scan_points=(41, 21), chunk=512,
             start_spread=0.25, min_separation=0.015)


def target_path() -> str:
    """The shipped target (repository checkout), or the copy in ``particlejax/data`` of an installed package."""
    if os.path.exists(TARGET):
        return TARGET
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "data", "bouncing_sphere.csv")


def true_parameters(curve) -> dict[str, float]:
    """``# true: name=value, ...`` comment of a synthetic target file."""
    for line in curve.comments:
        if line.startswith("true:"):
            return {k.strip(): float(v) for k, v in re.findall(r"(\w+)=([-+0-9.eE]+)", line)}
    return {}


def stated_noise(curve) -> float | None:
    """``# noise: ... sigma = S ...`` comment of a synthetic target file (None when absent)."""
    for line in curve.comments:
        if line.startswith("noise:"):
            found = re.search(r"sigma\s*=\s*([-+0-9.eE]+)", line)
            if found:
                return float(found.group(1))
    return None


def spread_starts(initial, n: int, spread: float) -> dict[str, np.ndarray]:
    """``n`` starts: the initial guess, with ln k_n offsets spread evenly over +-``spread`` (the initial k_n among them)."""
    if n < 1:
        raise ParameterError(f"starts must be >= 1; got {n}")
    offsets = np.linspace(-spread, spread, n) if n > 1 else np.zeros(1)
    offsets[np.argmin(np.abs(offsets))] = 0.0  # the initial guess itself is always one of the starts
    return {"restitution": np.full(n, float(initial["restitution"])),
            "normal_stiffness": float(initial["normal_stiffness"]) * np.exp(offsets)}


def pick_starts(e, k, loss, n: int, min_separation: float) -> np.ndarray:
    """Indices of the ``n`` lowest-loss grid points whose k_n differ pairwise by >= ``min_separation`` (relative, in ln).

    The loss pieces are bands in k_n (docs/calibration.md), so distinct k_n means distinct pieces
    (or distinct places in one piece when the separation is below the piece width).
    """
    picked: list[int] = []
    lk = np.log(k)
    for i in np.argsort(loss):
        if not np.isfinite(loss[i]):
            break
        if all(abs(lk[i] - lk[j]) >= min_separation for j in picked):
            picked.append(int(i))
            if len(picked) == n:
                break
    while len(picked) < n:  # fewer distinct pieces than starts: repeat the best (a duplicate start is harmless)
        picked.append(picked[0])
    return np.asarray(picked)


def batched_evaluator(model, chunk: int):
    """``evaluate(values) -> (B, len(x))`` heights of any number of parameter sets with one compiled program of ``chunk``."""
    program = jax.jit(lambda v: model.curves_batched(v)["height"])

    def evaluate(values):
        e = np.asarray(values["restitution"], float).ravel()
        k = np.asarray(values["normal_stiffness"], float).ravel()
        out = []
        for i in range(0, e.size, chunk):
            n = min(chunk, e.size - i)
            pad = lambda a: np.pad(a[i:i + n], (0, chunk - n), mode="edge")  # noqa: E731
            out.append(np.asarray(program({"restitution": jnp.asarray(pad(e)), "normal_stiffness": jnp.asarray(pad(k))}))[:n])
        return np.concatenate(out)

    return evaluate


def plot_scan(e, k, loss, picked, best, truth, path) -> None:
    """The scan's loss map (log colour scale) with the picked starts, the result and the truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    im = ax.pcolormesh(k, e, np.log10(loss), shading="nearest", cmap="viridis")
    fig.colorbar(im, ax=ax, label="log10 relative MSE")
    ax.plot(k.ravel()[picked], e.ravel()[picked], "o", mfc="none", mec="w", label="L-BFGS starts")
    ax.plot(best["normal_stiffness"], best["restitution"], "r*", ms=12, label="calibrated")
    if truth:
        ax.plot(truth["normal_stiffness"], truth["restitution"], "k+", ms=12, mew=2, label="true")
    ax.set_xlabel("normal_stiffness [N/m]")
    ax.set_ylabel("restitution")
    ax.set_title("whole-curve loss on the scan grid")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_demo(out_dir: str = "demo_output", quick: bool = False, progress: bool | None = None) -> dict:
    """Run the demo; returns a dict with the table, the values, standard errors, timings and file paths."""
    t0 = time.perf_counter()
    c0 = time.process_time()
    cfg = QUICK if quick else FULL
    check_out_dir(out_dir)  # an existing file raised FileExistsError from makedirs
    os.makedirs(out_dir, exist_ok=True)
    curve = load_csv(target_path(), y="height")
    truth = true_parameters(curve)
    if quick:  # the test's configuration: the first 0.5 s of the record, at the target's time step (dt = 5e-4)
        model = scenes.bouncing_sphere(duration=0.5)
    else:
        model = scenes.bouncing_sphere(duration=float(curve.x[-1]))
    mask = curve.x <= model.x[-1] + 1e-9
    target = np.interp(model.x, curve.x[mask], curve.y[mask])
    tgt = jnp.asarray(target)
    space = model.space
    print(f"target: {os.path.relpath(target_path())} ({curve.x.size} points, {curve.x_label} vs {curve.y_label})")
    print(f"model: sphere r = {model.setup['radius']} m dropped from {model.setup['drop_height']} m, "
          f"{model.setup['n_steps']} steps of {model.setup['dt']} s; calibrating {space.names}")

    # One loss (and batched loss) object for both stages: calibrate() keeps the compiled vmapped L-BFGS
    # program for the next call with the same loss, space and number of starts.
    def loss(values, window):
        return relative_mse(model.curves(values)["height"], tgt, window)

    def batch_loss(values, window):
        return jax.vmap(relative_mse, in_axes=(0, None, None))(model.curves_batched(values)["height"], tgt, window)

    x = np.asarray(model.x, float)

    def window(fraction):
        return jnp.asarray((x <= x[0] + fraction * (x[-1] - x[0]) + 1e-12).astype(float))

    opts = dict(method="lbfgs", loss_tol=1e-12, rtol=1e-5, patience=3, progress=progress, batch_loss=batch_loss)
    n_starts = cfg["starts"]
    first_fraction, last_fraction = cfg["stages"]

    # 1. early window, several starts around the initial guess
    starts = spread_starts(model.initial, n_starts, cfg["start_spread"])
    print(f"stage 1: L-BFGS on t <= {first_fraction:.0%} of the record from {n_starts} starts (vmapped, one program)")
    stage1 = calibrate(loss, space, starts, max_iterations=cfg["iterations"][0], loss_args=window(first_fraction), **opts)
    centre = stage1.values
    t1 = time.perf_counter() - t0
    print(f"  best: {', '.join(f'{k}={v:.6g}' for k, v in centre.items())} (early-window loss {stage1.loss:.3g}; "
          f"{stage1.iterations} iterations; {t1:.1f} s wall, {time.process_time() - c0:.1f} s CPU so far)")

    # 2. forward-only scan of the whole curve around it
    n_e, n_k = cfg["scan_points"]
    le, lk = np.meshgrid(np.linspace(-cfg["scan_e"], cfg["scan_e"], n_e), np.linspace(-cfg["scan_k"], cfg["scan_k"], n_k),
                         indexing="ij")
    grid_e = np.minimum(centre["restitution"] * np.exp(le), space.parameters[0].high * (1 - 1e-6))
    grid_k = centre["normal_stiffness"] * np.exp(lk)
    evaluate = batched_evaluator(model, cfg["chunk"])
    heights = evaluate({"restitution": grid_e, "normal_stiffness": grid_k})
    grid_loss = np.mean((heights - target) ** 2, axis=1) / np.mean(target**2)
    picked = pick_starts(grid_e.ravel(), grid_k.ravel(), grid_loss, n_starts, cfg["min_separation"])
    t2 = time.perf_counter() - t0
    print(f"scan: {grid_loss.size} whole-curve runs (e x {n_e}, k_n x {n_k}; +-{cfg['scan_e']:.0%} / +-{cfg['scan_k']:.0%}) "
          f"in {t2 - t1:.1f} s; best grid point e={grid_e.ravel()[picked[0]]:.5g}, k_n={grid_k.ravel()[picked[0]]:.6g} "
          f"(loss {grid_loss[picked[0]]:.3g}; {time.process_time() - c0:.1f} s CPU so far)")

    # 3. whole curve from the best grid points of distinct k_n bands
    starts2 = {"restitution": grid_e.ravel()[picked], "normal_stiffness": grid_k.ravel()[picked]}
    print(f"stage 2: L-BFGS on the whole record from the {n_starts} best grid points of distinct k_n (vmapped, one program)")
    stage2 = calibrate(loss, space, starts2, max_iterations=cfg["iterations"][1], loss_args=window(last_fraction), **opts)
    # The lowest loss *visited* (every recorded iterate of every start), not only the final iterates: on a
    # loss with jumps the zoom line search can accept a step across one that raises the loss (measured:
    # two starts went from 1.5e-5 to 1.06e-4 in their last iterations).
    visited = np.where(np.isfinite(stage2.history["loss"]), stage2.history["loss"], np.inf)
    lowest = np.min(visited, axis=0)
    order = np.argsort(lowest)
    for s in order:
        print(f"  start {s}: ended at e={stage2.start_values['restitution'][s]:.6g}, "
              f"k_n={stage2.start_values['normal_stiffness'][s]:.6g}, loss {stage2.start_loss[s]:.4g}; "
              f"lowest loss visited {lowest[s]:.4g}")
    i_best, s_best = np.unravel_index(np.argmin(visited), visited.shape)
    stage2.values = {n: float(stage2.history["params"][i_best, s_best, j]) for j, n in enumerate(space.names)}
    t_cal = time.perf_counter() - t0
    print(f"  {stage2.iterations} iterations; {t_cal:.1f} s wall, {time.process_time() - c0:.1f} s CPU so far")

    # 4. Gauss-Newton polish (L-BFGS stops on rtol/patience in the long tilted valley) and Laplace errors
    def residual(values):
        return model.curves(values)["height"] - tgt

    stopped_at = dict(stage2.values)
    values, unc, gn_steps = gauss_newton(residual, space, stopped_at)
    print(f"L-BFGS best: {', '.join(f'{k}={v:.6g}' for k, v in stopped_at.items())}; Gauss-Newton step there = "
          f"{gn_steps[0]:.2g} std errors; after {len(gn_steps) - 1} Gauss-Newton step(s): "
          f"{', '.join(f'{k}={v:.6g}' for k, v in values.items())}")
    stage2.values = values
    stated = stated_noise(curve)
    local_minimum = stated is not None and unc.sigma > 1.2 * stated
    on_edge = (abs(np.log(values["restitution"] / centre["restitution"])) > 0.95 * cfg["scan_e"]
               or abs(np.log(values["normal_stiffness"] / centre["normal_stiffness"])) > 0.95 * cfg["scan_k"])
    if local_minimum:
        print(f"WARNING: residual rms {unc.sigma:.3g} exceeds the target's stated noise {stated:.3g}: this is a local minimum "
              "(the fit misses part of the curve), and the Laplace errors below describe only its local curvature, "
              "not the distance to the true parameters (docs/calibration.md, 'Demo: the k_n sawtooth').")
    if on_edge:
        print("WARNING: the result lies at the edge of the scan: widen it (FULL['scan_e'], FULL['scan_k'] in demo.py)")
    table = parameter_table(space.names, values, truth=truth or None, initial=model.initial,
                            std_errors=unc.std_errors, units={"normal_stiffness": "N/m"})
    print(table)
    evaluations = int(np.sum(stage1.evaluations) + np.sum(stage2.evaluations))
    print(f"noise estimate sigma = {unc.sigma:.3g} m" + (f" (stated {stated:.3g} m)" if stated else "") +
          f"; correlation(e, k_n) = {unc.correlation[0, 1]:+.3f}; {evaluations} L-BFGS simulations (value+gradient, "
          f"all starts) + {grid_loss.size} scan runs + {len(gn_steps)} Gauss-Newton (residual+Jacobian)")
    if truth:
        within = {n: abs(values[n] - truth[n]) / unc.std_errors[n] for n in space.names}
        print("distance to the true values: " + ", ".join(
            f"{n} {abs(values[n] - truth[n]) / truth[n]:.2%} = {within[n]:.2g} std errors" for n in space.names))

    curves = evaluate({"restitution": np.array([values["restitution"], model.initial["restitution"]]),
                       "normal_stiffness": np.array([values["normal_stiffness"], model.initial["normal_stiffness"]])})
    fitted, initial = curves[0], curves[1]
    paths = {"fit_png": os.path.join(out_dir, "fit.png"), "loss_png": os.path.join(out_dir, "loss.png"),
             "scan_png": os.path.join(out_dir, "scan.png"), "history_h5": os.path.join(out_dir, "history.h5"),
             "trajectory_h5md": os.path.join(out_dir, "calibrated.h5"), "table_txt": os.path.join(out_dir, "parameters.txt")}
    plot_fit(model.x, {"height": curve.y[mask]}, {"height": fitted}, paths["fit_png"], initial={"height": initial},
             x_label=curve.x_label, y_labels={"height": curve.y_label}, target_x=curve.x[mask])
    # Stage 2's starts are the scan's picks, not stage 1's ends: the parameter lines jump at the stage boundary.
    # Both stages in one result (history/stage per row, cumulative evaluations, totals): saved under stage 2's
    # result the file's evaluations restarted at the boundary and result/evaluations, result/iterations were
    # stage 2's alone (quick demo: 850 of the 1084 simulations printed, 10 of 22 iterations).
    history = dataclasses.replace(merge_stages([stage1, stage2]), loss=float(lowest[order[0]]))  # the loss returned
    plot_history(dataclasses.replace(history, method=f"lbfgs, {n_starts} starts, stages {first_fraction:g} | scan | "
                                                     f"{last_fraction:g}"), paths["loss_png"], truth=truth or None)
    plot_scan(grid_e, grid_k, grid_loss.reshape(grid_e.shape), picked, values, truth, paths["scan_png"])
    save_history(paths["history_h5"], history, extra={"scan/restitution": grid_e, "scan/normal_stiffness": grid_k,
                                                     "scan/loss": grid_loss.reshape(grid_e.shape),
                                                     "scan/picked": picked})
    with open(paths["table_txt"], "w") as fh:
        fh.write(table + "\n")

    # H5MD trajectory of the calibrated run
    from particlejax import dem
    from particlejax.core.io import H5MDWriter
    from particlejax.core.runner import run

    params = scenes.params_for(model, values)
    state = model.setup["state"]
    attrs = {"calibrated": values, "std_errors": unc.std_errors, "target": os.path.basename(target_path())}
    with H5MDWriter(paths["trajectory_h5md"], dimension=3, attrs=attrs, units={"length": "m", "time": "s"}) as writer:
        run(dem.step, state, params, model.setup["n_steps"], save_every=model.setup["save_every"] * 5, output=writer,
            progress=False)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    print(f"wrote {', '.join(os.path.relpath(p) for p in paths.values())}  ({wall:.1f} s wall, {cpu:.1f} s CPU)")
    return {"table": table, "values": values, "std_errors": unc.std_errors, "correlation": unc.correlation.tolist(),
            "truth": truth, "initial": dict(model.initial), "evaluations": evaluations, "scan_runs": int(grid_loss.size),
            "loss": float(lowest[order[0]]), "calibration_seconds": t_cal, "seconds": wall, "cpu_seconds": cpu,
            "paths": paths, "lbfgs_values": stopped_at, "stage1_values": dict(centre),
            "start_values": {k: v.tolist() for k, v in stage2.start_values.items()},
            "start_loss": stage2.start_loss.tolist(), "gauss_newton_step_over_std": gn_steps,
            "local_minimum": local_minimum, "scan_edge": bool(on_edge), "stated_noise": stated, "sigma": unc.sigma}
