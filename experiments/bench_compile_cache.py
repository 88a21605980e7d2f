"""What the persistent compilation cache saves a repeated ``python -m lstc_jax.train``.

    python -m experiments.bench_compile_cache [--json] [--algo lstc] [--iterations 2]

Runs the same short training command (the default shapes: 500 envs x 40 steps, a tiny
evaluation) three times in fresh processes: with the cache off, then twice with an empty cache
folder of its own (the first fills it, the second reads it). For each it reports the first
iteration's time, compile included (the trainer prints it), and the process's wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments.reproduce_paper import _commit

REPO = Path(__file__).resolve().parents[1]
FIRST = re.compile(r"first iteration \(compile included\): ([0-9.]+) s")


def run_once(algo: str, iterations: int, cache: str, out: Path) -> dict:
    env = dict(os.environ, LSTC_JAX_CACHE=cache)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    command = [sys.executable, "-m", "lstc_jax.train", "--algo", algo,
               "--total-steps", str(iterations * 20_000), "--eval-groups", "1",
               "--eval-episodes-per-group", "2", "--eval-max-steps", "50", "--out", str(out)]
    start = time.perf_counter()
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(done.stderr[-2000:])
    match = FIRST.search(done.stderr + done.stdout)
    return {"first_iteration_s": float(match.group(1)) if match else None,
            "wall_s": round(wall, 1)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default="lstc")
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    commit = _commit()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cache = tmp / "cache"
        for name, setting in (("off", "off"), ("cold", str(cache)), ("warm", str(cache))):
            row = {"algo": args.algo, "cache": name, "iterations": args.iterations,
                   **run_once(args.algo, args.iterations, setting, tmp / f"run-{name}"),
                   "commit": commit}
            if name != "off":
                row["cache_mb"] = round(sum(p.stat().st_size for p in cache.rglob("*")
                                            if p.is_file()) / 2**20, 1)
            print(json.dumps(row) if args.json else
                  f"{name:>4}: first iteration {row['first_iteration_s']} s, "
                  f"process {row['wall_s']} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
