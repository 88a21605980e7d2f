"""``python -m lstc_jax.sweep``: many seeds and float hyperparameter values as one ``jit(vmap)``.

Every float hyperparameter flag takes one or more values; ``--seeds`` takes one or more seeds.
The members are the Cartesian product (seeds x values of each flag), all trained together by one
compiled, vmapped iteration (the static flags, e.g. ``--algo`` or ``--num-envs``, are shared).
A member computes what a single ``python -m lstc_jax.train`` run with its seed and values
computes (up to float rounding of batched matrix products).

Writes into ``--out``: ``sweep.json`` (the members), ``member_<i>.csv`` and ``member_<i>.jsonl``
(each member's per-iteration metrics), ``summary.csv`` and ``summary.txt`` (final training
metrics and the test evaluation of every member). A member whose loss or parameters turn
non-finite is reported (iteration named) and marked in the summary; the others go on.

Example::

    python -m lstc_jax.sweep --seeds 0 1 2 --cost-limit 0.5 1 2 --total-steps 2e6
"""
from __future__ import annotations

import argparse
import csv
import io
import itertools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lstc_jax import compile_cache
from lstc_jax import config as cfg
from lstc_jax import sharding
from lstc_jax.checkpoint import atomic_write_bytes
from lstc_jax.evaluation import group_statistics, make_evaluator
from lstc_jax.metrics_log import MetricsLog
from lstc_jax.train import (EVAL_KEY_INDEX, _split_given, add_config_flags, add_devices_flag,
                            get_trainer, setup_devices)
from lstc_jax.trainer import iteration_key, run_keys

SUMMARY_METRICS = ("episode_reward", "episode_cost", "success_rate", "feasible_state_rate",
                   "cumulative_cost", "lambda_s", "lambda_l")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m lstc_jax.sweep", argument_default=argparse.SUPPRESS,
        description="Train seeds x hyperparameter values together in one jit(vmap(...)).")
    parser.add_argument("--seeds", type=int, nargs="+", help="seeds (default: 0)")
    add_config_flags(parser, float_nargs="+")
    parser.add_argument("--out", type=Path, help="sweep folder (default: runs/sweep-<algo>-<time>)")
    parser.add_argument("--no-progress", dest="no_progress", action="store_true")
    add_devices_flag(parser, "place the members across N devices, each training its share whole")
    return parser


def sweep_members(seeds: Sequence[int], grid: dict[str, Sequence[float]]) -> list[dict[str, Any]]:
    """Cartesian product as a list of ``{"seed": s, name: value, ...}``, seeds outermost."""
    names = list(grid)
    members = []
    for seed in seeds:
        for values in itertools.product(*(grid[n] for n in names)):
            members.append({"seed": int(seed), **{n: float(v) for n, v in zip(names, values)}})
    return members


def stacked_hyperparams(members: list[dict[str, Any]]) -> cfg.Hyperparams:
    """(M,) float32 arrays, the defaults where a member does not set a value."""
    defaults = cfg.Hyperparams()
    return cfg.Hyperparams(**{
        name: jnp.asarray([m.get(name, getattr(defaults, name)) for m in members], jnp.float32)
        for name in cfg.HYPERPARAM_NAMES})


