"""Fused C++ DEM step (XLA FFI) behind ``dem.step`` when ``DEMConfig.backend == "native"``.

Why: the XLA step spends ~300 ns per neighbour slot per step on a CPU (the
(N, M) slot arrays go through a dozen fused loops, each reading and writing
every slot's coordinates); the drop benchmark ran at 3e5 particle-steps/s on
one core against LAMMPS's 1e7.  This kernel does the whole step -- neighbour
rebuild test, cell-list rebuild with the history remap, pair and wall
contacts, leapfrog -- in one call, particle by particle, in registers
(docs/dem_native.md).

What it does: exactly the maths of :func:`particlejax.dem.step.step` (same
state pytree, same neighbour table layout and order, same overflow bits, same
per-slot and wall shear histories, ``predict_velocity``), for 2D discs and 3D
spheres, linear and Hertz-Mindlin contacts, damping "ratio" and
"per_unit_mass", friction with rotation or frictionless, plane walls (moving
with a prescribed velocity), fixed particles, gravity, float32 and float64.
What it does not (refused by :func:`unsupported`, a ParameterError naming
``backend``): periodic boxes, local damping, rolling resistance, bonds, the
bonded membrane, triangle meshes, servo walls, clumps, per-axis fixed particles
(``fixed`` of shape (N, dim)), and neighbour lists not built by
:mod:`particlejax.core.neighbors`.

Build: on first use (never at import) ``g++ -O3 -march=native -fopenmp``
builds ``_native/dem_step.cc`` against jaxlib's FFI headers into the per-user
cache of :func:`particlejax.lbm.native.cache_dir` (``$PARTICLEJAX_CACHE`` ...),
named by a hash of source, flags, compiler version, jaxlib and CPU; loaded with
ctypes and registered once per process.  No compiler: :class:`NativeBuildError`
with the reason.  Threads: OpenMP over particles, one per 1000 particles at
most, as many as the CPU affinity (``taskset``) allows.

Differentiation: the kernel call is a ``jax.custom_vjp``.  When no cotangent is
asked of the radii, masses, inertias, walls or dt (the usual case: gradients
with respect to the contact parameters, the initial positions, velocities,
spins or histories), the backward pass is a second C++ kernel
(``dem_step_vjp``: the step's reverse mode written by hand for both laws, one
thread, recomputing each slot's forward from the step's inputs).  Otherwise --
a gradient with respect to a radius, a mass, a wall or dt -- it is
``jax.vjp`` of the XLA step at the same state.  Both give the XLA
step's gradient (tests/test_dem_native.py); forward mode (``jax.jvp``) is not
available.  vmap runs the kernels once per batch member
(``vmap_method="sequential"``).

Several steps per call: :func:`native_steps` (``dem.step.advance``, which the
runner and ``rollout`` use for each segment of ``save_every`` steps) runs them
in one kernel call and, in reverse mode, one reverse call that walks the
steps' saved records backwards.  The state is bit for bit that of single steps
(the kernel moves the walls between steps as the state update does); this
removes XLA's loop, state update and FFI call per step, which cost about as
much as an 18-sphere step (docs/dem_native.md).
"""

from __future__ import annotations

import ctypes
import dataclasses
import functools
import os
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import CustomVJPPrimal, SymbolicZero
from jax_md import partition

from particlejax.core import clock, native_build
from particlejax.core.native_build import NativeBuildError  # noqa: F401  (re-exported: tests and callers catch it here)
from particlejax.core.runner import scan_steps
from particlejax.core.validation import check_integer

SOURCE = Path(__file__).with_name("_native") / "dem_step.cc"
COMPILER = os.environ.get("CXX", "g++")  # module attribute: tests monkeypatch it to simulate a missing compiler
# -ffp-contract=off: no fused multiply-adds, so the arithmetic rounds like the XLA step's
FLAGS = ("-O3", "-march=native", "-fopenmp", "-shared", "-fPIC", "-std=c++17", "-fno-math-errno", "-ffp-contract=off")
TARGETS = {"float32": "particlejax_dem_step_f32", "float64": "particlejax_dem_step_f64",
           "float32_vjp": "particlejax_dem_step_vjp_f32", "float64_vjp": "particlejax_dem_step_vjp_f64"}
