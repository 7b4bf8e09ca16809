"""Hand-written fused SPH particle pass (C++, XLA FFI) behind ``sph.step`` with ``backend="native"``.

Why: the XLA step runs the density, wall and force passes as separate loops over ``(N, K)`` gathered
neighbour arrays (positions, velocities, densities, pressures, masses of every neighbour), each written to
and read back from memory; on a CPU those gathers and the intermediate ``(N, K)`` arrays, not the
arithmetic, set the time (docs/sph.md, "Speed").  This kernel walks the neighbour table once per pass,
row by row, with everything a pair needs in registers.

What it does (the same maths as :func:`particlejax.sph.model._fluid_pass_xla`): summation or continuity
density, δ-SPH diffusion, Tait or linear EOS, Adami walls (free- and no-slip), Monaghan artificial
viscosity, Morris laminar viscosity, gravity, damping; periodic axes; 1D/2D/3D; float32 and float64.  What
it does not: the polytropic EOS, XSPH, the transport-velocity formulation, self-gravity and the toy-star
confinement -- ``backend="auto"`` runs those scenes on the XLA step, ``"native"`` refuses them
(:func:`unsupported`).  The neighbour list, the time-step limits and the kick/drift stay in XLA.

Build: on first use (never at import) ``g++ -O3 -march=native -fopenmp`` builds ``_native/sph_pass.cc``
against the FFI headers shipped in jaxlib into a per-user cache (``$PARTICLEJAX_CACHE`` or
``$XDG_CACHE_HOME/particlejax`` or ``~/.cache/particlejax``), named by a hash of the source, the flags,
the compiler's version, jaxlib's version and the CPU (the pattern of :mod:`particlejax.lbm.native`).
Threads: OpenMP over particles, as many as the process's CPU affinity (``taskset``) or
``OMP_NUM_THREADS`` allows, one per 2000 particles at most; they sleep at barriers
(``OMP_WAIT_POLICY=PASSIVE`` unless set).

Differentiation: the pass is a ``jax.custom_vjp`` whose backward pass is ``jax.vjp`` of the XLA pass (the
same maths, so gradients are those of the XLA step, to round-off); forward mode (``jax.jvp``) is not
available through it -- use ``backend="xla"`` for that.  vmap runs the kernel once per batch member.
"""

from __future__ import annotations

import os
import threading
import warnings
from functools import lru_cache
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import native_build
from particlejax.core.native_build import NativeBuildError  # noqa: F401  (re-exported: tests and callers catch it here)

SOURCE = Path(__file__).with_name("_native") / "sph_pass.cc"
COMPILER = os.environ.get("CXX", "g++")  # module attribute: tests monkeypatch it to simulate a missing compiler
FLAGS = ("-O3", "-march=native", "-fopenmp", "-shared", "-fPIC", "-std=c++17", "-fno-math-errno")
TARGETS = {"float32": "particlejax_sph_pass_f32", "float64": "particlejax_sph_pass_f64"}
_SYMBOLS = {"float32": "PjxSphPassF32", "float64": "PjxSphPassF64"}
BACKENDS = ("xla", "native", "auto")
_KERNEL_CODE = {"gaussian": 0, "cubic_spline": 1, "wendland": 2}


_lock = threading.Lock()
_state: dict = {"lib": None, "error": None, "warned": False}


def cache_dir() -> Path:
    return native_build.cache_dir()


def build(force: bool = False) -> Path:
    """Compile the kernel into the cache (if not there yet) and return the library path."""
    return native_build.build_library("sph_pass", SOURCE, FLAGS, COMPILER, "SPH", force=force, remedy="")


def load():
    """Build (if needed), load and register the kernel once per process; raises :class:`NativeBuildError`."""
    return native_build.load_library(_state, _lock, build, TARGETS, _SYMBOLS, "SPH")


def available() -> bool:
    try:
        load()
        return True
    except NativeBuildError:
        return False


def _reset_for_tests() -> None:
    with _lock:
        _state["error"] = None
        _state["warned"] = False


def unsupported(cfg) -> list[str]:
    """Features of this scene configuration the kernel does not implement (empty: it can run it)."""
    out = []
    if cfg.eos == "polytropic":
        out.append("the polytropic EOS")
    if cfg.xsph:
        out.append("XSPH")
    if cfg.transport_velocity:
        out.append("the transport-velocity formulation")
    if cfg.self_gravity:
        out.append("self-gravity")
    if cfg.confinement:
        out.append("the toy-star confinement force")
    if jax.default_backend() != "cpu":
        out.append(f"platform {jax.default_backend()} (the kernel is CPU only)")
    return out


