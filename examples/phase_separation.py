"""Phase separation of two immiscible fluids (two-component Shan-Chen), as in the seed's fig. 4.3.

    python examples/phase_separation.py [--n 128] [--steps 6000] [--coupling 2.5] [--out output/lbm]

Starts from a random mixture (each node mostly fluid A or mostly fluid B) in a
periodic box; the repulsive interaction F_A = -G rho_A sum_i w_i rho_B(x + e_i) e_i
(Shan & Chen 1993) drives demixing into domains that coarsen over time.
Writes phase_separation.png (fluid A density at four times) and .h5/.xdmf.
"""

import argparse
import os

import numpy as np

from particlejax import lbm
from particlejax.lbm.io import GridWriter


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=128)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--coupling", type=float, default=2.5, help="Shan-Chen G between the components; demixing needs G > 2 / (total density) (spinodal of p = rho/3 + G rho_A rho_B / 3)")
    ap.add_argument("--out", default="output/lbm")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    rng = np.random.default_rng(1)
    a_rich = rng.random((args.n, args.n)) < 0.5
    rho_a = np.where(a_rich, 1.0, 0.06) + 0.01 * rng.random((args.n, args.n))
    rho_b = np.where(a_rich, 0.06, 1.0) + 0.01 * rng.random((args.n, args.n))
    geo = lbm.make_geometry((args.n, args.n))
    params = lbm.make_params(1.0, sc_coupling=args.coupling)
    # with params, init takes F/2 off the populations' momentum so that the Guo velocity (j + F/2)/rho
    # starts at rest: the random mixture's Shan-Chen forces would otherwise start it at Ma ~ 0.4
    state = lbm.init(geo, rho_a, density_2=rho_b, shan_chen="two", params=params)
    save = args.steps // 4
    with GridWriter(os.path.join(args.out, "phase_separation.h5"), geometry=geo) as out:
        result = lbm.run(state, params, 4 * save, save_every=save, output=out)
    dens = result.frames["density"]
    print(f"{4 * save} steps in {result.wall_time:.1f} s; fluid A density range at the end {dens[-1].min():.3f} .. {dens[-1].max():.3f}")
    total_a = dens.reshape(len(dens), -1).sum(1)
    print(f"mass of fluid A conserved: relative drift {abs(total_a[-1] / total_a[0] - 1):.2e}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(14, 3.8))
    for ax, k in zip(axes, (1, 2, 3, 4)):
        im = ax.imshow(dens[k], origin="lower", cmap="coolwarm", vmin=0, vmax=1.05)
        ax.set_title(f"step {result.steps[k]}")
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(im, ax=axes, label="density of fluid A", shrink=0.8)
    fig.savefig(os.path.join(args.out, "phase_separation.png"), dpi=100, bbox_inches="tight")
    print(f"wrote {args.out}/phase_separation.png, phase_separation.h5, phase_separation.xdmf")


if __name__ == "__main__":
    main()
