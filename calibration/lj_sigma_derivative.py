"""Is the fluctuation sigma derivative of <u>, <p> biased or only noisy?  Error bars on both sides.

    python calibration/lj_sigma_derivative.py [N] [RUNS] [N_EQUILIBRATE]     (defaults 108 6 500; ~2 min)
    python calibration/lj_sigma_derivative.py 256 4 500                      (~11 min on a loaded core)

RUNS independent fluctuation estimates (4 x 100 samples each) at the argon truth, rho* = 0.86, T* = 0.85,
against secants of RUNS independent runs at theta e^{+-h} (h = 0.01, 0.02); the fluctuation Jacobian of
two runs recomputed in float64 on the same samples.  r_c = 2.5 sigma for N = 108, 3 sigma otherwise.
Writes calibration/results/lj_sigma_derivative_<N>.json.  Results: docs/calibration.md (MD section).
"""
import argparse
import os
import math, time, json


def _at_least(low):
    def parse(text):
        value = int(text)
        if value < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {value}")
        return value
    return parse


cli = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
# the library checks the rest: N = 4 k^3 (an fcc start) and a box of at least 2 r_cut
cli.add_argument("N", nargs="?", type=_at_least(1), default=108, help="atoms, 4 k^3 (default 108)")
# the standard errors over runs need two runs at least
cli.add_argument("RUNS", nargs="?", type=_at_least(2), default=6, help="independent runs per estimate (>= 2; default 6)")
cli.add_argument("N_EQUILIBRATE", nargs="?", type=_at_least(0), default=500, help="equilibration steps per run (default 500)")
args = cli.parse_args()

import numpy as np, jax.numpy as jnp
from particlejax.calibrate import md as cmd
from particlejax.core import precision

EPS, SIG = cmd.ARGON["epsilon"], cmd.ARGON["sigma"]
N, RUNS, NEQ = args.N, args.RUNS, args.N_EQUILIBRATE
rc = 2.5 if N == 108 else 3.0
system = cmd.LJSystem(N, r_cut=rc * SIG, mass=EPS / SIG**2)
point = cmd.StatePoint(0.85 * EPS, 0.86 / SIG**3)
theta = {"epsilon": EPS, "sigma": SIG}
REPEATS, NS = 4, 100
t0 = time.time()

def run(values, seed):
    smp = cmd.Sampler(system, point, seed=seed)
    samples = np.concatenate([smp.sample(values, NEQ, NS, 10) for _ in range(REPEATS)])
    z = np.log([values["epsilon"], values["sigma"]])
    mean, jac, per = cmd.fluctuation_average(jnp.asarray(samples), smp.edge, jnp.asarray(z, samples.dtype), system, point.temperature)
    return samples, smp.edge, np.asarray(mean, float), np.asarray(jac, float)

fl, fl64, means0 = [], [], []
for r in range(RUNS):
    samples, edge, mean, jac = run(theta, 100 + r)
    fl.append(jac); means0.append(mean)
    if r < 2:
        with precision("float64"):
            m64, j64, _ = cmd.fluctuation_average(jnp.asarray(samples, jnp.float64), edge, jnp.log(jnp.asarray([EPS, SIG], jnp.float64)), system, point.temperature)
            fl64.append(np.asarray(j64))
fl = np.array(fl)
print(f"N={N}, {RUNS} runs x {REPEATS*NS} samples, n_eq={NEQ}  ({time.time()-t0:.0f} s)")
print("fluctuation d<u,p>/dlog(eps,sigma): mean over runs\n", fl.mean(0), "\n s.e. over runs\n", fl.std(0, ddof=1) / math.sqrt(RUNS))
for a, b in zip(fl[:2], fl64):
    print("float32 vs float64 on the same samples: max rel diff", np.max(np.abs(a - b) / np.abs(b)))
out = {"N": N, "runs": RUNS, "samples_per_run": REPEATS * NS, "n_equilibrate": NEQ, "fluct_mean": fl.mean(0).tolist(),
       "fluct_se": (fl.std(0, ddof=1) / math.sqrt(RUNS)).tolist(), "f32_vs_f64": [float(np.max(np.abs(a - b) / np.abs(b))) for a, b in zip(fl[:2], fl64)]}
for h in (0.01, 0.02):
    for i, name in enumerate(cmd.NAMES):
        plus = np.array([run(dict(theta, **{name: theta[name] * math.exp(h)}), 200 + 10 * i + r)[2] for r in range(RUNS)])
        minus = np.array([run(dict(theta, **{name: theta[name] * math.exp(-h)}), 300 + 10 * i + r)[2] for r in range(RUNS)])
        sec = (plus - minus) / (2 * h)
        se = np.sqrt(plus.var(0, ddof=1) / RUNS + minus.var(0, ddof=1) / RUNS) / (2 * h)
        sm = sec.mean(0)
        for j, obs in enumerate("up"):
            f, fse = fl.mean(0)[j, i], fl.std(0, ddof=1)[j, i] / math.sqrt(RUNS)
            z = (f - sm[j]) / math.hypot(fse, se[j])
            print(f"h={h}: d<{obs}>/dlog {name:7s} fluct {f:+9.4g} +- {fse:.2g}   secant {sm[j]:+9.4g} +- {se[j]:.2g}   diff {z:+.1f} sigma ({time.time()-t0:.0f} s)", flush=True)
            out[f"h{h}_d{obs}_dlog_{name}"] = {"fluctuation": float(f), "fluctuation_se": float(fse), "secant": float(sm[j]), "secant_se": float(se[j]), "z": float(z)}
path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"lj_sigma_derivative_{N}.json")
os.makedirs(os.path.dirname(path), exist_ok=True)
with open(path, "w") as fh:
    json.dump(out, fh, indent=1)
print("wrote", path)
