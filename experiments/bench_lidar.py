"""Throughput of ``envs.safedrive.lidar.lidar_scan`` under ``jit(vmap(...))``.

Usage (from the repository root):

    python -m experiments.bench_lidar                  # human-readable table
    python -m experiments.bench_lidar --json           # one JSON object per batch size

For each batch size it builds random scenes (boxes and circles scattered within 60 m of the
sensor, about a quarter of the slots padding), compiles once (reported as ``compile_s``), runs one
warm-up call, then times ``--repeats`` rounds of calls lasting about ``--seconds`` each and reports
the median rate in scans per second (one scan = one sensor's ``num_rays`` readings).

The CPU may be shared with other jobs; keep runs short and read the spread across rounds
(``min``/``max``) before trusting a figure.
"""
from __future__ import annotations

import argparse
import functools
import json
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

try:
    from envs.safedrive.lidar import lidar_scan
except ModuleNotFoundError:  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from envs.safedrive.lidar import lidar_scan


def random_scenes(batch: int, num_boxes: int, num_circles: int, seed: int) -> tuple:
    """Random scenes in the argument order of ``lidar_scan``, each with a leading (batch,) axis."""
    rng = np.random.default_rng(seed)

    def around(shape):
        return rng.uniform(-60.0, 60.0, shape).astype(np.float32)

    arrays = (
        rng.uniform(-5.0, 5.0, (batch, 2)).astype(np.float32),            # origin
        rng.uniform(-np.pi, np.pi, (batch,)).astype(np.float32),          # heading
        around((batch, num_boxes, 2)),                                    # box_center
        rng.uniform(-np.pi, np.pi, (batch, num_boxes)).astype(np.float32),
        rng.uniform(0.6, 5.7, (batch, num_boxes)).astype(np.float32),     # box_length
        rng.uniform(1.7, 2.3, (batch, num_boxes)).astype(np.float32),     # box_width
        rng.random((batch, num_boxes)) < 0.75,                            # box_valid
        around((batch, num_circles, 2)),                                  # circle_center
        rng.choice(np.float32([0.2, 0.5]), (batch, num_circles)),         # circle_radius
        rng.random((batch, num_circles)) < 0.75,                          # circle_valid
    )
    return tuple(jnp.asarray(a) for a in arrays)


def bench_one(batch: int, args: argparse.Namespace) -> dict:
    """Compile time and median scans/s for one batch size."""
    scan = jax.jit(jax.vmap(functools.partial(lidar_scan, num_rays=args.num_rays,
                                              max_range=args.max_range)))
    scenes = random_scenes(batch, args.boxes, args.circles, seed=batch)

    start = time.perf_counter()
    compiled = scan.lower(*scenes).compile()
    compile_s = time.perf_counter() - start
    jax.block_until_ready(compiled(*scenes))  # warm-up, excluded

    # Calls per round, sized from one timed call so every round lasts about args.seconds.
    start = time.perf_counter()
    jax.block_until_ready(compiled(*scenes))
    calls = max(1, int(args.seconds / max(time.perf_counter() - start, 1e-6)))

    rates = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        for _ in range(calls):
            out = compiled(*scenes)
        jax.block_until_ready(out)
        rates.append(batch * calls / (time.perf_counter() - start))
    return dict(batch=batch, num_rays=args.num_rays, boxes=args.boxes, circles=args.circles,
                compile_s=round(compile_s, 3), scans_per_s=round(statistics.median(rates)),
                min=round(min(rates)), max=round(max(rates)), calls_per_round=calls,
                backend=jax.default_backend())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 256, 1024, 4096])
    parser.add_argument("--num-rays", type=int, default=30)
    parser.add_argument("--max-range", type=float, default=50.0)
    parser.add_argument("--boxes", type=int, default=24, help="box slots per scene (K)")
    parser.add_argument("--circles", type=int, default=40, help="circle slots per scene (M)")
    parser.add_argument("--seconds", type=float, default=0.5, help="length of one timed round")
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds per batch size")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args()

    for batch in args.batch_sizes:
        result = bench_one(batch, args)
        if args.json:
            print(json.dumps(result), flush=True)
        else:
            print(f"batch {batch:5d}: {result['scans_per_s']:>10,} scans/s "
                  f"(rounds {result['min']:,}..{result['max']:,}), "
                  f"compile {result['compile_s']:.2f} s", flush=True)


if __name__ == "__main__":
    main()
