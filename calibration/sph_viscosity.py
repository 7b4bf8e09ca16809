"""Calibrate the SPH (Morris) viscosity from start-up Poiseuille profiles (Morris, Fox & Zhu 1997).

    python calibration/sph_viscosity.py [--out calibration/results/sph_viscosity] [--particles 10] [--method lm|lbfgs|adam]

Target: calibration/targets/sph_channel.csv -- v_x(y) between plates 1 m apart (nu = 0.1 m^2/s,
body force 0.8 m/s^2, i.e. v_max = 1 m/s) at t = 0.25, 0.5, 1 s from the series solution (eq. 22)
plus 2e-3 m/s Gaussian noise (calibration/make_fluid_targets.py).  The model is the SPH verification
channel (particlejax.sph.cases.poiseuille) with 10 particles across by default; the gap between the
calibrated and the true viscosity is then the model's resolution error (docs/calibration.md).
Writes fit.png, loss.png, history.h5 and parameters.txt.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from profile_fit import fit_profiles  # noqa: E402

from particlejax.calibrate import fluids  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
TIMES = (0.25, 0.5, 1.0)

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=None)
    ap.add_argument("--particles", type=int, default=10)
    ap.add_argument("--method", default="lm", choices=("lm", "lbfgs", "adam"),
                    help="lm: Levenberg-Marquardt (default: ~1 min); lbfgs: optax L-BFGS (~7 min on a loaded 2-core machine)")
    args = ap.parse_args()
    out = args.out or os.path.join(HERE, "results", "sph_viscosity" + ("" if args.particles == 10 else f"_{args.particles}"))
    model = fluids.sph_channel(args.particles, times=TIMES)
    fit_profiles(model, os.path.join(HERE, "targets", "sph_channel.csv"), out, method=args.method,
                 title=f"SPH channel start-up ({args.particles} particles across): viscosity")
