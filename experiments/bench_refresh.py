"""Cost of the auto-reset's refresh of stale caches (``envs.wrappers.AutoResetBatch.refresh``).

    python experiments/bench_refresh.py --json
    python experiments/bench_refresh.py --num-envs 500 --slots 4 16 32 --repeats 40

Every cache of a ``--num-envs`` batch is marked stale, and one refresh of each ``--slots``
size (its reset branch run on its own, ``small_slots = large_slots``) is compiled, then the
sizes are timed interleaved ``--repeats`` times, so that a slow spell of the machine falls on
every size alike. ``--chunks`` also times that many refreshes of the smallest size in a row,
to compare one large refresh with several small ones. Prints the min and median per
refresh (ms) and its compile time (s), warm-up excluded; one JSON object per size with
``--json``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import envs  # noqa: E402
from envs.registration import DEFAULT_ENV_ID  # noqa: E402
from envs.wrappers import AutoResetBatch  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="bench_refresh.py", description=__doc__.split("\n")[0])
    parser.add_argument("--env", default=DEFAULT_ENV_ID)
    parser.add_argument("--num-envs", type=int, default=500, help="the trainer's default batch")
    parser.add_argument("--slots", type=int, nargs="+", default=[4, 16, 32],
                        help="refresh sizes (the trainer's 500 envs use 4 and 32)")
    parser.add_argument("--chunks", type=int, default=2,
                        help="also time this many refreshes of the smallest size but one in a "
                             "row (0: none)")
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    if args.num_envs < 1 or args.repeats < 1 or args.chunks < 0:
        parser.error("--num-envs and --repeats must be at least 1, --chunks at least 0")
    if any(not 1 <= k <= args.num_envs for k in args.slots):
        parser.error(f"--slots must lie in [1, --num-envs={args.num_envs}]")

    env = envs.make(args.env)
    params = env.default_params
    plan = [(f"{k}x1", k, 1) for k in sorted(set(args.slots))]
    if args.chunks and len(plan) > 1:
        k = sorted(set(args.slots))[-2]
        plan.append((f"{k}x{args.chunks}", k, args.chunks))
    functions, compile_s = {}, {}
    batch = None
    for name, slots, repeat in plan:
        wrapper = AutoResetBatch(env, args.num_envs, large_slots=slots, small_slots=slots)
        if batch is None:
            batch, _ = jax.jit(wrapper.reset)(jax.random.key(0), params)
            batch = batch.replace(next_ready=jnp.zeros((args.num_envs,), bool))

        def refresh(b, p, wrapper=wrapper, repeat=repeat):
            for _ in range(repeat):
                b = wrapper.refresh(b, p)
            return b

        functions[name] = jax.jit(refresh)
        started = time.perf_counter()
        jax.block_until_ready(functions[name](batch, params))
        compile_s[name] = time.perf_counter() - started
    times = {name: [] for name in functions}
    for _ in range(args.repeats):
        for name, function in functions.items():
            started = time.perf_counter()
            jax.block_until_ready(function(batch, params))
            times[name].append(time.perf_counter() - started)
    for (name, slots, repeat) in plan:
        row = {"env": args.env, "num_envs": args.num_envs, "slots": slots, "refreshes": repeat,
               "min_ms": round(1e3 * min(times[name]), 3),
               "median_ms": round(1e3 * float(np.median(times[name])), 3),
               "compile_s": round(compile_s[name], 2), "repeats": args.repeats,
               "backend": jax.default_backend(), "jax": jax.__version__}
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"{name:>6}: min {row['min_ms']:.2f} ms, median {row['median_ms']:.2f} ms "
                  f"(compile {row['compile_s']:.1f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
