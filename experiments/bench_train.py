"""End-to-end training throughput of ``ppo`` and ``lstc`` (compile time reported separately).

For each algorithm: build the trainer at the given settings (default: the paper's, 500 envs x 40
steps on SafeDrive-v1), compile the iteration ahead of time (``compile_s``), run ``--iterations``
warm iterations and report env steps per second end to end; then time the rollout half and the
update half of an iteration separately (each compiled on its own) for the split.

    python experiments/bench_train.py            # table
    python experiments/bench_train.py --json     # one JSON object per line

``--churn high`` cuts episodes at 30 steps (at least B/30 episode ends per step).

Keys of each JSON line: algo, env, churn, episode_ends_per_step, num_envs, rollout_length, batch, compile_s, steps_per_s,
iteration_s, rollout_s, update_s, rollout_share, minutes_per_1e7_steps, devices, backend.
``--devices 1 2`` measures each layout in turn, the envs split over that many devices as training
does (``lstc_jax.sharding``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax

from lstc_jax import sharding
from lstc_jax.config import Hyperparams, StaticConfig, for_algo
from lstc_jax.env_factory import make_env
from lstc_jax.agents import make_trainer
from lstc_jax.trainer import iteration_key, run_keys


def _timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    jax.block_until_ready(out)
    return out, time.perf_counter() - start


HIGH_CHURN_HORIZON = 30


def bench(algo: str, env_name: str, num_envs: int, rollout_length: int, epochs: int,
          minibatches: int, iterations: int, churn: str = "low",
          devices: int | None = None) -> dict:
    spec = make_env(env_name)
    config = for_algo(algo, num_envs=num_envs, rollout_length=rollout_length,
                          num_epochs=epochs, num_minibatches=minibatches)
    mesh = sharding.env_mesh(devices, num_envs)
    params = sharding.replicate(spec.env.make_params(horizon=HIGH_CHURN_HORIZON)
                                if churn == "high" else spec.train_params, mesh)
    trainer = make_trainer(config, spec.env, params, mesh)
    spec = dataclasses.replace(spec, train_params=params)
    init_key, loop_key = run_keys(0)
    state = jax.block_until_ready(trainer.init(init_key, Hyperparams()))
    key = iteration_key(loop_key, 0)

    # compile_s: the first call minus a warm call (jit(...).lower() cannot be used: the env's
    # params rebuild themselves from placeholder leaves when lowered ahead of time).
    iteration = jax.jit(trainer.iteration_impl)
    (state, _), first_s = _timed(iteration, state, key, spec.train_params)
    seconds, ends = [], []
    for i in range(1, iterations + 1):
        (state, metrics), dt = _timed(iteration, state, iteration_key(loop_key, i),
                                      spec.train_params)
        seconds.append(dt)
        ends.append(float(metrics["episodes_finished"]) / rollout_length)
    iteration_s = min(seconds)
    compile_s = first_s - iteration_s

    collect = jax.jit(trainer.collect_impl)
    (runner, transitions), _ = _timed(collect, state, key, spec.train_params)
    _, rollout_s = _timed(collect, state, key, spec.train_params)
    update = jax.jit(trainer.update_impl)
    _timed(update, state, runner, transitions, key)
    _, update_s = _timed(update, state, runner, transitions, key)

    batch = config.batch_size
    return {
        "algo": algo, "env": env_name, "churn": churn,
        "episode_ends_per_step": round(sum(ends) / len(ends), 2), "num_envs": num_envs, "rollout_length": rollout_length,
        "batch": batch, "num_epochs": epochs, "num_minibatches": minibatches,
        "compile_s": round(compile_s, 2), "steps_per_s": round(batch / iteration_s),
        "iteration_s": round(iteration_s, 4), "rollout_s": round(rollout_s, 4),
        "update_s": round(update_s, 4),
        "rollout_share": round(rollout_s / (rollout_s + update_s), 3),
        "minutes_per_1e7_steps": round(1e7 / (batch / iteration_s) / 60, 2),
        "devices": 1 if mesh is None else mesh.size, "backend": jax.default_backend(),
        "jax": jax.__version__,
    }


def main() -> None:
    defaults = StaticConfig()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algos", nargs="+", default=["ppo", "lstc"])
    parser.add_argument("--env", default="SafeDrive-v1")
    parser.add_argument("--num-envs", type=int, default=defaults.num_envs)
    parser.add_argument("--rollout-length", type=int, default=defaults.rollout_length)
    parser.add_argument("--num-epochs", type=int, default=defaults.num_epochs)
    parser.add_argument("--num-minibatches", type=int, default=defaults.num_minibatches)
    parser.add_argument("--iterations", type=int, default=3, help="timed iterations (best kept)")
    parser.add_argument("--churn", nargs="+", choices=("low", "high"), default=["low"],
                        help="low: the env's horizon (1000); high: a 30-step horizon")
    parser.add_argument("--devices", type=int, nargs="+", default=None,
                        help="device layouts to measure, each splitting the envs over that many "
                             "devices (default: every visible device; on a CPU, as many XLA "
                             "host devices as the largest are set up)")
    parser.add_argument("--json", action="store_true", help="one JSON object per line")
    args = parser.parse_args()
    if args.devices is not None:
        if min(args.devices) < 1:
            parser.error(f"--devices values must be >= 1, got {args.devices}")
        sharding.configure_cpu_devices(max(args.devices))
    for algo, churn, devices in [(a, c, d) for a in args.algos for c in args.churn
                                 for d in (args.devices or [None])]:
        result = bench(algo, args.env, args.num_envs, args.rollout_length, args.num_epochs,
                       args.num_minibatches, args.iterations, churn, devices)
        if args.json:
            print(json.dumps(result), flush=True)
        else:
            print(f"{algo:>10} ({churn} churn, {result['episode_ends_per_step']} ends/step): "
                  f"{result['steps_per_s']:>8} env steps/s end to end "
                  f"(iteration {result['iteration_s']:.3f} s = rollout {result['rollout_s']:.3f} s "
                  f"+ update {result['update_s']:.3f} s), compile {result['compile_s']:.1f} s, "
                  f"1e7 steps in {result['minutes_per_1e7_steps']:.1f} min", flush=True)


if __name__ == "__main__":
    main()