_SYMBOLS = {"float32": "PjxDemStepF32", "float64": "PjxDemStepF64",
            "float32_vjp": "PjxDemStepVjpF32", "float64_vjp": "PjxDemStepVjpF64"}
BACKENDS = ("xla", "native")


_lock = threading.Lock()
_state: dict = {"lib": None, "error": None}


def cache_dir() -> Path:
    return native_build.cache_dir()


def build(force: bool = False) -> Path:
    """Compile the kernel into the cache (if not there yet) and return the library path."""
    return native_build.build_library("dem_step", SOURCE, FLAGS, COMPILER, "DEM", force=force, remedy="; use backend='xla'")


def load():
    """Build (if needed), load and register the kernel once per process; raises :class:`NativeBuildError`."""
    return native_build.load_library(_state, _lock, build, TARGETS, _SYMBOLS, "DEM")


def available() -> bool:
    """True when the kernel is (or can be) built and loaded in this process (builds on first call)."""
    try:
        load()
        return True
    except NativeBuildError:
        return False


def threads(n_particles: int | None = None) -> int:
    """OpenMP threads the kernel may use (for ``n_particles``: one per 1000 particles at most)."""
    lib = load()
    if n_particles is None:
        lib.pjx_dem_max_threads.restype = ctypes.c_int
        return int(lib.pjx_dem_max_threads())
    lib.pjx_dem_threads.restype = ctypes.c_int
    lib.pjx_dem_threads.argtypes = [ctypes.c_int64]
    return int(lib.pjx_dem_threads(int(n_particles)))


def profile(reset: bool = False) -> dict:
    """Wall time spent in the kernel's phases since load (or the last reset), summed over calls (seconds).

    Keys: rebuild_test, rebuild (cell list + table + history remap), forces (pair + wall contacts),
    integration, reverse (the C++ reverse pass, ``dem_step_vjp``), and the counts calls, rebuilds,
    reverse_calls (``calls`` and ``reverse_calls`` count steps: a call of several steps counts each)."""
    lib = load()
    buf = (ctypes.c_int64 * 8)()
    lib.pjx_dem_profile.argtypes = [ctypes.POINTER(ctypes.c_int64), ctypes.c_int]
    lib.pjx_dem_profile(buf, int(bool(reset)))
    keys = ("rebuild_test", "rebuild", "forces", "integration")
    out = {k: buf[i] * 1e-9 for i, k in enumerate(keys)}
    out["calls"], out["rebuilds"] = int(buf[4]), int(buf[5])
    out["reverse"], out["reverse_calls"] = buf[6] * 1e-9, int(buf[7])
    return out


def _reset_for_tests() -> None:
    with _lock:
        _state["error"] = None


# --- what the kernel supports ------------------------------------------------


def unsupported_config(config, *, meshes=False, bonds=False, rolling=False, servo=False, membrane=False,
                       clumps=False, fixed_axes=False) -> list[str]:
    """Features (by the static config and what the scene holds) the kernel does not implement."""
    out = []
    if config.periodic:
        out.append("periodic boxes")
    if config.local_damping:
        out.append("local damping")
    if config.rolling or rolling:
        out.append("rolling resistance")
    if config.contact not in ("linear", "hertz"):
        out.append(f"contact law {config.contact!r}")
    if config.damping not in ("ratio", "per_unit_mass"):
        out.append(f"damping {config.damping!r}")
    if meshes:
        out.append("triangle-mesh walls")
    if bonds:
        out.append("bonds")
    if servo:
        out.append("servo walls")
    if membrane:
        out.append("the bonded membrane")
    if clumps:
        out.append("clumps")
    if fixed_axes:
        out.append("per-axis fixed particles (fixed of shape (N, dim))")
    return out


