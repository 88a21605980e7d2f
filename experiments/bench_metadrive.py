"""MetaDrive's own throughput in the paper's setting, to put SafeDrive's steps/s beside.

    /path/to/md-venv/bin/python experiments/bench_metadrive.py --json [--processes 1 2]
        [--steps 5000] [--warmup 200]

Each process builds MetaDrive 0.4.3's ``SafeMetaDriveEnv`` in the configuration of
``transfer_to_metadrive.py`` (the paper's: random 3-block maps from the whole vocabulary,
traffic 0.12, accidents 0.8, the 30-laser 50 m lidar), drives it with uniform random actions
and resets it whenever an episode ends, as ``bench_env.py`` does SafeDrive. The env's
construction, its first reset and ``warmup`` steps are excluded; the next ``steps`` steps are
timed, resets included. ``--processes N`` runs N such processes at once (one per core is how
MetaDrive scales: it is single-threaded) and reports their summed steps/s. MetaDrive is never a
dependency of this project: run this in the venv of ``experiments/requirements-metadrive.txt``.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from transfer_to_metadrive import make_env  # noqa: E402  (MetaDrive and numpy only)

START_SEED = 1000


def drive(steps: int, warmup: int, seed: int) -> dict:
    """Steps/s of one process: ``steps`` random-action steps timed after ``warmup`` untimed ones."""
    env = make_env(START_SEED)
    rng = np.random.default_rng(seed)
    env.reset(seed=START_SEED + seed % 20)
    episode_ends = 0
    start = 0.0
    for i in range(warmup + steps):
        if i == warmup:
            start = time.perf_counter()
            episode_ends = 0
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, 2).astype(np.float32))
        if terminated or truncated:
            episode_ends += 1
            env.reset(seed=START_SEED + int(rng.integers(20)))
    elapsed = time.perf_counter() - start
    env.close()
    return {"steps_per_s": steps / elapsed, "episode_ends": episode_ends}


def _drive_star(args):
    return drive(*args)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--processes", type=int, nargs="+", default=[1, 2],
                   help="layouts to measure: that many MetaDrive processes at once (>= 1)")
    p.add_argument("--steps", type=int, default=5000, help="timed steps per process (>= 1)")
    p.add_argument("--warmup", type=int, default=200, help="untimed steps first (>= 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object per line")
    args = p.parse_args(argv)
    if min(args.processes) < 1:
        p.error(f"--processes must each be >= 1, got {args.processes}")
    if args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    if args.warmup < 0:
        p.error(f"--warmup must be >= 0, got {args.warmup}")
    return args


def main(argv=None) -> None:
    args = parse_args(argv)
    from importlib.metadata import version

    metadrive_version = version("metadrive-simulator")
    for count in args.processes:
        jobs = [(args.steps, args.warmup, seed) for seed in range(count)]
        with multiprocessing.get_context("spawn").Pool(count) as pool:
            results = pool.map(_drive_star, jobs)
        row = {"sim": "metadrive", "version": metadrive_version, "processes": count,
               "steps_per_s": round(sum(r["steps_per_s"] for r in results), 1),
               "per_process_steps_per_s": [round(r["steps_per_s"], 1) for r in results],
               "episode_ends": sum(r["episode_ends"] for r in results),
               "timed_steps_per_process": args.steps}
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"MetaDrive {row['version']}, {count} process(es): {row['steps_per_s']:,.0f} "
                  f"steps/s ({row['per_process_steps_per_s']} each)", flush=True)


if __name__ == "__main__":
    main()
