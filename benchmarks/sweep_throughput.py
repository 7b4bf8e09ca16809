"""Sweep throughput: 64 parameter sets in one batched program vs 64 sequential runs of the jitted single run.

    python benchmarks/sweep_throughput.py [--json benchmarks/results/sweep_throughput.json]
    taskset -c 0 python benchmarks/sweep_throughput.py --json benchmarks/results/sweep_throughput_1core.json

Scenes: the bouncing sphere (1 sphere, 1000 steps), the 9-disc compression sample (150 steps) and
the LBM start-up channel (18 x 1 D2Q9 nodes, 512 steps; ``fluids.lbm_channel``, which has no
``batch_curves``: its batched row is ``jax.vmap(model.curves)``).
Three ways to run the 64 sets: ``sequential`` (the jitted single run called 64 times),
``naive_vmap`` (``jax.vmap(model.curves)``: the per-run neighbour-list ``cond`` becomes a
select, so every member rebuilds every step) and ``batched`` (``model.batch_curves``: one
rebuild decision per step for the batch, :mod:`particlejax.calibrate.batching`; for the lone
sphere a plain vmap, since a one-particle scene keeps no neighbour list).
A reference row times the same sphere written by hand as three scalars (``minimal_ball``): the
most that batching gives this scene on XLA's CPU backend.
Compilation excluded; best of ``--repeats`` timings.  Target (issue 7): >= 10x on this CPU for a small scene.
"""

import argparse
from pathlib import Path
import time
import types

import jax
import jax.numpy as jnp
import numpy as np

from _calib_common import machine, write_json
from particlejax.calibrate import fluids, scenes

RESULTS = Path(__file__).resolve().parent / "results"  # default output, wherever the script is run from


def _best(fn, repeats, cpu=None):
    """Best wall time of ``repeats`` calls (and, into ``cpu[0]``, the best process CPU time)."""
    best = best_cpu = np.inf
    out = None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
        best_cpu = min(best_cpu, time.process_time() - c)
    if cpu is not None:
        cpu.append(best_cpu)
    return best, out


def measure(model, n=64, repeats=3):
    rng = np.random.default_rng(0)  # +-50% around the truth
    pts = {k: (v * rng.uniform(0.5, 1.5, n)).astype(np.float32) for k, v in model.truth.items()}
    if "restitution" in pts:
        pts["restitution"] = np.clip(pts["restitution"], 0.1, 0.95).astype(np.float32)
    single = jax.jit(model.curves)
    naive = jax.jit(jax.vmap(model.curves))
    batched = jax.jit(model.batch_curves if model.batch_curves is not None else jax.vmap(model.curves))
    n_steps = model.setup["n_steps"] if "n_steps" in model.setup else model.setup["steps"][-1]
    rows = [{k: pts[k][i] for k in pts} for i in range(n)]
    jax.block_until_ready(single(rows[0]))
    jax.block_until_ready(naive(pts))
    jax.block_until_ready(batched(pts))
    cpu = []
    t_seq, seq = _best(lambda: [single(r) for r in rows], repeats, cpu)
    t_naive, _ = _best(lambda: naive(pts), repeats, cpu)
    t_batch, out = _best(lambda: batched(pts), repeats, cpu)
    # per-member cost against the batch size: what batching amortises (per-kernel overhead) and what it cannot
    # (the arithmetic and gathers of every member)
    scaling = []
    for b in sorted({1, min(8, n), n}):
        sub = {k: v[:b] for k, v in pts.items()}
        jax.block_until_ready(batched(sub))
        tb, _ = _best(lambda: batched(sub), repeats)
        scaling.append({"batch": b, "per_member_step_us": tb / b / n_steps * 1e6})
    diff = 0.0
    for k in out:
        ref = np.stack([np.asarray(s[k]) for s in seq])
        diff = max(diff, float(np.max(np.abs(np.asarray(out[k]) - ref)) / np.max(np.abs(ref))))
    return {"scene": model.name, "n": n, "steps": int(n_steps), "sequential_s": t_seq,
            "naive_vmap_s": t_naive, "batched_s": t_batch, "speedup_batched": t_seq / t_batch,
            "speedup_naive_vmap": t_seq / t_naive, "max_rel_diff_batched_vs_sequential": diff,
            "per_step_single_us": t_seq / n / n_steps * 1e6,
            "per_member_step_batched_us": t_batch / n / n_steps * 1e6,
            "sequential_cpu_s": cpu[0], "naive_vmap_cpu_s": cpu[1], "batched_cpu_s": cpu[2],
            "speedup_batched_cpu": cpu[0] / cpu[2], "batch_scaling": scaling}


