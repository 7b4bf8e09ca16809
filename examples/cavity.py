"""Lid-driven cavity at Re = 100 (D2Q9, TRT), compared with Ghia, Ghia & Shin (1982) (another ``--re``: no comparison).

    python examples/cavity.py [--n 128] [--lid-times 20] [--out output/lbm]

Writes cavity.h5 + cavity.xdmf (open the .xdmf in ParaView), cavity.png
(speed contour + streamlines) and cavity_centrelines.png (u, v against Ghia).
"""

import argparse
import os

import numpy as np

from particlejax import lbm
from particlejax.lbm import flows
from particlejax.lbm.io import GridWriter, plot_flow


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=128, help="fluid nodes per side")
    ap.add_argument("--re", type=float, default=100.0)
    ap.add_argument("--lid", type=float, default=0.1, help="lid speed, lattice units (Ma = lid * sqrt 3)")
    ap.add_argument("--lid-times", type=int, default=20, help="run length in lid traversal times n / lid")
    ap.add_argument("--out", default="output/lbm")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)

    state, params = flows.cavity(args.n, args.re, args.lid, collision="trt")
    print(f"cavity {args.n}^2, Re {args.re:g}: tau = {float(params.tau):.4f}, Ma = {args.lid * np.sqrt(3):.3f}")
    steps_per_frame = int(args.n / args.lid)
    n_steps = args.lid_times * steps_per_frame
    with GridWriter(os.path.join(args.out, "cavity.h5"), geometry=state.geometry) as out:
        result = lbm.run(state, params, n_steps, save_every=steps_per_frame, output=out)
    print(f"{n_steps} steps in {result.wall_time:.1f} s, of which {result.compile_time:.1f} s in the first chunk (compilation)")
    ghia = args.re == 100.0  # the only Reynolds number of the shipped table
    if ghia:
        eu, ev = flows.cavity_error_vs_ghia(result.state, params)
        print(f"max |u - u_Ghia| / U = {eu:.4f}, max |v - v_Ghia| / U = {ev:.4f}  (Ghia et al. 1982, Table I-II)")
    else:
        print(f"no Ghia et al. table shipped for Re = {args.re:g} (only Re = 100): centrelines plotted without it")

    rho, u = lbm.macroscopic(result.state, params)
    plot_flow(rho, u, os.path.join(args.out, "cavity.png"), solid=state.geometry.solid, title=f"lid-driven cavity, Re = {args.re:g}")

    import matplotlib.pyplot as plt

    ref = flows.ghia_re100()
    y, uc, x, vc = flows.cavity_centrelines(result.state, params)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 4))
    a.plot(uc, y, label="particlejax LBM")
    if ghia:
        a.plot(ref["u"], ref["y"], "o", label="Ghia et al. 1982")
    a.set_xlabel("u / U at x = 0.5")
    a.set_ylabel("y")
    b.plot(x, vc)
    if ghia:
        b.plot(ref["x"], ref["v"], "o")
    b.set_xlabel("x")
    b.set_ylabel("v / U at y = 0.5")
    a.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "cavity_centrelines.png"), dpi=110)
    print(f"wrote {args.out}/cavity.h5, cavity.xdmf, cavity.png, cavity_centrelines.png")


if __name__ == "__main__":
    main()
