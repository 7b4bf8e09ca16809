"""particlejax: differentiable particle simulation in JAX (DEM, SPH, LBM, MD).

Methods live in their own subpackages (``particlejax.dem``, ``.sph``, ``.lbm``,
``.md``); the shared engine (runner, neighbour lists, integrators, I/O,
validation) lives in ``particlejax.core``; calibration and sweeps in
``particlejax.calibrate``.  Subpackages are imported on demand so that
``import particlejax`` stays cheap.
"""

__version__ = "0.1.0"

_SUBPACKAGES = ("bench", "calibrate", "cli", "core", "dem", "lbm", "md", "sph")


def __getattr__(name: str):
    """``particlejax.core`` etc. after a plain ``import particlejax`` (the docs write
    ``particlejax.core.precision("float64")``, which raised AttributeError until some subpackage was imported)."""
    if name in _SUBPACKAGES:
        import importlib

        return importlib.import_module(f"particlejax.{name}")
    raise AttributeError(f"module 'particlejax' has no attribute {name!r}")