def unsupported(state, params=None) -> list[str]:
    """Features of this state (and params) the kernel does not implement (empty: it can run them)."""
    from particlejax.core import neighbors as nbr
    from particlejax.dem.params import DEMParams

    out = unsupported_config(state.config, meshes=state.meshes is not None, bonds=state.bonds is not None,
                             servo=state.servo is not None, membrane=state.membrane is not None,
                             fixed_axes=state.fixed_axes is not None)
    if isinstance(params, DEMParams) and (params.rolling is not None or params.bond is not None):
        out.append("DEMParams with rolling or bond parameters")
    if not isinstance(state.neighbors.update_fn, nbr.Updater):
        out.append("neighbour lists not made by particlejax.core.neighbors.neighbor_list")
    if state.config.friction and state.shear is None:
        out.append("friction without a shear history")
    dtype = jnp.result_type(state.position)
    if dtype not in (jnp.float32, jnp.float64):
        out.append(f"dtype {dtype} (float32 and float64 only)")
    if jax.default_backend() != "cpu":
        out.append(f"platform {jax.default_backend()} (the kernel is CPU only)")
    return out


def check_supported(state, params=None) -> None:
    refuse_unsupported(unsupported(state, params))


def refuse_unsupported(missing: list[str]) -> None:
    """The ParameterError naming ``backend='native'`` and the features it lacks (none: nothing raised)."""
    from particlejax.core import ParameterError

    if missing:
        raise ParameterError("backend='native' (the fused C++ DEM step) does not support: " + ", ".join(missing)
                             + "; allowed: backend='xla' (every feature) or 'native' without them")


# --- the kernel as a JAX function ------------------------------------------


def _dummy(dtype):
    return jnp.zeros((0,), dtype)


def _law_vector(params, dtype, dim: int, contact_law: str):
    """The law's differentiable parameters as the kernel reads them: [a, b, damping_n, damping_s, mu, g (dim)]."""
    from particlejax.dem.params import split

    contact = split(params)[0]
    cast = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    if contact_law == "linear":
        a, b = contact.normal_stiffness, contact.shear_stiffness
    else:
        a, b = contact.shear_modulus, contact.poisson_ratio
    return jnp.concatenate([jnp.stack([cast(a), cast(b), cast(contact.normal_damping), cast(contact.shear_damping),
                                       cast(contact.friction)]), cast(contact.gravity).reshape(dim)])


# the kernel's arguments that its results 0..8 update in place
ALIASED = (0, 1, 2, 3, 4, 9, 10, 11, 15)


def _kernel_inputs(state, params):
    """The kernel's 17 arguments for ``state`` (zero-size for what the scene does not hold)."""
    config = state.config
    dtype = state.position.dtype
    n, dim = state.position.shape
    nb = state.neighbors
    updater = nb.update_fn
    grid = updater.grid
    rotation = bool(config.rotation)
    friction = state.shear is not None
    walls = state.walls
    wall_friction = state.wall_shear is not None
    predict = state.acceleration is not None
    predict_spin = rotation and state.angular_acceleration is not None
    spin = state.angular_velocity
    if rotation and dim == 2:
        spin = spin[:, None]
    alpha = state.angular_acceleration
    if predict_spin and dim == 2:
        alpha = alpha[:, None]
    cutoff = float(updater.cutoff)
    pvec = jnp.concatenate([
        jnp.asarray(state.dt, dtype).reshape(1),
        _law_vector(params, dtype, dim, config.contact),
        jnp.asarray([cutoff * cutoff, 0.5 * float(updater.dr_threshold)], dtype),
        jnp.asarray(grid.origin, dtype), jnp.asarray(grid.cell_size, dtype),
    ])
    ins = [
        state.position, state.velocity,
        state.acceleration if predict else _dummy(dtype),
        spin if rotation else _dummy(dtype),
        alpha if predict_spin else _dummy(dtype),
        state.radius, state.mass,
        state.inertia if rotation else _dummy(dtype),
        state.fixed, nb.idx, nb.reference_position,
        state.shear if friction else _dummy(dtype),
        walls.point if walls is not None else jnp.zeros((0, dim), dtype),
        walls.normal if walls is not None else jnp.zeros((0, dim), dtype),
        walls.velocity if walls is not None else jnp.zeros((0, dim), dtype),
        state.wall_shear if wall_friction else _dummy(dtype),
        pvec,
    ]
    return [x if x.dtype in (jnp.int32, jnp.bool_) else x.astype(dtype) for x in ins]


