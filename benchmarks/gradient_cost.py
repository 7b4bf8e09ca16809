"""Gradient cost: value_and_grad time / forward time of a 1000-step DEM rollout, and peak memory vs length.

    python benchmarks/gradient_cost.py [--json benchmarks/results/gradient_cost.json] [--steps 1000]
    taskset -c 0 python benchmarks/gradient_cost.py --json benchmarks/results/gradient_cost_1core.json

Scene: the 3x3x2 spheres in an open box of tests/test_dem_gradients.py (18 spheres, friction, walls);
by size: side x side x 2 spheres (default 18, 72, 200), checkpointed and plain (no checkpoint) reverse mode
and forward mode, wall and process-CPU-time ratios, for each backend (``--backends xla,native``): the XLA
step (autodiff) and the fused C++ step with its C++ reverse pass (``dem.native``; no forward mode).
Memory: XLA's compiled ``memory_analysis()`` (temp + argument + output bytes) of the jitted
value_and_grad, with ``jax.checkpoint`` per segment of ``sqrt(n)`` steps and without checkpointing.
Target (issue 7): ratio <= 4, memory sublinear in the rollout length with checkpointing.
"""

import argparse
import dataclasses
from pathlib import Path
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from _calib_common import dem_backends, machine, write_json
from particlejax import dem
from particlejax.core.runner import rollout

RESULTS = Path(__file__).resolve().parent / "results"  # default output, wherever the script is run from


def scene(side: int = 3, backend: str = "xla"):
    """side x side x 2 spheres in an open box (side 3: the 18 spheres of tests/test_dem_gradients.py)."""
    params = dem.LinearContact.create(normal_stiffness=2e3, shear_stiffness=600.0, normal_damping=0.3, friction=0.4,
                                      gravity=(0.0, 0.0, -9.81))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side), np.arange(2), indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(0)
    position = 0.5 + g * 1.02 + 0.01 * rng.normal(size=g.shape)
    walls = dem.box_walls([-0.1, -0.1, 0.0], [side * 1.02 + 0.2, side * 1.02 + 0.2, 3.0], open_top=True)
    state = dem.init(position, 0.5, params, dt=5e-4, density=1.0, walls=walls, velocity=0.5 * rng.normal(size=g.shape),
                     backend=backend)
    return state, params


def objective(state, n_steps, save_every, checkpoint):
    def f(p):
        out = rollout(dem.step, state, p, n_steps, save_every=save_every, checkpoint=checkpoint)
        return jnp.mean(out.frames["position"][..., 2]) + jnp.mean(jnp.abs(out.state.velocity))
    return f


def best_time(fn, arg, repeats=3):
    jax.block_until_ready(fn(arg))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(arg))
        times.append(time.perf_counter() - t)
    return min(times)


def interleaved(fns, arg, repeats=5, cpu=False):
    """Best-of-``repeats`` times of several functions, timed in turn so that load changes hit all alike.

    ``cpu=True``: also the best process CPU times (less sensitive to other jobs on a shared machine
    than wall time; on 2 cores it adds up both cores' work)."""
    for fn in fns:
        jax.block_until_ready(fn(arg))
    best = [float("inf")] * len(fns)
    best_cpu = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn(arg))
            best[i] = min(best[i], time.perf_counter() - t)
            best_cpu[i] = min(best_cpu[i], time.process_time() - c)
    return (best, best_cpu) if cpu else best


def modes(side: int, n: int, save_every: int, forward_mode: bool = True, backend: str = "xla"):
    """Forward, reverse-mode value_and_grad (checkpointed and plain) and forward-mode (two jvps, vmapped)
    gradient of (log k_n, gamma_n)."""
    state, params = scene(side, backend)

    def make(checkpoint):
        def f(theta):
            p = dataclasses.replace(params, normal_stiffness=jnp.exp(theta[0]), normal_damping=theta[1])
            out = rollout(dem.step, state, p, n, save_every=save_every, checkpoint=checkpoint)
            return jnp.mean(out.frames["position"][..., 2]) + jnp.mean(jnp.abs(out.state.velocity))
        return f

    f = make(True)

    def forward_mode_fn(theta):
        basis = jnp.eye(theta.shape[0], dtype=theta.dtype)
        values, tangents = jax.vmap(lambda v: jax.jvp(f, (theta,), (v,)))(basis)
        return values[0], tangents

    theta = jnp.array([np.log(2e3), 0.3], jnp.float32)
    fns = [jax.jit(f), jax.jit(jax.value_and_grad(f)), jax.jit(jax.value_and_grad(make(False)))]
    if forward_mode:
        fns.append(jax.jit(forward_mode_fn))
    wall, cpu = interleaved(fns, theta, cpu=True)
    row = {"backend": backend, "spheres": state.n_particles, "steps": n, "save_every": save_every, "forward_s": wall[0], "reverse_s": wall[1],
           "reverse_plain_s": wall[2], "reverse_ratio": wall[1] / wall[0], "reverse_plain_ratio": wall[2] / wall[0],
           "forward_cpu_s": cpu[0], "reverse_cpu_ratio": cpu[1] / cpu[0], "reverse_plain_cpu_ratio": cpu[2] / cpu[0]}
    if forward_mode:
        row.update(forward_mode_s=wall[3], forward_mode_ratio=wall[3] / wall[0], forward_mode_cpu_ratio=cpu[3] / cpu[0])
    return row


