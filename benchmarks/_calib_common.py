"""Shared helpers of the calibration benchmarks (JSON output, machine notes)."""

import json
import os
import platform

NOTE = ("machine shared with other engineers' jobs (load average reported); timings are noisy. "
        "Run under `taskset -c 0` for the 1-core figure.")


def machine() -> dict:
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return {"cpus_allowed": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "load_average": load, "platform": platform.platform(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "note": NOTE}


def write_json(path: str, payload: dict) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(payload, fh, indent=2, default=float)
    print(f"wrote {path}")


def dem_backends(spec: str) -> list[str]:
    """The DEM backends of a comma-separated ``--backends`` value that can run here: "native" is
    dropped, with a printed note, when its kernel cannot be built."""
    backends = [b for b in spec.split(",") if b]
    if "native" in backends:
        from particlejax.dem import native
        if not native.available():
            print(f"native backend skipped: {native._state['error']}")
            backends.remove("native")
    return backends
