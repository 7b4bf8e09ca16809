"""Compile time of the programs a calibration compiles: the calibration scenes' curves, their
gradient and their batched curves, in float32 and float64, and a 1000-step DEM rollout's forward
and gradient on both backends.

    python benchmarks/compile_time.py [--json benchmarks/results/compile_time.json]
    taskset -c 0 python benchmarks/compile_time.py --json benchmarks/results/compile_time_1core.json

Why: a calibration compiles each program once per process, and in the test suite and in short
calibrations XLA's compilation takes longer than the runs themselves (a float64 gradient of a
compression curve: 10-23 s to compile on one core, depending on the hour, and ~10-30 ms to run).  Changes that add operations to a scan
body show up here first.

For each program: the time to trace and lower it (``jax.jit(f).lower``), to compile the lowered
module (``.compile()``), the first and best of three runs of the compiled program, and the
number of fusions in the optimised HLO (XLA's compile time grows with them).  One process, the
programs in a fixed order.  No target: the figures are for comparing commits in one run or on
one machine; absolute times move by up to 1.5x between hours
on the shared 2-core machine.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from _calib_common import dem_backends, machine, write_json
from gradient_cost import objective, scene, segment_length
from particlejax.calibrate import scenes
from particlejax.core import precision

RESULTS = Path(__file__).resolve().parent / "results"


def measure(name: str, fn, arg) -> dict:
    """Lower, compile and run ``jax.jit(fn)`` at ``arg``; the times in seconds and the fusion count."""
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(arg)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(arg))
    t3 = time.perf_counter()
    runs = []
    for _ in range(3):
        t = time.perf_counter()
        jax.block_until_ready(compiled(arg))
        runs.append(time.perf_counter() - t)
    fusions = compiled.as_text().count(" fusion(")
    row = {"program": name, "lower_s": t1 - t0, "compile_s": t2 - t1, "first_run_s": t3 - t2, "run_s": min(runs),
           "fusions": fusions}
    print(f"{name:<58} {row['lower_s']:>8.2f} {row['compile_s']:>10.2f} {row['first_run_s']:>10.4f} "
          f"{row['run_s']:>8.4f} {fusions:>8d}", flush=True)
    return row


def scene_programs(model, tag: str) -> list[dict]:
    """The three programs of a calibration scene: curves, gradient of a loss on them, batched curves."""
    truth = {k: jnp.asarray(v) for k, v in model.truth.items()}

    def loss(values):
        curves = model.curves(values)
        return sum(jnp.mean(c ** 2) for c in curves.values())

    rows = [measure(f"{tag} curves", model.curves, truth), measure(f"{tag} gradient", jax.grad(loss), truth)]
    batch = {k: jnp.full((4,), v) for k, v in truth.items()}
    rows.append(measure(f"{tag} batched curves (4)", model.curves_batched, batch))
    return rows


def rollout_programs(backend: str, steps: int) -> list[dict]:
    """Forward and checkpointed value_and_grad of the gradient-cost scene (18 spheres)."""
    state, params = scene(3, backend)
    f = objective(state, steps, segment_length(steps), True)
    tag = f"DEM rollout {steps} steps, 18 spheres, {backend}"
    return [measure(f"{tag}: forward", f, params), measure(f"{tag}: value_and_grad", jax.value_and_grad(f), params)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=str(RESULTS / "compile_time.json"))
    ap.add_argument("--steps", type=int, default=1000, help="rollout length of the DEM rollout programs")
    ap.add_argument("--backends", default="xla,native", help="DEM backends of the rollout programs (native: "
                    "skipped with a note when the kernel cannot be built here)")
    args = ap.parse_args()
    backends = dem_backends(args.backends)
    print(f"{'program':<58} {'lower [s]':>8} {'compile [s]':>10} {'first run':>10} {'run [s]':>8} {'fusions':>8}")
    rows = []
    for dtype in ("float32", "float64"):
        with precision(dtype):
            rows += scene_programs(scenes.bouncing_sphere(), f"bouncing sphere, {dtype}:")
            rows += scene_programs(scenes.compression(n_side=3, load_time=0.2, n_points=20), f"compression n_side=3, {dtype}:")
    for backend in backends:
        rows += rollout_programs(backend, args.steps)
    total = sum(r["lower_s"] + r["compile_s"] for r in rows)
    print(f"lowering + compiling all {len(rows)} programs: {total:.1f} s")
    write_json(args.json, {"benchmark": "compile_time", "programs": rows, "total_lower_and_compile_s": total,
                           "jax": jax.__version__, "machine": machine()})


if __name__ == "__main__":
    main()
