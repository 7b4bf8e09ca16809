"""Regenerate the shipped fluid targets: start-up Poiseuille profiles (Morris, Fox & Zhu 1997, eq. 22)
at known viscosity and driving, plus seeded Gaussian noise.

    python calibration/make_fluid_targets.py

The profiles are the analytic series, not a simulation: the calibrations then measure how well each
model (and its resolution) recovers the physical viscosity.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from particlejax.calibrate.fluids import curve_name, startup_poiseuille
from particlejax.calibrate.targets import save_csv

HERE = os.path.dirname(os.path.abspath(__file__))


def write(path, y, times, width, pressure_gradient, viscosity, density, noise, rng, what):
    cols = {curve_name(t): startup_poiseuille(y, t, width, pressure_gradient, viscosity, density) + noise * rng.normal(size=y.shape)
            for t in times}
    save_csv(path, y, cols, x_name="y", x_unit="m", units={k: "m/s" for k in cols},
             comments=[f"synthetic: {what}; start-up plane Poiseuille series (Morris, Fox & Zhu 1997, eq. 22), "
                       f"walls at y = 0 and {width:g} m, fluid at rest at t = 0, columns u_<t>s = u_x(y) at time t",
                       f"true: viscosity={viscosity:g}, pressure_gradient={pressure_gradient:g}",
                       f"fluid: density={density:g} kg/m3 (pressure_gradient in Pa/m is the driving force per unit volume)",
                       f"noise: Gaussian, sigma = {noise:g} m/s on every velocity"])


def main() -> None:
    rng = np.random.default_rng(2026)
    # LBM: 1 mm water channel, 16 points at the lattice node positions (j + 1/2) H / 16
    width = 1e-3
    y = (np.arange(16) + 0.5) * width / 16
    write(os.path.join(HERE, "targets", "lbm_channel.csv"), y, (0.025, 0.05, 0.1, 0.2), width, 8.0, 1e-6, 1000.0, 1e-5, rng,
          "water-like channel, H = 1 mm, nu = 1e-6 m2/s, G = 8 Pa/m (u_max = 1 mm/s)")
    # SPH: the verification channel's units (H = 1 m, rho = 1, nu = 0.1, body force 0.8 m/s2, v_max = 1 m/s), 10 rows
    width = 1.0
    y = (np.arange(10) + 0.5) * width / 10
    write(os.path.join(HERE, "targets", "sph_channel.csv"), y, (0.25, 0.5, 1.0), width, 0.8, 0.1, 1.0, 2e-3, rng,
          "SPH verification channel units, H = 1 m, rho = 1 kg/m3, nu = 0.1 m2/s, G = 0.8 Pa/m (v_max = 1 m/s)")


if __name__ == "__main__":
    # no options: the parser gives `--help` (which must not overwrite the shipped targets) and refuses typos
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    main()