def minimal_ball(model):
    """The bouncing sphere written by hand as three scalars (z, v, a): same contact law, leapfrog and
    predicted dashpot velocity as ``dem.step``, none of its generality (no walls array, no fixed mask,
    no (N, dim) layout).  Its speedup is the ceiling that batching reaches for this scene on XLA's CPU
    backend, whatever the library's step does."""
    setup = model.setup
    dt, radius, z0 = setup["dt"], setup["radius"], setup["drop_height"]
    mass = float(setup["state"].mass[0])
    n_steps, save_every = int(setup["n_steps"]), int(setup["save_every"])

    def curves(values):
        k = values["normal_stiffness"]
        c = 2.0 * scenes.restitution_to_damping_ratio(values["restitution"]) * jnp.sqrt(k * mass)

        def step(carry, _):
            z, v, a = carry
            overlap = radius - z
            force = jnp.where(overlap > 0, k * overlap - c * (v + 0.5 * dt * a), 0.0)
            a = force / mass - 9.81
            v = v + a * dt
            return (z + v * dt, v, a), None

        def segment(carry, _):
            carry = jax.lax.scan(step, carry, None, length=save_every)[0]
            return carry, carry[0]

        zero = jnp.zeros((), jnp.float32)
        _, z = jax.lax.scan(segment, (zero + z0, zero, zero), None, length=n_steps // save_every)
        return {"height": jnp.concatenate([jnp.array([z0], jnp.float32), z])}

    return types.SimpleNamespace(name="hand-written ball", truth=model.truth, setup=setup, curves=curves,
                                 batch_curves=jax.vmap(curves))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--json", default=str(RESULTS / "sweep_throughput.json"))
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    sphere = scenes.bouncing_sphere(duration=0.5, dt=5e-4, save_every=10)
    results = [measure(sphere, args.n, args.repeats),
               measure(scenes.compression(n_side=3, load_time=0.2, n_points=20), args.n, args.repeats),
               measure(fluids.lbm_channel(), args.n, args.repeats)]
    minimal = minimal_ball(sphere)
    reference = measure(minimal, args.n, args.repeats)
    ref_sphere = float(np.max(np.abs(np.asarray(jax.jit(minimal.curves)(sphere.truth)["height"])
                                     - np.asarray(jax.jit(sphere.curves)(sphere.truth)["height"]))))
    print(f"{'scene':<16} {'steps':>5} {'sequential [s]':>14} {'naive vmap [s]':>14} {'batched [s]':>11} "
          f"{'speedup':>8} {'(naive)':>8} {'rel diff':>9}")
    for r in results + [reference]:
        print(f"{r['scene']:<16} {r['steps']:>5} {r['sequential_s']:>14.3f} {r['naive_vmap_s']:>14.3f} {r['batched_s']:>11.3f} "
              f"{r['speedup_batched']:>8.1f} {r['speedup_naive_vmap']:>8.2f} {r['max_rel_diff_batched_vs_sequential']:>9.1e}")
    for r in results:
        per = ", ".join(f"B={s['batch']}: {s['per_member_step_us']:.3g}" for s in r["batch_scaling"])
        print(f"{r['scene']:<16} single run {r['per_step_single_us']:.3g} us/step; batched per member-step [us] {per}; "
              f"CPU-time speedup {r['speedup_batched_cpu']:.1f}x")
    print("target: >= 10x for a small scene.  Timings are best of repeats; on a shared machine they are noisy.  The "
          "batch amortises per-kernel overhead only: a single run whose step is already a few fused loops (the lone "
          f"sphere: {results[0]['per_step_single_us']:.2g} us/step) or arithmetic-bound (9 discs x 18 slots) has "
          "little to amortise on a CPU.")
    print(f"reference: the same sphere as three hand-written scalars (benchmark's minimal_ball; its height curve "
          f"differs from the library's by at most {ref_sphere:.1e} m): {reference['speedup_batched']:.1f}x, "
          f"single run {reference['per_step_single_us']:.2g} us/step -- the ceiling of batching for this scene here.")
    write_json(args.json, {"benchmark": "sweep_throughput", "results": results, "reference_minimal_ball": reference,
                           "reference_max_height_diff_m": ref_sphere, "target_speedup": 10.0, "machine": machine()})


if __name__ == "__main__":
    main()