def resolve(backend: str, cfg) -> str:
    """``"xla"`` or ``"native"`` for ``Scene.build(backend=...)``: "native" refuses what the kernel lacks
    (ParameterError) or cannot build (NativeBuildError); "auto" falls back to the XLA step (one warning per
    process if the build failed)."""
    from particlejax.core import ParameterError

    if backend not in BACKENDS:
        raise ParameterError(f"backend must be one of {BACKENDS}; got {backend!r}")
    if backend == "xla":
        return "xla"
    missing = unsupported(cfg)
    if backend == "native":
        if missing:
            raise ParameterError("backend='native' (the fused C++ SPH pass) does not support: " + ", ".join(missing)
                                 + "; use backend='auto' (falls back to the XLA step) or backend='xla'")
        load()
        return "native"
    if missing:
        return "xla"
    try:
        load()
        return "native"
    except NativeBuildError as exc:
        if not _state["warned"]:
            _state["warned"] = True
            warnings.warn(f"particlejax.sph: backend='auto' runs the XLA step because the native kernel is unavailable: {exc}",
                          RuntimeWarning, stacklevel=3)
        return "xla"


def _param_vector(params, cfg, dt, dtype):
    k = cfg.kernel
    box = cfg.box if cfg.box else (1.0,) * cfg.dim
    scalars = [dt, params.sound_speed, params.reference_density, params.alpha, params.viscosity, params.delta,
               params.background_pressure, params.damping]
    consts = [cfg.gamma, cfg.h, cfg.cutoff**2, 0.01 * cfg.h**2, k.sigma / cfg.h**cfg.dim, k.sigma / cfg.h ** (cfg.dim + 1)]
    parts = [jnp.reshape(jnp.asarray(s, dtype), (1,)) for s in scalars]
    parts.append(jnp.asarray(np.array(consts), dtype))
    parts.append(jnp.reshape(jnp.asarray(params.gravity, dtype), (cfg.dim,)))
    parts.append(jnp.asarray(np.array(box, float), dtype))
    return jnp.concatenate(parts)


def _flags(cfg) -> int:
    f = 0
    f |= 1 if cfg.artificial_viscosity else 0
    f |= 2 if cfg.laminar_viscosity else 0
    f |= 4 if cfg.delta_sph else 0
    f |= 8 if cfg.gravity else 0
    f |= 16 if cfg.wall == "no_slip" else 0
    f |= 32 if cfg.damping else 0
    f |= 64 if cfg.wall_pressure_floor else 0
    return f


def _ffi(x, v, rho_old, kernel_sum_old, mass, idx, pvec, cfg):
    dtype = x.dtype
    name = TARGETS[str(jnp.dtype(dtype))]
    n, nf, dim = cfg.n_total, cfg.n_fluid, cfg.dim
    shapes = (jax.ShapeDtypeStruct((n,), dtype), jax.ShapeDtypeStruct((n,), dtype),
              jax.ShapeDtypeStruct((nf, dim), dtype), jax.ShapeDtypeStruct((nf,), dtype),
              jax.ShapeDtypeStruct(kernel_sum_old.shape, dtype))
    call = jax.ffi.ffi_call(name, shapes, vmap_method="sequential")
    periodic = sum(1 << i for i, p in enumerate(cfg.periodic) if p)
    return call(x, v, rho_old, kernel_sum_old, mass, idx.astype(jnp.int32), pvec, n_fluid=np.int64(nf), kernel=np.int64(_KERNEL_CODE[cfg.kernel.name]),
                density=np.int64(0 if cfg.density == "summation" else 1), eos=np.int64(0 if cfg.eos == "tait" else 1),
                flags=np.int64(_flags(cfg)), periodic=np.int64(periodic))


@lru_cache(maxsize=None)
def _pass_fn(cfg):
    from particlejax.sph import model

    @jax.custom_vjp
    def run(x, v, rho_old, p_old, kernel_sum_old, mass, idx, dt, params):
        pvec = _param_vector(params, cfg, dt, x.dtype)
        rho, p, acc, closest, kernel_sum = _ffi(x, v, rho_old, kernel_sum_old, mass, idx, pvec, cfg)
        return rho, p, acc, jnp.zeros_like(acc), closest, kernel_sum

    def fwd(x, v, rho_old, p_old, kernel_sum_old, mass, idx, dt, params):
        args = (x, v, rho_old, p_old, kernel_sum_old, mass, idx, dt, params)
        return run(*args), args

    def bwd(res, ct):
        x, v, rho_old, p_old, kernel_sum_old, mass, idx, dt, params = res

        def ref(x, v, rho_old, p_old, kernel_sum_old, mass, dt, params):
            return model._fluid_pass_xla(x, v, rho_old, p_old, kernel_sum_old, mass, idx, dt, params, cfg)

        _, vjp = jax.vjp(ref, x, v, rho_old, p_old, kernel_sum_old, mass, dt, params)
        g = vjp(ct)
        return (*g[:6], None, *g[6:])

    run.defvjp(fwd, bwd)
    return run


def fluid_pass(x, v, rho_old, p_old, kernel_sum_old, mass, idx, dt, params, cfg):
    """Native counterpart of ``model._fluid_pass_xla``: (rho, p, acc_fluid, correction_fluid, closest_wall, kernel_sum)."""
    return _pass_fn(cfg)(x, v, rho_old, p_old, kernel_sum_old, mass, idx, dt, params)