def memory_bytes(fn, arg):
    try:
        ma = jax.jit(fn).lower(arg).compile().memory_analysis()
        return int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    except Exception:  # pragma: no cover - backend without memory analysis
        return None


def segment_length(n: int) -> int:
    """Steps per checkpointed segment: the largest divisor of ``n`` not above round(sqrt(n))."""
    se = int(round(math.sqrt(n)))
    while n % se:
        se -= 1
    return se


def memory_row(state, native_state, params, length):
    """Compiled memory of value_and_grad at ``length`` steps, checkpointed and plain (and on the native backend)."""
    se = segment_length(length)
    row = {"steps": length, "save_every": se,
           "checkpointed_bytes": memory_bytes(jax.value_and_grad(objective(state, length, se, True)), params),
           "plain_bytes": memory_bytes(jax.value_and_grad(objective(state, length, se, False)), params)}
    if native_state is not None:
        row["native_checkpointed_bytes"] = memory_bytes(jax.value_and_grad(objective(native_state, length, se, True)), params)
        row["native_plain_bytes"] = memory_bytes(jax.value_and_grad(objective(native_state, length, se, False)), params)
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=str(RESULTS / "gradient_cost.json"))
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--lengths", default="250,1000,4000")
    ap.add_argument("--sides", default="3,6,10", help="scene sizes for the ratio by size: side x side x 2 spheres "
                    "(the plain rollout keeps every step's residuals: ~6 MB per sphere at 1000 steps)")
    ap.add_argument("--backends", default="xla,native", help="dem backends to time (native: skipped with a note "
                    "when the kernel cannot be built here)")
    args = ap.parse_args()
    backends = dem_backends(args.backends)
    state, params = scene()
    n = args.steps
    save_every = segment_length(n)
    f = objective(state, n, save_every, True)
    fwd = best_time(jax.jit(f), params)
    vg = best_time(jax.jit(jax.value_and_grad(f)), params)
    print(f"{n}-step rollout, 18 spheres: forward {fwd * 1e3:.1f} ms, value_and_grad {vg * 1e3:.1f} ms, ratio {vg / fwd:.2f} (target <= 4)")
    native_top = None
    native_state = scene(3, "native")[0] if "native" in backends else None
    if native_state is not None:
        fn = objective(native_state, n, save_every, True)
        fwd_n, vg_n = interleaved([jax.jit(fn), jax.jit(jax.value_and_grad(fn))], params)
        native_top = {"forward_s": fwd_n, "value_and_grad_s": vg_n, "ratio": vg_n / fwd_n}
        print(f"  native backend (C++ step and C++ reverse pass): forward {fwd_n * 1e3:.1f} ms, value_and_grad "
              f"{vg_n * 1e3:.1f} ms, ratio {vg_n / fwd_n:.2f}")
    mem = []
    print(f"{'steps':>6} {'checkpointed [MB]':>18} {'plain [MB]':>11}   (native: {'checkpointed':>12} {'plain':>6})")
    for length in [int(v) for v in args.lengths.split(",")]:
        mem.append(memory_row(state, native_state, params, length))
        r = mem[-1]
        show = lambda key: f"{r[key] / 1e6:.2f}" if r.get(key) is not None else "n/a"  # noqa: E731
        print(f"{length:>6} {show('checkpointed_bytes'):>18} {show('plain_bytes'):>11}   (        "
              f"{show('native_checkpointed_bytes'):>12} {show('native_plain_bytes'):>6})")
    by_size = []
    print(f"{'backend':>7} {'spheres':>7} {'forward [s]':>11} {'checkpointed/fwd':>16} {'plain/fwd':>9} {'fwd-mode/fwd':>12}   "
          f"(CPU time: {'checkpointed':>12} {'plain':>6} {'fwd-mode':>8})")
    for side in [int(v) for v in args.sides.split(",")]:
        for backend in backends:
            # the native step has no jvp (forward mode): reverse mode only
            r = modes(side, n, save_every, forward_mode=backend == "xla", backend=backend)
            by_size.append(r)
            fm = lambda key: f"{r[key]:.2f}" if key in r else "-"  # noqa: E731
            print(f"{backend:>7} {r['spheres']:>7} {r['forward_s']:>11.3f} {r['reverse_ratio']:>16.2f} "
                  f"{r['reverse_plain_ratio']:>9.2f} {fm('forward_mode_ratio'):>12}   (           "
                  f"{r['reverse_cpu_ratio']:>12.2f} {r['reverse_plain_cpu_ratio']:>6.2f} {fm('forward_mode_cpu_ratio'):>8})")
    print("checkpointed = jax.value_and_grad through rollout(checkpoint=True): forward, per-segment recomputation with "
          "residuals, VJP; plain = rollout(checkpoint=False): every step's residuals kept (memory linear in steps); "
          "forward mode = one jvp per parameter, vmapped.  Ratios of best-of-5 interleaved timings; the machine is "
          "shared and loaded, so ratios move by ~30% between runs (CPU-time ratios are steadier).")
    write_json(args.json, {"benchmark": "gradient_cost", "steps": n, "save_every": save_every, "forward_s": fwd,
                           "value_and_grad_s": vg, "ratio": vg / fwd, "target_ratio": 4.0, "native": native_top, "memory": mem,
                           "by_size": by_size, "machine": machine()})


if __name__ == "__main__":
    main()
