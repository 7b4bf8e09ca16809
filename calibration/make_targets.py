"""Regenerate the shipped synthetic targets (known true parameters + Gaussian noise, fixed seed).

    python calibration/make_targets.py
"""

from __future__ import annotations

import argparse
import os

import jax
import numpy as np

from particlejax.calibrate import scenes
from particlejax.calibrate.targets import save_csv

HERE = os.path.dirname(os.path.abspath(__file__))


def main() -> None:
    rng = np.random.default_rng(2024)
    m = scenes.bouncing_sphere()
    z = np.asarray(jax.jit(m.curves)(m.truth)["height"])
    noise = 1e-3
    save_csv(os.path.join(HERE, "targets", "bouncing_sphere.csv"), m.x, {"height": z + noise * rng.normal(size=z.shape)},
             x_name="time", x_unit="s", units={"height": "m"},
             comments=["synthetic: particlejax.calibrate.scenes.bouncing_sphere() (sphere r=0.1 m, rho=1000 kg/m3, dropped from 0.5 m)",
                       "true: " + ", ".join(f"{k}={v:g}" for k, v in m.truth.items()),
                       f"noise: Gaussian, sigma = {noise:g} m on height"])
    m = scenes.compression()
    c = {k: np.asarray(v) for k, v in jax.jit(m.curves)(m.truth).items()}
    noise = 0.05
    save_csv(os.path.join(HERE, "targets", "compression.csv"), m.x,
             {"axial_strain": m.setup["strain"], **{k: v + noise * rng.normal(size=v.shape) for k, v in c.items()}},
             x_name="time", x_unit="s", units={"axial_stress": "N/m", "lateral_stress": "N/m"},
             comments=["synthetic: particlejax.calibrate.scenes.compression() (16 discs, 2D, load to 2% axial strain and unload half)",
                       "true: " + ", ".join(f"{k}={v:g}" for k, v in m.truth.items()),
                       f"noise: Gaussian, sigma = {noise:g} N/m on both stresses"])


if __name__ == "__main__":
    # no options: the parser gives `--help` (which must not overwrite the shipped targets) and refuses typos
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    main()
