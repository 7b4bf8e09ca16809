"""Calibrate Lennard-Jones epsilon and sigma of argon-like MD against NIST energy and pressure data.

    python calibration/lj_nist.py [--out calibration/results/lj_nist] [--n 256] [--densities 0.78,0.86,0.9]
                                  [--check-gradient] [--write-target]

Target: calibration/targets/lj_nist_argon.csv -- the NIST SRSW Monte Carlo table at T* = 0.85
(particlejax/data/nist_lj_mc_t085.csv: LJ truncated at 3 sigma with long-range corrections, N = 500)
converted to physical units with the textbook argon parameters epsilon/k_B = 119.8 K, sigma = 3.405 A
(T = 101.83 K; density [1/A^3], u [K per particle], p [MPa]).  The "true" parameters are therefore the
argon values used in the conversion; a perfect model recovers them up to the statistical and
finite-size differences between our short NVT MD and NIST's MC.

Model: N particles (default 256) at each physical density, LJ truncated at the fixed physical cut-off
3 x 3.405 A with long-range corrections, BAOAB Langevin sampling; Gauss-Newton on z-scored residuals
with the fluctuation (reweighting) Jacobian (particlejax.calibrate.md).  Start: epsilon x0.5, sigma x1.5.
Writes fit.png (u and p vs density), loss.png, history.json and parameters.txt.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

import numpy as np

from particlejax.calibrate import md as cmd
from particlejax.calibrate.targets import load_curves, save_csv
from particlejax.calibrate.optimize import parameter_table
from particlejax.calibrate.uncertainty import laplace_from_jacobian

HERE = os.path.dirname(os.path.abspath(__file__))
TARGET = os.path.join(HERE, "targets", "lj_nist_argon.csv")
NIST = os.path.join(os.path.dirname(HERE), "particlejax", "data", "nist_lj_mc_t085.csv")
T_REDUCED = 0.85
LIQUID = (0.78, 0.86, 0.9)  # liquid rows of the table, both u_std and p_std stated (0.776, next to 0.78, adds little)


def write_target() -> None:
    with open(NIST) as fh:
        lines = [line.strip() for line in fh if line.strip() and not line.startswith("#")]
    keys = lines[0].split(",")
    data = [dict(zip(keys, map(float, line.split(",")))) for line in lines[1:]]
    eps, sig = cmd.ARGON["epsilon"], cmd.ARGON["sigma"]
    rows = [r for r in data if any(abs(r["density"] - d) < 1e-9 for d in LIQUID)]
    rho = np.array([r["density"] for r in rows]) / sig**3
    conv_p = eps / sig**3 * cmd.PRESSURE_MPA_PER_K_A3
    cols = {"u": np.array([r["u"] for r in rows]) * eps, "u_std": np.array([r["u_std"] for r in rows]) * eps,
            "p": np.array([r["p"] for r in rows]) * conv_p, "p_std": np.array([r["p_std"] for r in rows]) * conv_p}
    save_csv(TARGET, rho, cols, x_name="density", x_unit="1/A^3", units={"u": "K", "u_std": "K", "p": "MPa", "p_std": "MPa"},
             comments=["NIST SRSW LJ MC, T* = 0.85, rc = 3 sigma + long-range corrections, N = 500 (particlejax/data/nist_lj_mc_t085.csv),",
                       f"converted with argon epsilon/k_B = {eps} K, sigma = {sig} A: T = {T_REDUCED * eps:.4f} K, density = rho*/sigma^3,",
                       "u = u* epsilon (K per particle; x 0.0083145 for kJ/mol), p = p* epsilon/sigma^3 (MPa); *_std: NIST's stated uncertainties",
                       f"true: epsilon={eps}, sigma={sig}",
                       f"temperature: T={T_REDUCED * eps:.6g}"])


def select_rows(reduced_densities, wanted) -> list[int]:
    """Rows of the target at the ``wanted`` reduced densities, each one of the target's (to 1e-6) and distinct;
    the nearest row used to be fitted without a word (0.82, not in the target, ran the 0.86 state point)."""
    shipped = np.asarray(reduced_densities, float)
    rows = [np.flatnonzero(np.abs(shipped - d) <= 1e-6) for d in wanted]
    if any(r.size == 0 for r in rows) or len(set(wanted)) != len(wanted):
        raise SystemExit(f"--densities must be distinct reduced densities of the target, "
                         f"{[round(float(d), 6) for d in shipped]}; got {list(wanted)}")
    return [int(r[0]) for r in rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "lj_nist"))
    ap.add_argument("--n", type=int, default=256)
    ap.add_argument("--densities", default="0.78,0.86,0.9", help="reduced NIST densities to fit (rows of the target)")
    ap.add_argument("--samples", type=int, default=100, help="configurations per state point per iteration (every 10 steps)")
    ap.add_argument("--final-repeats", type=int, default=8)
    ap.add_argument("--final-steps", type=int, default=3, help="Gauss-Newton steps from final-repeats x longer evaluations")
    ap.add_argument("--check-gradient", action="store_true", help="fluctuation Jacobian vs secants of independent runs at the truth")
    ap.add_argument("--write-target", action="store_true")
    args = ap.parse_args()
    if args.write_target or not os.path.exists(TARGET):
        write_target()
    t0 = time.perf_counter()
    os.makedirs(args.out, exist_ok=True)
    curves = load_curves(TARGET)
    truth = {"epsilon": cmd.ARGON["epsilon"], "sigma": cmd.ARGON["sigma"]}
    temperature = T_REDUCED * truth["epsilon"]
    wanted = [float(d) for d in args.densities.split(",")]
    rho_all = curves["u"].x
    sel = select_rows(rho_all * truth["sigma"] ** 3, wanted)
    conv_p = 1.0 / cmd.PRESSURE_MPA_PER_K_A3  # MPa -> K/A^3
    target = np.stack([curves["u"].y[sel], curves["p"].y[sel] * conv_p], -1)
    target_std = np.stack([curves["u_std"].y[sel], curves["p_std"].y[sel] * conv_p], -1)
    points = [cmd.StatePoint(temperature, float(rho_all[i])) for i in sel]
    system = cmd.LJSystem(args.n, r_cut=3.0 * truth["sigma"], mass=truth["epsilon"] / truth["sigma"] ** 2)
    initial = {"epsilon": 0.5 * truth["epsilon"], "sigma": 1.5 * truth["sigma"]}
    print(f"target: {os.path.relpath(TARGET)} (NIST T* = 0.85 -> T = {temperature:.2f} K), densities* {wanted}")
    print(f"model: N = {args.n}, r_cut = {system.r_cut:.4g} A (fixed), Langevin dt = {system.dt_reduced} sigma sqrt(m/eps), "
          f"{args.samples} samples x 10 steps per point and iteration")
    res = cmd.gauss_newton_ensemble(system, points, target, initial, target_std=target_std, iterations=20, n_samples=args.samples,
                                    every=10, final_repeats=args.final_repeats, final_steps=args.final_steps,
                                    tol=0.003, seed=1)
    names = list(cmd.NAMES)
    theta = [res.values[k] for k in names]
    unc = laplace_from_jacobian(names, theta, res.residual, res.jacobian, sigma=1.0)
    table = parameter_table(names, res.values, truth=truth, initial=initial, std_errors=unc.std_errors,
                            units={"epsilon": "K", "sigma": "A"})
    print(table)
    chi2 = float(res.residual @ res.residual)
    print(f"chi^2 = {chi2:.3g} for {res.residual.size} residuals (z-scores: NIST and MD errors combined); correlation(eps, sigma) = "
          f"{unc.correlation[0, 1]:+.3f}; {res.samples_drawn} configurations sampled; {time.perf_counter() - t0:.0f} s")
    # identifiability: the same Jacobian restricted to the energies or to the pressures
    ident = {}
    for label, rows in (("energy only", slice(0, None, 2)), ("pressure only", slice(1, None, 2)), ("both", slice(None))):
        jac = res.jacobian[rows]
        h = jac.T @ jac
        cov = np.linalg.pinv(h) * np.outer(theta, theta)
        std = np.sqrt(np.maximum(np.diag(cov), 0))
        corr = cov[0, 1] / (std[0] * std[1]) if std.all() else float("nan")
        ident[label] = {"std_epsilon": float(std[0]), "std_sigma": float(std[1]), "correlation": float(corr),
                        "condition": float(np.linalg.cond(h))}
        print(f"  {label:<14} std(eps) {std[0]:.3g} K  std(sigma) {std[1]:.3g} A  corr {corr:+.3f}  cond(J^T J) {np.linalg.cond(h):.3g}")
    out = {"values": res.values, "std_errors": unc.std_errors, "correlation": unc.correlation.tolist(), "truth": truth,
           "initial": initial, "chi2": chi2, "means": res.means.tolist(), "errors": res.errors.tolist(), "target": target.tolist(),
           "target_std": target_std.tolist(), "densities": [p.density for p in points], "history": {k: v.tolist() for k, v in res.history.items()},
           "identifiability": ident, "n_particles": args.n, "seconds": time.perf_counter() - t0}
    if args.check_gradient:
        out["gradient_check"] = check_gradient(system, points[-1], truth)
    with open(os.path.join(args.out, "history.json"), "w") as fh:
        json.dump(out, fh, indent=1)
    with open(os.path.join(args.out, "parameters.txt"), "w") as fh:
        fh.write(table + f"\nchi^2 = {chi2:.3g} ({res.residual.size} residuals)\n")
    plot(out, os.path.join(args.out, "fit.png"), os.path.join(args.out, "loss.png"))
    print(f"wrote {os.path.relpath(args.out)}/fit.png, loss.png, history.json, parameters.txt ({time.perf_counter() - t0:.0f} s)")


def check_gradient(system, point, theta, h=0.03, repeats=8):
    """d<A>/dlog theta: the fluctuation estimate at theta vs secants (A(theta e^h) - A(theta e^-h)) / 2h of independent runs."""
    import jax.numpy as jnp

    rows = {}

    def run(values, seed):
        smp = cmd.Sampler(system, point, seed=seed)
        samples = np.concatenate([smp.sample(values, 500, 100, 10) for _ in range(repeats)])
        z = np.log([values["epsilon"], values["sigma"]])
        zz = jnp.asarray(z, samples.dtype)
        mean, jac, per = cmd.fluctuation_average(jnp.asarray(samples), smp.edge, zz, system, point.temperature)
        jac_err = cmd.fluctuation_jacobian_error(jnp.asarray(samples), smp.edge, zz, system, point.temperature)
        return np.asarray(mean, float), np.asarray(jac, float), cmd.block_error(np.asarray(per)), jac_err

    mean0, jac0, err0, jac_err0 = run(theta, 7)
    for i, name in enumerate(cmd.NAMES):
        plus, _, ep, _ = run(dict(theta, **{name: theta[name] * math.exp(h)}), 11 + i)
        minus, _, em, _ = run(dict(theta, **{name: theta[name] * math.exp(-h)}), 21 + i)
        secant = (plus - minus) / (2 * h)
        secant_err = np.sqrt(ep**2 + em**2) / (2 * h)
        for j, obs in enumerate(("u", "p")):
            rows[f"d{obs}/dlog_{name}"] = {"fluctuation": float(jac0[j, i]), "fluctuation_std": float(jac_err0[j, i]),
                                           "secant": float(secant[j]), "secant_std": float(secant_err[j])}
            print(f"  d<{obs}>/dlog {name:<7}: fluctuation {jac0[j, i]:+.4g} +- {jac_err0[j, i]:.2g}   "
                  f"secant(+-{h}) {secant[j]:+.4g} +- {secant_err[j]:.2g}")
    return rows


def plot(out, fit_path, loss_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rho = np.asarray(out["densities"])
    tgt, tstd = np.asarray(out["target"]), np.asarray(out["target_std"])
    means, errs = np.asarray(out["means"]), np.asarray(out["errors"])
    mpa = cmd.PRESSURE_MPA_PER_K_A3
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for j, (label, conv) in enumerate((("u [K per particle]", 1.0), ("p [MPa]", mpa))):
        axes[j].errorbar(rho, tgt[:, j] * conv, yerr=tstd[:, j] * conv, fmt="ko", ms=4, label="NIST (argon units)")
        axes[j].errorbar(rho, means[:, j] * conv, yerr=errs[:, j] * conv, fmt="s", color="tab:red", ms=4, mfc="none",
                         label="MD at calibrated (last sampled)")
        axes[j].set_xlabel("density [1/A^3]")
        axes[j].set_ylabel(label)
        axes[j].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(fit_path, dpi=110)
    plt.close(fig)
    hist = out["history"]
    params = np.asarray(hist["params"])
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
    axes[0].semilogy(hist["loss"], "o-")
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("chi^2 (sum of squared z-scores)")
    for i, name in enumerate(cmd.NAMES):
        axes[1 + i].plot(params[:, i], "o-")
        axes[1 + i].axhline(out["truth"][name], color="k", ls="--", lw=1, label="argon (conversion)")
        axes[1 + i].set_xlabel("iteration")
        axes[1 + i].set_title(name)
        axes[1 + i].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(loss_path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