# the arguments that the step changes and its reverse pass reads, packed in this order into the
# forward's first saved result (kSavedArgs in dem_step.cc)
SAVED = (0, 1, 2, 3, 4, 11, 15, 12)
# the step's constants, the reverse pass's first arguments
CONSTANTS = (5, 6, 7, 8, 13, 14, 16)


def _switches(config, dim: int, *, friction: bool, wall_friction: bool, predict: bool) -> dict:
    """The physics attributes both FFI handlers take (PJX_DEM_LAW_BIND in dem_step.cc)."""
    return dict(dim=np.int64(dim), hertz=np.int64(config.contact == "hertz"),
                per_unit_mass=np.int64(config.damping == "per_unit_mass"), rotation=np.int64(bool(config.rotation)),
                friction=np.int64(friction), wall_friction=np.int64(wall_friction), predict=np.int64(predict))


def _call_kernel(state, ins, steps: int, save: bool = False):
    """The kernel's results after ``steps`` steps from ``state`` and its arguments ``ins``:
    position, velocity, acceleration, spin (N, S), angular acceleration, table, reference
    positions, shear, wall shear (the arguments ``ALIASED``), int32 [rebuilt, overflow bits] (each
    OR-ed over the steps); with ``save``, two more for the reverse pass, one record per step: the
    arguments ``SAVED`` before the step, flattened into one array, and int32 [table before, table
    after, rebuilt, overflow bits].  Packed, a scan stacks two arrays per call rather than eleven
    per step, and the kernel writes them, so XLA need not copy the arguments it updates in place."""
    config = state.config
    dim = state.position.shape[1]
    grid = state.neighbors.update_fn.grid
    out_types = [jax.ShapeDtypeStruct(ins[k].shape, ins[k].dtype) for k in ALIASED]
    out_types.append(jax.ShapeDtypeStruct((2,), jnp.int32))
    if save:
        out_types.append(jax.ShapeDtypeStruct((steps * sum(ins[k].size for k in SAVED),), ins[0].dtype))
        out_types.append(jax.ShapeDtypeStruct((steps * (2 * ins[9].size + 2),), jnp.int32))
    cells = tuple(grid.cells_per_side) + (1,) * (3 - dim)
    call = jax.ffi.ffi_call(TARGETS[jnp.dtype(ins[0].dtype).name], out_types, vmap_method="sequential",
                            input_output_aliases={k: r for r, k in enumerate(ALIASED)})
    outs = call(*ins, **_switches(config, dim, friction=state.shear is not None,
                                  wall_friction=state.wall_shear is not None, predict=state.acceleration is not None),
                cells_x=np.int64(cells[0]), cells_y=np.int64(cells[1]), cells_z=np.int64(cells[2]),
                cell_capacity=np.int64(grid.cell_capacity), save=np.int64(save), steps=np.int64(steps))
    return tuple(outs)


def _repeat_add(x, increment, times: int):
    """``x + increment`` applied ``times`` times, rounding after each add as ``times`` single steps do."""
    if times <= 32:  # unrolled: XLA fuses the chain into one loop (it does not reassociate float adds)
        for _ in range(times):
            x = x + increment
        return x
    return jax.lax.fori_loop(0, times, lambda _, y: y + increment, x)