def run_sweep(
    static: cfg.StaticConfig, run: cfg.RunConfig, members: list[dict[str, Any]], out: Path,
    progress: bool = True, devices: int | None = None,
) -> list[dict[str, Any]]:
    """Train every member together, the members placed across ``devices`` devices (when None:
    as many visible devices as split the members evenly); returns one summary row per member."""
    from tqdm import tqdm

    cfg.validate_static(static)
    cfg.validate_run(run, static)
    hparams = cfg.validate_hyperparams(stacked_hyperparams(members))
    mesh = sharding.member_mesh(devices, len(members))
    trainer, spec = get_trainer(static, run.env, run.train_maps, devices=1)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "sweep.json", json.dumps({
        "static": cfg.static_to_dict(static), "run": cfg.run_to_dict(run), "members": members,
    }, indent=2).encode())

    # Members are initialised one by one with the single-run init (compiled once) and stacked:
    # the state then equals a single run's exactly, and a vmapped init is avoided (its batched
    # orthogonal initialisers, i.e. batched LAPACK QRs, deadlock XLA:CPU on 2 cores).
    member_keys = [run_keys(m["seed"]) for m in members]
    loop_keys = jnp.stack([loop_key for _, loop_key in member_keys])
    states = [trainer.init(init_key, jax.tree_util.tree_map(lambda x: x[m], hparams))
              for m, (init_key, _) in enumerate(member_keys)]
    state = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *states)
    del states
    state, loop_keys = sharding.split_leading_axis((state, loop_keys), mesh)
    step = jax.jit(jax.vmap(trainer.iteration_impl, in_axes=(0, 0, None)))
    keys_of = jax.jit(jax.vmap(iteration_key, in_axes=(0, None)))

    logs = [MetricsLog(out, None, stem=f"member_{i:03d}") for i in range(len(members))]
    num_iterations = math.ceil(run.total_steps / static.batch_size)
    batch = static.batch_size
    diverged: dict[int, int] = {}
    final: list[dict[str, float]] = [{} for _ in members]
    bar = tqdm(total=num_iterations * batch * len(members), unit="step", unit_scale=True,
               disable=not progress, dynamic_ncols=True)
    started = time.perf_counter()
    try:
        for i in range(num_iterations):
            tick = time.perf_counter()
            state, metrics = step(state, keys_of(loop_keys, i), spec.train_params)
            metrics = jax.device_get(metrics)
            seconds = time.perf_counter() - tick
            for m, log in enumerate(logs):
                row = {k: float(v[m]) for k, v in metrics.items()}
                if m not in diverged and not (row["params_finite"] and row["losses_finite"]):
                    diverged[m] = i + 1
                    print(f"member {m} ({members[m]}): non-finite loss or parameters in "
                          f"iteration {i + 1}", file=sys.stderr)
                log.write({"iteration": i + 1, "env_steps": (i + 1) * batch, **row,
                           "iteration_s": seconds, "wall_s": time.perf_counter() - started})
                final[m] = row
            bar.update(batch * len(members))
    except KeyboardInterrupt:
        print("\ninterrupted; writing the summary of the iterations done", file=sys.stderr)
    bar.close()
    for log in logs:
        log.close()

    evaluations = [None] * len(members)
    if run.eval_groups > 0:
        episodes = run.eval_groups * run.eval_episodes_per_group
        evaluate = jax.jit(jax.vmap(
            make_evaluator(trainer.policy(), spec.env, episodes, run.eval_max_steps),
            in_axes=(0, 0, None)))
        eval_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(loop_keys, EVAL_KEY_INDEX)
        results = jax.device_get(evaluate(state.params, eval_keys, spec.test_params))
        for m in range(len(members)):
            member_results = jax.tree_util.tree_map(lambda x: np.asarray(x)[m], results)
            evaluations[m] = group_statistics(member_results, run.eval_groups)

    summary = []
    for m, member in enumerate(members):
        row = {"member": m, **member}
        row.update({f"final_{k}": final[m].get(k, math.nan) for k in SUMMARY_METRICS})
        row["diverged_at_iteration"] = diverged.get(m, 0)
        if evaluations[m] is not None:
            for name, stat in evaluations[m].items():
                row[f"eval_{name}_mean"] = stat["mean"]
                row[f"eval_{name}_std"] = stat["std"]
        summary.append(row)
    _write_summary(out, summary)
    return summary


def _write_summary(out: Path, rows: list[dict[str, Any]]) -> None:
    columns = list(dict.fromkeys(k for row in rows for k in row))
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(columns)
    for row in rows:
        writer.writerow([row.get(c, "") for c in columns])
    atomic_write_bytes(out / "summary.csv", text.getvalue().encode())
    shown = [c for c in columns if not c.endswith("_std") and c != "member"]
    widths = [max(len(c), 10) for c in shown]
    lines = ["  ".join(c.rjust(w) for c, w in zip(shown, widths))]
    for row in rows:
        cells = []
        for c, w in zip(shown, widths):
            value = row.get(c, "")
            cells.append((f"{value:.4g}" if isinstance(value, float) else str(value)).rjust(w))
        lines.append("  ".join(cells))
    table = "\n".join(lines)
    (out / "summary.txt").write_text(table + "\n")
    print(table)


def main(argv: Sequence[str] | None = None) -> int:
    given = vars(build_parser().parse_args(argv))
    compile_cache.enable()
    progress = not given.pop("no_progress", False)
    try:
        devices = setup_devices(given)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    seeds = given.pop("seeds", [0])
    out = given.pop("out", None)
    static_given, hyper_given, run_given = _split_given(given)
    try:
        static = cfg.for_algo(**{"algo": cfg.StaticConfig.algo, **static_given})
        run = cfg.RunConfig(**run_given)
        members = sweep_members(seeds, hyper_given)
        for seed in seeds:
            cfg.validate_run(cfg.RunConfig(**{**run_given, "seed": seed}), static)
        if out is None:
            out = Path("runs") / f"sweep-{static.algo}-{time.strftime('%Y%m%d-%H%M%S')}"
        cfg.validate_static(static)
        cfg.validate_hyperparams(stacked_hyperparams(members))
        sharding.member_mesh(devices, len(members))
        get_trainer(static, run.env, run.train_maps, devices=1)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"sweep of {len(members)} members ({static.algo} on {run.env}), writing to {out}",
          file=sys.stderr)
    run_sweep(static, run, members, Path(out), progress=progress, devices=devices)
    return 0


if __name__ == "__main__":
    sys.exit(main())
