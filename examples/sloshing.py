"""First sloshing mode of a 2D tank (L = 1 m, water depth h = 0.5 m), started from a tilted surface
η = a cos(πx/L) at rest; the period is compared with linear theory ω² = g k tanh(k h), k = π/L.

Left: the particles at four times (colour: pressure), with the linear-theory surface h + a cos(kx) cos(ωt).
Right: the fluid's horizontal centre of mass against time, the least-squares damped cosine and the
linear-theory cosine.  Same scene as ``particlejax verify sph`` case ``sloshing``.

    python examples/sloshing.py [--particles-per-depth 20] [--periods 3] [--out sloshing.png]
"""

import argparse
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from particlejax.sph.verification import sloshing_run

ap = argparse.ArgumentParser()
ap.add_argument("--particles-per-depth", type=int, default=20)
ap.add_argument("--periods", type=float, default=3.0)
ap.add_argument("--amplitude", type=float, default=0.05, help="a / h")
ap.add_argument("--out", default="sloshing.png")
args = ap.parse_args()

L, h = 1.0, 0.5
t, xc, measured, fit, period, res = sloshing_run(args.particles_per_depth, args.periods, amplitude=args.amplitude)
a = args.amplitude * h
k, w = math.pi / L, 2 * math.pi / period
pos, prs = res.frames["position"], res.frames["pressure"]

fig = plt.figure(figsize=(13, 5))
grid = fig.add_gridspec(2, 3)
xs = np.linspace(0, L, 200)
for i, frac in enumerate((0.0, 0.25, 0.5, 0.75)):
    j = int(np.argmin(np.abs(t - frac * period)))
    ax = fig.add_subplot(grid[i // 2, i % 2])
    ax.scatter(pos[j][:, 0], pos[j][:, 1], s=2, c=prs[j], cmap="viridis")
    ax.plot(xs, h + a * np.cos(k * xs) * math.cos(w * t[j]), "r-", lw=0.8)
    ax.set_xlim(-0.02, L + 0.02)
    ax.set_ylim(0, 0.62)
    ax.set_aspect("equal")
    ax.set_title(f"t = {t[j]:.3f} s ≈ {frac:g} T", fontsize=9)
ax = fig.add_subplot(grid[:, 2])
ax.plot(t, xc * 1e3, "b-", label="SPH")
A, wf, ph, g, c = fit
ax.plot(t, 1e3 * (A * np.exp(-g * t) * np.cos(wf * t + ph) + c), "k:", label=f"fit: T = {measured:.4f} s")
ax.plot(t, 1e3 * xc[0] * np.cos(w * t), "r--", lw=0.8, label=f"linear theory: T = {period:.4f} s")
ax.set_xlabel("t [s]")
ax.set_ylabel("x_cm - L/2 [mm]")
ax.legend(fontsize=8)
ax.set_title(f"period error {measured / period - 1:+.2%}")
fig.tight_layout()
fig.savefig(args.out, dpi=110)
print(f"{res.state.config.n_fluid} fluid particles; period {measured:.4f} s vs linear theory {period:.4f} s "
      f"({measured / period - 1:+.2%}); damping rate {g:.3f}/s; wrote {args.out}")