def _assemble(state, outs, steps: int):
    """The state after ``steps`` steps, from the kernel's results (the constants carried over)."""
    dim = state.position.shape[1]
    nb = state.neighbors
    rotation = bool(state.config.rotation)
    friction = state.shear is not None
    walls = state.walls
    wall_friction = state.wall_shear is not None
    predict = state.acceleration is not None
    predict_spin = rotation and state.angular_acceleration is not None
    position, velocity, acceleration, spin, alpha, idx, reference, shear, wall_shear, flags = outs
    if rotation and dim == 2:
        spin = spin[:, 0]
        if predict_spin:
            alpha = alpha[:, 0]
    error = partition.PartitionError(nb.error.code | flags[1].astype(nb.error.code.dtype))
    neighbors = dataclasses.replace(nb, idx=idx, reference_position=reference, error=error)
    time, time_error = clock.advance_repeated(state.time, state.time_error, state.dt, steps)
    new_walls = walls
    if walls is not None:
        new_walls = dataclasses.replace(walls, point=_repeat_add(walls.point, walls.velocity * state.dt, steps))
    return dataclasses.replace(
        state,
        position=position,
        velocity=velocity,
        acceleration=acceleration if predict else None,
        angular_velocity=spin if rotation else state.angular_velocity,
        angular_acceleration=alpha if predict_spin else None,
        neighbors=neighbors,
        shear=shear if friction else None,
        walls=new_walls,
        wall_shear=wall_shear if wall_friction else None,
        time=time,
        time_error=time_error,
        step_count=state.step_count + steps,
        overflow=state.overflow | (neighbors.did_buffer_overflow != 0),
    )


def _with_backend(tree, backend: str):
    return dataclasses.replace(tree, config=dataclasses.replace(tree.config, backend=backend))


def xla_step(state, params):
    """The XLA step at the same state (the reference of the kernel and of its backward pass)."""
    from particlejax.dem.step import step

    return _with_backend(step(_with_backend(state, "xla"), params), state.config.backend)


# The custom VJP wraps the kernel's results only, not the assembled state: the radii, masses,
# walls and dt pass around it unchanged, so under a scan (the runner) they stay unperturbed
# and the C++ reverse pass applies (a custom_vjp marks all its outputs perturbed).
@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _kernel(structure, steps, state, params):
    return _call_kernel(state, _kernel_inputs(state, params), steps)


def _is_primal(x) -> bool:
    return isinstance(x, CustomVJPPrimal)


def _values(tree):
    return jax.tree.map(lambda p: p.value, tree, is_leaf=_is_primal)


def _native_reverse_applies(state_p) -> bool:
    """The C++ reverse pass applies: no cotangent is asked of the radii, masses, inertias, walls or
    dt (the kernel's reverse pass treats them as constants)."""
    constants = (state_p.radius, state_p.mass, state_p.inertia, state_p.walls, state_p.dt)
    return not any(p.perturbed for p in jax.tree.leaves(constants, is_leaf=_is_primal))


def _fwd(structure, steps, state_p, params_p):
    # symbolic_zeros=True: the leaves arrive as CustomVJPPrimal(value, perturbed)
    state, params = _values(state_p), _values(params_p)
    ins = _kernel_inputs(state, params)
    if _native_reverse_applies(state_p):  # the reverse pass reads the constants and what the kernel saved
        *outs, saved, tables = _call_kernel(state, ins, steps, save=True)
        return tuple(outs), ((params, tuple(ins[k] for k in CONSTANTS), saved, tables), None)
    return _call_kernel(state, ins, steps), (None, (state, params))


def _zeros(c):
    if c.dtype == jax.dtypes.float0:
        return np.zeros(c.shape, jax.dtypes.float0)
    return jnp.zeros(c.shape, c.dtype)


def _instantiate(ct):
    return jax.tree.map(lambda c: _zeros(c) if isinstance(c, SymbolicZero) else c, ct,
                        is_leaf=lambda x: isinstance(x, SymbolicZero))


def _xla_outputs(state, params, steps: int = 1):
    """The state after ``steps`` XLA steps as the kernel's results (the reference of the reverse pass)."""
    ins = _kernel_inputs(scan_steps(xla_step, state, params, steps), params)
    return tuple(ins[k] for k in ALIASED) + (jnp.zeros((2,), jnp.int32),)


