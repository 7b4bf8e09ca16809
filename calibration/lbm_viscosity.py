"""Calibrate the LBM relaxation time (through the viscosity, log transform) and the driving pressure
gradient of a D2Q9 channel from start-up velocity profiles.

    python calibration/lbm_viscosity.py [--out calibration/results/lbm_viscosity] [--method lbfgs|lm|adam]

Target: calibration/targets/lbm_channel.csv -- u_x(y) of a 1 mm water channel (nu = 1e-6 m^2/s,
G = 8 Pa/m) at t = 0.025, 0.05, 0.1, 0.2 s from the start-up Poiseuille series (Morris et al. 1997,
eq. 22) plus 1e-5 m/s Gaussian noise (calibration/make_fluid_targets.py).  The model is a
16-node TRT channel (particlejax.calibrate.fluids.lbm_channel) whose tau = 3 nu dt/dx^2 + 1/2.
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

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=os.path.join(HERE, "results", "lbm_viscosity"))
    ap.add_argument("--method", default="lbfgs", choices=("lbfgs", "lm", "adam"))
    args = ap.parse_args()
    fit_profiles(fluids.lbm_channel(), os.path.join(HERE, "targets", "lbm_channel.csv"), args.out, method=args.method,
                 title="D2Q9 channel start-up: viscosity and pressure gradient")
