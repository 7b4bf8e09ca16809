"""Equilibrate a Lennard-Jones liquid (Langevin NVT), then measure g(r) and the pressure.

    python examples/lj_liquid.py [--out lj_liquid.png] [--steps 4000]
"""

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from particlejax import md
from particlejax.core.runner import run


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="lj_liquid.png")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--density", type=float, default=0.8442)
    ap.add_argument("--kT", type=float, default=0.85)
    args = ap.parse_args()
    cut = md.Cutoff(3.0, "truncate", tail_correction=True)
    params = md.MDParams.create(md.LennardJones.create(), dt=0.005, cutoff=cut, integrator="langevin", kT=args.kT, gamma=1.0)
    pos, box = md.fcc_lattice(5, args.density)  # 500 atoms
    state = md.init(pos, box, params, kT=args.kT, skin=0.4, capacity_multiplier=1.5)
    eq = run(md.step, state, params, args.steps, save_every=100)
    prod = run(md.step, eq.state, params, args.steps, save_every=50)
    r, g = md.radial_distribution(prod.frames["position"][::4], box, r_max=0.5 * box[0] - 1e-6, n_bins=120)
    T = prod.frames["observables/temperature"].mean()
    # the saved observables include the cut-off's tail corrections (the state was built with tail_correction=True)
    P = prod.frames["observables/pressure"].mean()
    U = prod.frames["observables/potential_energy"].mean() / len(pos)
    print(f"rho*={args.density} T*={T:.3f} (target {args.kT}) P*={P:.4f} U/N={U:.4f} (tail-corrected)")
    plt.plot(r, g)
    plt.xlabel("r / sigma")
    plt.ylabel("g(r)")
    plt.title(f"LJ liquid rho*={args.density}, T*={T:.2f}, P*={P:.3f}")
    plt.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