def _bwd(structure, steps, res, ct):
    fast, slow = res
    if slow is not None:  # a cotangent of a constant is asked for: autodiff of the XLA steps
        state, params = slow
        _, vjp = jax.vjp(lambda s, p: _xla_outputs(s, p, steps), state, params)
        return vjp(_instantiate(ct))
    return _native_reverse(structure, steps, ct, *fast)


_kernel.defvjp(_fwd, _bwd, symbolic_zeros=True)


def _native_reverse(structure, steps, ct, params, constants, saved, tables):
    """Cotangents of (state, params) from the C++ reverse pass (``dem_step_vjp``) of ``steps`` steps.

    ``ct``: cotangents of the kernel's results (SymbolicZero where none flows); ``constants``: the
    kernel's arguments ``CONSTANTS``; ``saved``, ``tables``: the forward's saved results."""
    position_ct, velocity_ct, acceleration_ct, spin_ct, alpha_ct, _, reference_ct, shear_ct, wall_shear_ct, _ = ct
    dtype = saved.dtype
    n, dim = position_ct.shape
    blank = jax.tree.unflatten(structure, [None] * structure.num_leaves)  # None: a zero cotangent
    config = blank.config
    rotation = bool(config.rotation)
    friction = shear_ct.size > 0
    wall_friction = wall_shear_ct.size > 0
    predict = acceleration_ct.size > 0
    predict_spin = alpha_ct.size > 0

    def given(c):
        return jnp.zeros(c.shape, dtype) if isinstance(c, SymbolicZero) else c.astype(dtype)

    # the reverse pass adds the reference positions' cotangent to the positions' where the step
    # rebuilt the table (reference = position there)
    cts = [given(c) for c in (position_ct, velocity_ct, acceleration_ct, spin_ct, alpha_ct, shear_ct, wall_shear_ct,
                              reference_ct)]
    out_types = [jax.ShapeDtypeStruct(c.shape, dtype) for c in cts]
    out_types.append(jax.ShapeDtypeStruct((5 + dim,), dtype))
    # each input cotangent takes the buffer of the output cotangent it replaces (no copies in the loop)
    call = jax.ffi.ffi_call(TARGETS[jnp.dtype(dtype).name + "_vjp"], out_types, vmap_method="sequential",
                            input_output_aliases={9 + k: k for k in range(len(cts))})
    g_pos, g_vel, g_acc, g_spin, g_alpha, g_shear, g_wall_shear, g_reference, g_law = call(
        *constants, saved, tables, *cts,
        **_switches(config, dim, friction=friction, wall_friction=wall_friction, predict=predict), steps=np.int64(steps))
    _, law_vjp = jax.vjp(lambda p: _law_vector(p, dtype, dim, config.contact), params)
    (g_params,) = law_vjp(g_law)
    spin_shape = (n,) if dim == 2 else (n, 3)
    g_state = dataclasses.replace(
        blank,
        position=g_pos,
        velocity=g_vel,
        acceleration=g_acc if predict else None,
        angular_velocity=g_spin.reshape(spin_shape) if rotation else None,
        angular_acceleration=g_alpha.reshape(spin_shape) if predict_spin else None,
        neighbors=dataclasses.replace(blank.neighbors, reference_position=g_reference),
        shear=g_shear if friction else None,
        wall_shear=g_wall_shear if wall_friction else None,
    )
    return g_state, g_params


def native_step(state, params):
    """One DEM step with the C++ kernel: the same result as the XLA step (to roundoff), differentiable."""
    return native_steps(state, params, 1)


def native_steps(state, params, n_steps: int):
    """``n_steps`` DEM steps in one kernel call (and, under reverse mode, one reverse call): the same
    state as ``n_steps`` calls of :func:`native_step`, bit for bit, without XLA's per-step loop,
    state update and FFI call, which cost as much as an 18-sphere step itself."""
    check_integer("n_steps", n_steps, 0)
    check_supported(state, params)
    if n_steps == 0:
        return state
    load()
    return _assemble(state, _kernel(jax.tree.structure(state), int(n_steps), state, params), int(n_steps))
