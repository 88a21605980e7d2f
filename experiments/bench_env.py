"""Env throughput: SafeDrive steps/s with random actions and auto-reset.

    python experiments/bench_env.py                      # 1, 256, 1024, 4096 envs
    python experiments/bench_env.py --devices 1 2 --json # each size on 1, then 2 devices
    python experiments/bench_env.py --env SafeDrive-v0   # Straight/Curve maps only
    python experiments/bench_env.py --churn low high     # also with episodes cut at 30 steps

Each measurement jits ``steps`` auto-reset batch steps into one ``lax.scan``; the first call
(compile + run) is timed separately as ``compile_s`` and excluded; then ``repeats`` calls are
timed and the best is reported. Peak memory is the process's peak resident set size so far
(``ru_maxrss``), so it grows monotonically across the batch sizes of one run.

``--churn low`` is the env's own setting (episodes end on arrival, exit or at 1000 steps);
``--churn high`` sets the horizon to 30 steps, so that at least B/30 episodes end per step on
top of crashes and exits. Each JSON line has ``churn`` and ``episode_ends_per_step``.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time

HIGH_CHURN_HORIZON = 30


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--num-envs", type=int, nargs="+", default=[1, 256, 1024, 4096])
    p.add_argument("--steps", type=int, default=100, help="env steps per timed call (>= 1)")
    p.add_argument("--repeats", type=int, default=3, help="timed calls per size (>= 1)")
    p.add_argument("--devices", type=int, nargs="+", default=None,
                   help="device layouts to measure, each splitting the batch over that many "
                        "devices (default: every visible device; on a CPU, as many XLA host "
                        "devices as the largest are set up)")
    p.add_argument("--traffic-density", type=float, default=0.12)
    p.add_argument("--accident-prob", type=float, default=0.8)
    p.add_argument("--env", default="SafeDrive-v1",
                   help="env id (envs.registered(): SafeDrive-v1 every block, the default; "
                        "SafeDrive-v0 Straight/Curve maps; SafeDrive-<Scenario>-v0)")
    p.add_argument("--churn", nargs="+", choices=("low", "high"), default=["low"],
                   help="low: the env's horizon (1000); high: a 30-step horizon")
    p.add_argument("--json", action="store_true", help="print one JSON object per line")
    args = p.parse_args(argv)
    for name in ("steps", "repeats"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.devices is not None and min(args.devices) < 1:
        p.error(f"--devices values must be >= 1, got {args.devices}")
    if any(n < 1 for n in args.num_envs):
        p.error("--num-envs values must be >= 1")
    return args


def main(argv=None):
    args = parse_args(argv)
    import jax
    import jax.numpy as jnp

    import envs
    from lstc_jax import sharding

    if args.devices is not None:
        sharding.configure_cpu_devices(max(args.devices))
    if args.env not in envs.registered():
        sys.exit(f"--env must be one of {envs.registered()}, got {args.env!r}")
    env = envs.make(args.env)

    layouts = args.devices or [None]
    for churn, num_envs, devices in [(c, n, d) for c in args.churn for n in args.num_envs
                                     for d in layouts]:
        params = env.make_params(traffic_density=args.traffic_density,
                                 accident_prob=args.accident_prob,
                                 **({"horizon": HIGH_CHURN_HORIZON} if churn == "high" else {}))
        try:  # the trainer's sharding: one global batch, its env axis split over the devices
            mesh = sharding.env_mesh(devices, num_envs)
        except ValueError as error:
            print(f"skipping {num_envs} envs: {error}", file=sys.stderr)
            continue
        ndev = 1 if mesh is None else mesh.size
        batch = envs.AutoResetBatch(env, num_envs)
        params = sharding.replicate(params, mesh)

        def rollout(states, key):
            def body(carry, k):
                states, ends = carry
                actions = jax.random.uniform(k, (num_envs, 2), minval=-1.0, maxval=1.0)
                states, ts = batch.step(states, actions, params)
                return (sharding.constrain_env_axis(states, mesh), ends + jnp.sum(ts.done)), None

            (states, ends), _ = jax.lax.scan(body, (states, jnp.int32(0)),
                                             jax.random.split(key, args.steps))
            return states, ends

        reset = jax.jit(lambda k: sharding.constrain_env_axis(batch.reset(k, params)[0], mesh))
        states = reset(jax.random.key(0))
        call = jax.jit(rollout, donate_argnums=0)
        t0 = time.perf_counter()
        states, ends = call(states, jax.random.key(1))
        jax.block_until_ready(states)
        compile_s = time.perf_counter() - t0
        best = float("inf")
        total_ends = 0
        for r in range(args.repeats):
            t0 = time.perf_counter()
            states, ends = call(states, jax.random.key(2 + r))
            jax.block_until_ready(states)
            best = min(best, time.perf_counter() - t0)
            total_ends += int(jnp.sum(ends))
        sps = num_envs * args.steps / best
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        stats = jax.devices()[0].memory_stats() or {}  # accelerators report their own memory
        device_peak = stats.get("peak_bytes_in_use")
        row = dict(env=args.env, churn=churn, num_envs=num_envs, devices=ndev, steps_per_s=round(sps, 1),
                   compile_s=round(compile_s, 2), step_ms=round(1000 * best / args.steps, 3),
                   episode_ends_per_step=round(total_ends / (args.repeats * args.steps), 2),
                   peak_rss_mb=round(peak_mb, 1), traffic_density=args.traffic_density,
                   accident_prob=args.accident_prob, backend=jax.default_backend(),
                   jax=jax.__version__,
                   **({} if device_peak is None else
                      {"device_peak_mb": round(device_peak / 2**20, 1)}))
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            print(f"{churn:>4} churn {num_envs:6d} envs x {ndev} dev: {sps:12,.0f} steps/s  "
                  f"(compile {compile_s:5.1f} s, {row['step_ms']:.3f} ms/step, "
                  f"{row['episode_ends_per_step']} ends/step, peak RSS {peak_mb:,.0f} MB)",
                  flush=True)


if __name__ == "__main__":
    main()
