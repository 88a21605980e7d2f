"""``python -m lstc_jax.train``: train PPO-LSTC (or a baseline) and evaluate it on the test maps.

With no flags it trains ``lstc`` on SafeDrive-v1 with the paper's settings (1e7 steps, 20,000 per
iteration) on the CPU. Every iteration's metrics go to ``OUT/metrics.csv`` and
``OUT/metrics.jsonl`` as they come; ``OUT/config.json`` records the configuration and
``OUT/checkpoint.msgpack`` the train state (every ``--checkpoint-every`` iterations, at the end,
on Ctrl-C, and, when a loss or parameter turns non-finite, the last good state). ``--resume OUT``
continues a run exactly where it stopped: the result equals the uninterrupted run's. At the end
the deterministic policy is evaluated on the env's test params and a table is printed and saved
to ``OUT/eval.txt`` and ``OUT/eval.json``.

Several processes (hosts) train one run together through ``jax.distributed``: start the same
command on every host with ``--coordinator-address HOST:PORT --num-processes N --process-id I``
(or the environment variables ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``,
``JAX_PROCESS_ID``) and an ``--out`` folder every host can reach. The envs are split over every
process's devices, each process steps its share, and only process 0 writes the run folder.

Exit status: 0 done, 1 stopped on a non-finite value, 2 bad flag or configuration, 130 Ctrl-C.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import jax

from lstc_jax import checkpoint as ckpt
from lstc_jax import compile_cache
from lstc_jax import config as cfg
from lstc_jax import sharding
from lstc_jax.env_factory import DEFAULT_TRAIN_MAPS, EnvSpec, make_env
from lstc_jax.evaluation import format_table, group_statistics
from lstc_jax.metrics_log import MetricsLog, NoLog
from lstc_jax import agents
from lstc_jax.agents import make_trainer
from lstc_jax.trainer import LOSS_METRICS, OnPolicyTrainer, iteration_key, run_keys

CONFIG_NAME = "config.json"
CONFIG_FORMAT = 4
#: Entries of the train state added by releases of this format: a checkpoint that lacks one
#: restores it from the configuration (``cfg.HYPERPARAMS_BEFORE_THEIR_FIELD``) or as a fresh
#: state has it (the observation as it is: the run trained without ``obs_normalization``).
ENTRIES_ADDED_OVER_RELEASES = (
    tuple(f"hparams/{name}" for name in cfg.HYPERPARAMS_BEFORE_THEIR_FIELD)
    + ("params/obs_mean", "params/obs_std", "obs_moments",
       "runner/env_state/env/ego/kin/brake_history",
       "runner/env_state/next_start/ego/kin/brake_history"))
# Run settings a resumed run may change: they do not alter what the iterations compute.
CHANGEABLE_ON_RESUME = frozenset(
    {"total_steps", "checkpoint_every", "eval_groups", "eval_episodes_per_group", "eval_max_steps"})
EVAL_KEY_INDEX = 2**31 - 1

STATIC_HELP = {
    "algo": "algorithm: " + "; ".join(f"{name} ({agents.REGISTRY[name].summary})"
                                      for name in cfg.ALGORITHMS),
    "num_envs": "environments stepped together",
    "rollout_length": "steps per env per iteration (batch = num_envs * rollout_length)",
    "num_epochs": "passes over the batch per iteration",
    "num_minibatches": "minibatches per epoch (must divide the batch)",
    "window_length": "n, steps in a short-term window (n+1 states)",
    "hidden_size": "units per hidden layer",
    "num_hidden_layers": "hidden layers per network",
    "cost_window_episodes": "finished episodes that J_c and the logged episode stats average over",
    "dual_optimizer": "multiplier optimiser: sgd (the paper's Eq. 10), adam (OmniSafe) or pid "
                      "(Stooke et al.; alpha is K_i)",
    "penalty_scale": "none (Eq. 16 as printed) or one_plus_lambda (divide by 1+lambda_l+lambda_s)",
    "cost_estimate": "J_c for the long-term dual step: episodes (finished-episode mean) or "
                     "batch_rate (batch cost per step x mean episode length)",
    "cost_normalization": "none, or running_std (costs seen by the cost critic divided by their "
                          "running std)",
    "validation_baseline": "none (Eq. 16's lambda_s B) or batch_mean (B centred over the "
                           "minibatch's windows)",
    "log_std_bound_dims": "leading action entries that final_log_std bounds (0: all; "
                          "SafeDrive: 1 bounds the steering only)",
    "obs_normalization": "none, or running (every network reads the observation minus its "
                         "running mean, over its running std)",
    "cost_advantage_normalization": "center (cost advantages minus their batch mean, OmniSafe) "
                                    "or standardize (also divided by their batch std, as the "
                                    "reward advantages are)",
}
STATIC_CHOICES = {"algo": cfg.ALGORITHMS, "dual_optimizer": cfg.DUAL_OPTIMIZERS,
                  "penalty_scale": cfg.PENALTY_SCALES, "cost_estimate": cfg.COST_ESTIMATES,
                  "cost_normalization": cfg.COST_NORMALIZATIONS,
                  "obs_normalization": cfg.OBS_NORMALIZATIONS,
                  "cost_advantage_normalization": cfg.COST_ADVANTAGE_NORMALIZATIONS,
                  "validation_baseline": cfg.VALIDATION_BASELINES}
HYPER_HELP = {
    "learning_rate": "Adam step size of policy, value and cost value nets",
    "validation_learning_rate": "Adam step size of the validation net",
    "gamma": "discount of rewards and costs",
    "gae_lambda": "GAE lambda",
    "value_target_lambda": "lambda of the value targets (0 = TD(0), Eqs. 17-18)",
    "clip_epsilon": "PPO ratio clip",
    "entropy_coef": "entropy bonus weight",
    "max_grad_norm": "gradient norm clip per network",
    "init_log_std": "initial log std of the Gaussian policy",
    "init_throttle_mean": "initial mean of the policy's throttle/brake action (0: zero-mean "
                          "start, which brakes on balance)",
    "lambda_s_init": "initial short-term multiplier",
    "lambda_l_init": "initial long-term multiplier",
    "alpha_s": "short-term dual step size",
    "alpha_l": "long-term dual step size (K_i of the pid optimiser)",
    "cost_limit": "b, bound on the mean episode cost",
    "validation_margin": "hinge margin of the validation loss (0 = Eqs. 11-12)",
    "pid_kp": "proportional gain of the pid dual optimiser",
    "pid_kd": "derivative gain of the pid dual optimiser",
    "lambda_max": "upper bound of both multipliers (inf: unbounded)",
    "exit_cost_scale": "factor on a road exit's cost as the cost critic sees it (1: the paper)",
    "lr_anneal_steps": "env steps over which the learning rates fall linearly to 0 "
                       "(0: constant)",
    "final_log_std": "bound on the policy's log std after log_std_anneal_steps, falling "
                     "linearly from init_log_std (inf: unbounded, the paper)",
    "final_log_std_rest": "the same bound on the action entries after log_std_bound_dims "
                          "(inf: unbounded)",
    "log_std_anneal_steps": "env steps over which the log std bounds fall to their final values",
    "dual_anneal_steps": "env steps over which both dual step sizes fall linearly to 0 "
                         "(0: constant, the paper)",
}
RUN_HELP = {
    "env": "environment (SafeDrive-v1, SafeDrive-v0, gymnax:<id>, probe:<name>)",
    "seed": "integer seed",
    "total_steps": "env steps to train for (rounded up to whole iterations)",
    "checkpoint_every": "iterations between checkpoints",
    "eval_groups": "evaluation groups (0 skips the evaluation)",
    "eval_episodes_per_group": "episodes per evaluation group",
    "eval_max_steps": "step cap of an evaluation episode",
    "train_maps": "SafeDrive only: maps in the training bank, 1-100 (the paper: 20)",
}


class NonFiniteError(RuntimeError):
    """A loss or parameter became NaN or infinite."""


def _int_arg(text: str) -> int:
    """An integer, also written like 1e7."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not value.is_integer():
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
    return int(value)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_config_flags(parser: argparse.ArgumentParser, float_nargs: str | None = None) -> None:
    """Add one flag per static, hyperparameter and run field; defaults are SUPPRESSed so the
    parsed namespace holds only what was typed. ``float_nargs="+"`` lets each float take a list
    (for sweeps)."""
    static_defaults = cfg.StaticConfig()
    group = parser.add_argument_group("algorithm and shapes")
    for field in dataclasses.fields(cfg.StaticConfig):
        default = getattr(static_defaults, field.name)
        kind = str if isinstance(default, str) else _int_arg
        choices = STATIC_CHOICES.get(field.name)
        group.add_argument(_flag(field.name), dest=field.name, type=kind, choices=choices,
                           help=f"{STATIC_HELP[field.name]} (default: {default})")
    group = parser.add_argument_group("hyperparameters (floats)")
    hyper_defaults = cfg.Hyperparams()
    for name in cfg.HYPERPARAM_NAMES:
        group.add_argument(_flag(name), dest=name, type=float, nargs=float_nargs,
                           help=f"{HYPER_HELP[name]} (default: {getattr(hyper_defaults, name)})")
    group = parser.add_argument_group("run")
    run_defaults = cfg.RunConfig()
    for field in dataclasses.fields(cfg.RunConfig):
        if float_nargs and field.name == "seed":
            continue
        default = getattr(run_defaults, field.name)
        kind = str if isinstance(default, str) else _int_arg
        group.add_argument(_flag(field.name), dest=field.name, type=kind,
                           help=f"{RUN_HELP[field.name]} (default: {default})")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m lstc_jax.train", argument_default=argparse.SUPPRESS,
        description="Train PPO-LSTC (or a baseline, --algo) and evaluate it on the test "
                    "maps. Defaults are the paper's.")
    add_config_flags(parser)
    parser.add_argument("--out", type=Path, help="run folder (default: runs/<algo>-seed<seed>-<time>)")
    parser.add_argument("--resume", type=Path, metavar="DIR",
                        help="continue the run in DIR from its checkpoint (its configuration is kept)")
    parser.add_argument("--no-progress", dest="no_progress", action="store_true",
                        help="no progress bar")
    add_devices_flag(parser)
    add_process_flags(parser)
    return parser


