"""2D toy star (Monaghan & Price 2006): p = K ρ², a linear restoring force -ν r, equilibrium ρ = ν/(4K)(R² - r²).

A uniform disc of equal-mass particles relaxes under the force, with velocity damping -λ v, to the
parabolic profile; the plot compares the particles' summation density with it.  ν = 1, K = 1/4,
M = π/2 give R = 1 and ρ_c = 1.  Same scene as ``particlejax verify sph`` case ``toy_star``.

    python examples/toy_star.py [--n 40] [--t-end 10] [--out toy_star.png]
"""

import argparse
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from particlejax.core.runner import run
from particlejax.sph import step
from particlejax.sph.cases import toy_star, toy_star_density

ap = argparse.ArgumentParser()
ap.add_argument("--n", type=int, default=40, help="particles across the initial diameter")
ap.add_argument("--t-end", type=float, default=10.0)
ap.add_argument("--out", default="toy_star.png")
args = ap.parse_args()

state, params = toy_star(args.n)
n_steps = int(math.ceil(args.t_end / float(params.dt) / 50)) * 50
res = run(step, state, params, n_steps, save_every=50)
x = res.frames["position"][-1].astype(float)
x = x - x.mean(0)
r = np.linalg.norm(x, axis=1)
rho = res.frames["density"][-1]
rr = np.linspace(0.0, 1.05, 200)
ref, radius = toy_star_density(rr)

fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(13, 4))
x0 = res.frames["position"][0]
ax0.scatter(x0[:, 0], x0[:, 1], s=3, c="0.7", label="t = 0")
sc = ax0.scatter(x[:, 0], x[:, 1], s=4, c=rho, cmap="viridis", label=f"t = {float(res.state.time):.1f}")
ax0.add_patch(plt.Circle((0, 0), radius, fill=False, ls="--", color="k"))
ax0.set_aspect("equal")
ax0.set_title("particles (colour: density), circle: R")
fig.colorbar(sc, ax=ax0)
ax1.plot(r, rho, ".", ms=2, label="SPH (summation density)")
ax1.plot(rr, ref, "k-", label="ν/(4K)(R² - r²)")
ax1.axvline(0.7 * radius, color="grey", ls=":", lw=0.8)
ax1.set_xlabel("r")
ax1.set_ylabel("ρ")
ax1.legend(fontsize=8)
ax1.set_title("density profile at rest (verified inside 0.7 R)")
t = res.frames["observables/time"]
ke = res.frames["observables/kinetic_energy"]
ax2.semilogy(t[1:], ke[1:])
ax2.set_xlabel("t")
ax2.set_ylabel("kinetic energy")
ax2.set_title("relaxation (damping λ = 1)")
fig.tight_layout()
fig.savefig(args.out, dpi=110)
inner = r < 0.2 * radius
print(f"{state.config.n_fluid} particles; density at r < 0.2R {rho[inner].mean():.4g} vs exact "
      f"{toy_star_density(r[inner])[0].mean():.4g}; rms radius {np.sqrt(np.mean(r**2)):.4f} vs R/sqrt(3) = "
      f"{radius / math.sqrt(3):.4f}; wrote {args.out}")