def add_process_flags(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group(
        "several processes (jax.distributed)", "run options, not part of the configuration: a "
        "run resumes on any process count")
    group.add_argument("--coordinator-address", metavar="HOST:PORT",
                       help="address of process 0, which coordinates (default: "
                            "$JAX_COORDINATOR_ADDRESS)")
    group.add_argument("--num-processes", type=_int_arg, metavar="N",
                       help="processes in the run (default: $JAX_NUM_PROCESSES, else 1)")
    group.add_argument("--process-id", type=_int_arg, metavar="I",
                       help="this process's index, 0 to N-1 (default: $JAX_PROCESS_ID)")


def _env_int(value: int | None, var: str) -> int | None:
    """``value``, else the integer in environment variable ``var`` (None when unset)."""
    if value is not None or not os.environ.get(var):
        return value
    try:
        return int(os.environ[var])
    except ValueError:
        raise ValueError(f"{var} must be an integer, got {os.environ[var]!r}") from None


def process_settings(given: dict[str, Any]) -> tuple[str, int, int] | None:
    """Pop the coordinator flags (falling back on ``sharding.PROCESS_ENV_VARS``); ``None`` for a
    one-process run, else ``(address, num_processes, process_id)``, checked."""
    address_var, count_var, index_var = sharding.PROCESS_ENV_VARS
    address = given.pop("coordinator_address", None) or os.environ.get(address_var)
    count = _env_int(given.pop("num_processes", None), count_var)
    index = _env_int(given.pop("process_id", None), index_var)
    if count is None or count == 1:
        return None
    if count < 1:
        raise ValueError(f"--num-processes must be at least 1, got {count}")
    if not address:
        raise ValueError(f"--coordinator-address (or {address_var}) is required with "
                         f"--num-processes {count}")
    if index is None or not 0 <= index < count:
        raise ValueError(f"--process-id must be in [0, {count - 1}] with --num-processes "
                         f"{count}, got {index}")
    if "out" not in given and "resume" not in given:
        raise ValueError("--out is required with --num-processes (every process must name the "
                         "same run folder)")
    return address, count, index


def add_devices_flag(parser: argparse.ArgumentParser,
                     what: str = "split the envs over N devices") -> None:
    parser.add_argument("--devices", type=_int_arg, metavar="N",
                        help=f"{what} (default: every visible device; on a CPU, N XLA host "
                             "devices are set up); not part of the run's configuration, so a "
                             "run resumes on any device count")


def setup_devices(given: dict[str, Any]) -> int | None:
    """Pop ``--devices`` from the parsed flags and, when given, set up that many CPU devices
    (before JAX's first computation: the command-line tools call this first)."""
    devices = given.pop("devices", None)
    if devices is not None:
        sharding.configure_cpu_devices(devices)
    return devices


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """A validated run: what to train, where, and whether it continues a checkpoint."""

    static: cfg.StaticConfig
    hparams: cfg.Hyperparams
    run: cfg.RunConfig
    out: Path
    resume: bool
    devices: int | None = None


def _split_given(given: dict[str, Any]):
    static = {f.name: given[f.name] for f in dataclasses.fields(cfg.StaticConfig) if f.name in given}
    hyper = {n: given[n] for n in cfg.HYPERPARAM_NAMES if n in given}
    run = {f.name: given[f.name] for f in dataclasses.fields(cfg.RunConfig) if f.name in given}
    return static, hyper, run


def read_config(directory: Path, any_format: bool = False
                ) -> tuple[cfg.StaticConfig, cfg.Hyperparams, cfg.RunConfig]:
    """The configuration stored in a run folder. Only ``any_format`` accepts a folder written in
    another format (readers of the network parameters alone, which every format shares)."""
    path = Path(directory) / CONFIG_NAME
    if not path.is_file():
        raise ValueError(f"--resume {directory}: no {CONFIG_NAME} there (not a run folder)")
    data = read_json_file(path)
    if data.get("format") != CONFIG_FORMAT and not any_format:
        raise ValueError(
            f"run folder {directory}: it was written in format {data.get('format')}, this "
            f"release reads format {CONFIG_FORMAT} only (its train state and env state differ)")
    try:
        hparams = {**cfg.HYPERPARAMS_BEFORE_THEIR_FIELD, **data["hparams"]}
        return (cfg.StaticConfig(**data["static"]), cfg.Hyperparams(**hparams),
                cfg.RunConfig(**data["run"]))
    except (KeyError, TypeError) as error:
        raise ValueError(f"--resume {directory}: unreadable {CONFIG_NAME} ({error})") from None


def env_config_dict(run: cfg.RunConfig) -> dict[str, Any] | None:
    """The static configuration of the run's env (JSON values), or None when the env has none
    (gymnax, probes)."""
    config = getattr(make_env(run.env, run.train_maps).env, "config", None)
    if config is None or not dataclasses.is_dataclass(config):
        return None
    return json.loads(json.dumps(dataclasses.asdict(config)))


def stored_env_config(directory: Path) -> dict[str, Any] | None:
    return read_json_file(Path(directory) / CONFIG_NAME).get("env_config")


def read_json_file(path: Path) -> dict[str, Any]:
    """The JSON object in ``path``; ``ValueError`` naming the file when it is not one."""
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a readable JSON file ({error})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: holds a JSON {type(data).__name__}, not an object")
    return data


def write_config(directory: Path, plan: RunPlan) -> None:
    data = {"format": CONFIG_FORMAT, "static": cfg.static_to_dict(plan.static),
            "hparams": cfg.hyperparams_to_dict(plan.hparams), "run": cfg.run_to_dict(plan.run),
            "env_config": env_config_dict(plan.run)}
    ckpt.atomic_write_bytes(Path(directory) / CONFIG_NAME, (json.dumps(data, indent=2) + "\n").encode())


def plan_from_args(given: dict[str, Any]) -> RunPlan:
    """Turn parsed flags into a validated ``RunPlan``; ``ValueError`` names what is wrong."""
    static_given, hyper_given, run_given = _split_given(given)
    if "resume" in given:
        directory = given["resume"]
        if "out" in given and Path(given["out"]) != Path(directory):
            raise ValueError("--out and --resume name different folders; a resumed run writes "
                             "into its own folder")
        static, hparams, run = read_config(directory)
        stored = {**cfg.static_to_dict(static), **cfg.hyperparams_to_dict(hparams),
                  **cfg.run_to_dict(run)}
        for name, value in {**static_given, **hyper_given, **run_given}.items():
            if name in CHANGEABLE_ON_RESUME:
                continue
            if value != stored[name]:
                raise ValueError(
                    f"{_flag(name)} {value} differs from the run in {directory} "
                    f"({stored[name]}); a resumed run keeps its configuration")
        stored_env = stored_env_config(directory)
        current_env = env_config_dict(run)
        if stored_env != current_env:
            changed = sorted(k for k in set(stored_env or {}) | set(current_env or {})
                             if (stored_env or {}).get(k) != (current_env or {}).get(k))
            raise ValueError(
                f"--resume {directory}: the env {run.env} is configured differently now than "
                f"when the run started (fields: {', '.join(changed) or 'all'}); a resumed run "
                "needs the env it was trained on")
        run = dataclasses.replace(
            run, **{k: v for k, v in run_given.items() if k in CHANGEABLE_ON_RESUME})
        if not ckpt.has_checkpoint(directory):
            raise ValueError(f"--resume {directory}: no {ckpt.CHECKPOINT_NAME} there")
        ckpt.read_payload(directory)  # a truncated or corrupt file stops here, before compiling
        out, resume = Path(directory), True
    else:
        static = cfg.for_algo(**{"algo": cfg.StaticConfig.algo, **static_given})
        hparams = cfg.Hyperparams(**hyper_given)
        run = cfg.RunConfig(**run_given)
        if "out" in given:
            out = Path(given["out"])
        else:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            out = Path("runs") / f"{static.algo}-seed{run.seed}-{stamp}"
        if ckpt.has_checkpoint(out):
            raise ValueError(f"--out {out} already holds a run; continue it with --resume {out}")
        resume = False
    cfg.validate_static(static)
    cfg.validate_hyperparams(hparams)
    cfg.validate_run(run, static)
    return RunPlan(static, hparams, run, out, resume)


_TRAINERS: dict[tuple[cfg.StaticConfig, str, int, int], OnPolicyTrainer] = {}


def get_trainer(static: cfg.StaticConfig, env_name: str, train_maps: int = DEFAULT_TRAIN_MAPS,
                devices: int | None = None) -> tuple[OnPolicyTrainer, EnvSpec]:
    """The trainer of a config and env on ``devices`` devices (every visible one when None),
    built (and compiled) once per process. ``ValueError`` when the envs do not split evenly."""
    mesh = sharding.env_mesh(devices, static.num_envs)
    spec = make_env(env_name, train_maps)
    key = (static, env_name, train_maps, 1 if mesh is None else mesh.size)
    if key not in _TRAINERS:
        _TRAINERS[key] = make_trainer(static, spec.env, spec.train_params, mesh)
    return _TRAINERS[key], spec


@dataclasses.dataclass
class RunResult:
    """What a finished (or stopped) run leaves: exit status, last state, evaluation."""

    status: int
    train_state: Any
    evaluation: dict[str, dict[str, float]] | None
    out: Path


def _number(value: float, digits: int) -> str:
    """``value`` with ``digits`` decimals; ``-`` while it is undefined (no episode finished)."""
    return "-" if not math.isfinite(value) else f"{value:.{digits}f}"


def _postfix(metrics: dict[str, float]) -> dict[str, str]:
    """The progress bar's metrics. ``J_c`` is the episode cost the long-term dual step sees
    (b itself until an episode has finished)."""
    return {
        "R": _number(metrics["episode_reward"], 1), "succ": _number(metrics["success_rate"], 2),
        "cost": _number(metrics["episode_cost"], 2), "J_c": _number(metrics["long_term_episode_cost"], 2),
        "feas": _number(metrics["feasible_state_rate"], 2),
        "cum_cost": _number(metrics["cumulative_cost"], 0), "lam_s": _number(metrics["lambda_s"], 3),
        "lam_l": _number(metrics["lambda_l"], 3),
    }


def _meta(plan: RunPlan, iteration: int) -> dict[str, Any]:
    return {"iteration": iteration, "format": CONFIG_FORMAT, "algo": plan.static.algo,
            "env": plan.run.env, "seed": plan.run.seed}


def _evaluate(trainer: OnPolicyTrainer, spec: EnvSpec, plan: RunPlan, state, loop_key) -> dict | None:
    run = plan.run
    if run.eval_groups == 0:
        return None
    results = trainer.evaluate(
        jax.device_get(state.params), jax.random.fold_in(loop_key, EVAL_KEY_INDEX), spec.test_params,
        run.eval_groups * run.eval_episodes_per_group, run.eval_max_steps)
    stats = group_statistics(results, run.eval_groups)
    table = format_table(stats, run.eval_groups, run.eval_episodes_per_group,
                         title=f"Evaluation of {plan.static.algo} on {spec.name} test params")
    print(table)
    (plan.out / "eval.txt").write_text(table + "\n")
    per_episode = {name: [float(x) for x in getattr(results, name)]
                   for name in ("reward", "cost", "length", "success")}
    ckpt.atomic_write_bytes(plan.out / "eval.json", json.dumps(
        {"groups": run.eval_groups, "episodes_per_group": run.eval_episodes_per_group,
         "statistics": stats, "episodes": per_episode}, indent=2).encode())
    return stats


def execute(plan: RunPlan, progress: bool = True) -> RunResult:
    """Train (or continue) the planned run, checkpointing and logging; then evaluate."""
    from tqdm import tqdm

    trainer, spec = get_trainer(plan.static, plan.run.env, plan.run.train_maps, plan.devices)
    writer = sharding.is_writer()
    progress = progress and writer
    if writer:
        plan.out.mkdir(parents=True, exist_ok=True)
        if not plan.resume:
            write_config(plan.out, plan)
    init_key, loop_key = run_keys(plan.run.seed)
    state = trainer.init(init_key, plan.hparams)
    if plan.static.uses_short_term and trainer.reports_feasibility is False:
        print(f"warning: {spec.name} reports no 'feasibility' in its info: every window is "
              "unlabelled and the validation net is never trained", file=sys.stderr)
    if plan.resume:
        state, _ = ckpt.load_checkpoint(plan.out, state, quiet=True,  # warned when planned
                                        entries_from_template=ENTRIES_ADDED_OVER_RELEASES)
        state = trainer.place(state)
    start = int(state.iteration)
    batch = plan.static.batch_size
    num_iterations = max(math.ceil(plan.run.total_steps / batch), start)
    log = (MetricsLog(plan.out, keep_through_iteration=start if plan.resume else None)
           if writer else NoLog())
    bar = tqdm(total=num_iterations * batch, initial=start * batch, unit="step", unit_scale=True,
               disable=not progress, dynamic_ncols=True)
    started = time.perf_counter()
    saved_iteration = start if plan.resume else -1
    try:
        for i in range(start, num_iterations):
            tick = time.perf_counter()
            new_state, metrics = trainer.iteration(state, iteration_key(loop_key, i))
            metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
            seconds = time.perf_counter() - tick
            if not (metrics["params_finite"] and metrics["losses_finite"]):
                bad = [k for k in LOSS_METRICS if not math.isfinite(metrics[k])]
                if not metrics["params_finite"]:
                    bad.append("network parameters")
                if saved_iteration != i:
                    ckpt.save_checkpoint(plan.out, state, _meta(plan, i))
                raise NonFiniteError(
                    f"stopping: non-finite {', '.join(bad)} in iteration {i + 1} (env steps "
                    f"{i * batch}..{(i + 1) * batch}); the last good state (after iteration {i}) "
                    f"is kept in {plan.out / ckpt.CHECKPOINT_NAME}")
            row = {"iteration": i + 1, "env_steps": (i + 1) * batch, **metrics,
                   "iteration_s": seconds, "steps_per_s": batch / seconds,
                   "wall_s": time.perf_counter() - started}
            # Row first, then the state: a Ctrl-C between the two checkpoints the state before
            # this iteration, whose row a resume drops and writes again (never a state without
            # its row).
            log.write(row)
            state = new_state
            if i == start and progress:
                bar.write(f"first iteration (compile included): {seconds:.1f} s")
            bar.set_postfix(_postfix(metrics), refresh=False)
            bar.update(batch)
            if (i + 1) % plan.run.checkpoint_every == 0:
                ckpt.save_checkpoint(plan.out, state, _meta(plan, i + 1))
                saved_iteration = i + 1
    except KeyboardInterrupt:
        done = int(state.iteration)
        ckpt.save_checkpoint(plan.out, state, _meta(plan, done))
        bar.close()
        log.close()
        if writer:
            print(f"\ninterrupted after iteration {done}; checkpoint saved in {plan.out}; "
                  f"continue with: python -m lstc_jax.train --resume {plan.out}", file=sys.stderr)
        return RunResult(130, state, None, plan.out)
    except NonFiniteError as error:
        bar.close()
        log.close()
        print(str(error), file=sys.stderr)
        return RunResult(1, state, None, plan.out)
    bar.close()
    log.close()
    if saved_iteration != int(state.iteration):
        ckpt.save_checkpoint(plan.out, state, _meta(plan, int(state.iteration)))
    stats = _evaluate(trainer, spec, plan, state, loop_key) if writer else None
    return RunResult(0, state, stats, plan.out)


def main(argv: Sequence[str] | None = None) -> int:
    given = vars(build_parser().parse_args(argv))
    compile_cache.enable()
    progress = not given.pop("no_progress", False)
    try:
        processes = process_settings(given)
        devices = setup_devices(given)
        if processes is not None:
            sharding.initialize_processes(*processes)
            devices = jax.device_count()  # the mesh spans every process's devices
        plan = dataclasses.replace(plan_from_args(given), devices=devices)
        get_trainer(plan.static, plan.run.env, plan.run.train_maps, plan.devices)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if processes is not None:
        from jax.experimental import multihost_utils

        # Every process has checked the run folder before process 0 writes into it.
        multihost_utils.sync_global_devices("lstc_jax.train: run planned")
    if not sharding.is_writer():
        return execute(plan, progress=False).status
    print(f"training {plan.static.algo} on {plan.run.env}: {plan.static.num_envs} envs x "
          f"{plan.static.rollout_length} steps per iteration, {plan.run.total_steps:g} steps; "
          f"writing to {plan.out}", file=sys.stderr)
    return execute(plan, progress=progress).status


if __name__ == "__main__":
    sys.exit(main())
