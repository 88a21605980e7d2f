"""Configuration of the PPO-LSTC trainer: static shapes, sweepable hyperparameters, run control.

Three objects, each with one job:

* ``StaticConfig`` fixes every array shape and the algorithm; changing it means a new compile.
* ``Hyperparams`` is a ``flax.struct`` pytree of float32 scalars. It lives inside the train state,
  so a sweep batches it with ``jax.vmap`` and one compile serves every member.
* ``RunConfig`` controls the Python loop around the jitted iteration (length, seed, checkpoints,
  evaluation); it never reaches the compiled code.

Every ``validate_*`` function raises ``ValueError`` naming the field and the allowed range, and is
called before anything is compiled.

The paper's defaults, the choices where it is silent and every deviation, with the reasons and
measurements: ``docs/trainer-decisions.md``.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
from flax import struct

from lstc_jax import agents
from lstc_jax.dual import COST_ESTIMATES, DUAL_OPTIMIZERS
from lstc_jax.env_factory import DEFAULT_TRAIN_MAPS
from lstc_jax.losses import PENALTY_SCALES, VALIDATION_BASELINES

#: The algorithms registered when the package loads (``lstc_jax.agents``; more may be registered).
ALGORITHMS = tuple(agents.REGISTRY)
COST_NORMALIZATIONS = ("none", "running_std")
OBS_NORMALIZATIONS = ("none", "running")
COST_ADVANTAGE_NORMALIZATIONS = ("center", "standardize")


@dataclasses.dataclass(frozen=True)
class StaticConfig:
    """Everything that fixes an array shape or the algorithm (changing it recompiles).

    Attributes:
      algo: a name in the registry ``lstc_jax.agents`` (``ALGORITHMS``). ``ppo``: no constraint.
        ``ppo_lag``: long-term constraint only (cost value net, lambda_l); ``cppo_pid``: the same
        with the pid dual optimiser; ``trpo_lag``: TRPO with the long-term constraint.
        ``lstc``: both constraints (the paper). ``lstc_short``: short-term constraint only
        (validation net, lambda_s), an ablation the paper lacks.
      num_envs: environments stepped together (B).
      rollout_length: steps per environment per iteration (T); the batch is B*T env steps.
      num_epochs: passes over the batch per iteration.
      num_minibatches: minibatches per epoch; must divide B*T.
      window_length: n, the number of steps in a short-term window tau^n = (s_t, ..., s_{t+n}),
        which therefore holds n+1 states.
      hidden_size: width of each hidden layer of every network.
      num_hidden_layers: hidden layers of every network.
      cost_window_episodes: how many recently finished episodes J_c (and the logged episode
        statistics) average over.
      dual_optimizer: ``"sgd"`` (the paper's Eq. 10 step), ``"adam"`` (OmniSafe, SafePO) or
        ``"pid"`` (Stooke et al.'s PID Lagrangian) for both multipliers; see ``lstc_jax.dual``.
      cost_estimate: the J_c the long-term dual step compares with b: ``"episodes"`` (mean cost
        of the last ``cost_window_episodes`` finished episodes, OmniSafe) or ``"batch_rate"``
        (the batch's cost per step times the window's mean episode length, so unfinished
        episodes count as they pay).
      validation_baseline: ``"none"`` (Eq. 16's ``lambda_s * B(tau^n)`` as printed) or
        ``"batch_mean"`` (B minus its mean over the minibatch's in-range windows, as the cost
        advantages are centred: a B that is negative on most windows otherwise adds a positive
        constant to every advantage, which PPO's clipped epochs turn into a shrinking policy
        std).
      cost_normalization: ``"none"`` or ``"running_std"`` (OmniSafe's ``cost_normalize``: the
        per-step costs that the cost value net and the cost advantages see are divided by
        their running standard deviation; J_c stays in raw cost units).
      cost_advantage_normalization: ``"center"`` (OmniSafe's ``standardized_cost_adv``: the
        cost advantages minus their batch mean, in cost units, while the reward advantages are
        standardised) or ``"standardize"`` (the cost advantages standardised too, so that
        ``lambda_l`` weighs one standard deviation of each against the other).
      penalty_scale: ``"none"`` (Eq. 16 as printed) or ``"one_plus_lambda"`` (OmniSafe: the
        penalised advantage divided by ``1 + lambda_l + lambda_s``).
      log_std_bound_dims: how many leading action entries the log std bound
        (``Hyperparams.final_log_std``) holds down; 0, the default, means all of them. On
        SafeDrive (actions ``[steering, throttle/brake]``) 1 bounds the steering only. The
        entries after them take ``Hyperparams.final_log_std_rest``.
      obs_normalization: ``"none"`` (the networks read the observation as it is, the paper) or
        ``"running"`` (OmniSafe's ``obs_normalize``, Brax's ``normalize_observations``: every
        network reads each feature minus its running mean over the training observations so
        far, divided by their running standard deviation; updated after each iteration's
        epochs).
    """

    algo: str = "lstc"
    num_envs: int = 500
    rollout_length: int = 40
    num_epochs: int = 5
    num_minibatches: int = 8
    window_length: int = 5
    hidden_size: int = 64
    num_hidden_layers: int = 2
    cost_window_episodes: int = 100
    dual_optimizer: str = "adam"
    penalty_scale: str = "one_plus_lambda"
    cost_estimate: str = "episodes"
    cost_normalization: str = "none"
    validation_baseline: str = "none"
    log_std_bound_dims: int = 0
    obs_normalization: str = "none"
    cost_advantage_normalization: str = "center"

    @property
    def batch_size(self) -> int:
        """Env steps per iteration, B*T."""
        return self.num_envs * self.rollout_length

    @property
    def minibatch_size(self) -> int:
        return self.batch_size // self.num_minibatches

    @property
    def uses_long_term(self) -> bool:
        """Whether the cost value net and lambda_l are active."""
        return agents.get_spec(self.algo).long_term

    @property
    def uses_short_term(self) -> bool:
        """Whether the validation net and lambda_s are active."""
        return agents.get_spec(self.algo).short_term


@struct.dataclass
class Hyperparams:
    """Sweepable float hyperparameters; every leaf is a float32 scalar (a batch of them in a sweep).

    Attributes:
      learning_rate: Adam step size of the policy, value and cost value nets.
      validation_learning_rate: Adam step size of the validation net B_phi.
      gamma: discount of rewards and costs.
      gae_lambda: GAE lambda of the reward and cost advantages.
      value_target_lambda: lambda of the value and cost value targets (0: Eqs. 17-18's TD(0)).
      clip_epsilon: PPO ratio clip.
      entropy_coef: weight of the policy entropy bonus.
      max_grad_norm: global gradient-norm clip, per network.
      init_log_std: initial log standard deviation of the Gaussian policy.
      init_throttle_mean: initial mean of the policy's throttle/brake action (the env's
        ``throttle_action`` entry; envs without one start every mean at 0). At 0, a zero-mean
        Gaussian throttle brakes on balance in SafeDrive (as in MetaDrive, a unit of brake
        decelerates 6-16 times as hard as a unit of throttle accelerates), so the car stands;
        0.5 starts it rolling forward on average.
      lambda_s_init: initial short-term multiplier.
      lambda_l_init: initial long-term multiplier.
      alpha_s: short-term dual step size.
      alpha_l: long-term dual step size (the integral gain K_i of the pid optimiser).
      cost_limit: b, the bound on the mean episode cost (cost units per episode).
      validation_margin: hinge margin of the validation loss (0: Eqs. 11-12 as printed).
      lambda_max: upper bound of both multipliers (OmniSafe's ``lagrangian_upper_bound``;
        ``inf``, the default, leaves them unbounded as the paper does).
      pid_kp, pid_kd: proportional and derivative gains of the pid dual optimiser (OmniSafe's
        CPPO-PID defaults; unused by sgd and adam).
      exit_cost_scale: factor on the cost of a step that leaves the road, as the cost value net
        and the cost advantages see it (1: the env's cost, the paper). J_c, the logged costs and
        the cumulative training cost stay in the env's cost units.
      lr_anneal_steps: env steps over which every network's learning rate falls linearly to 0
        (OmniSafe's ``linear_lr_decay``, CleanRL's ``anneal_lr``); 0 holds the rates constant.
        The default is the paper's budget of 1e7 steps, fixed rather than tied to a run's
        ``total_steps`` so that a run resumed with a larger ``total_steps`` continues exactly;
        give a longer run its own length here.
      final_log_std: the policy's log standard deviation at most, once
        ``log_std_anneal_steps`` env steps have passed; the bound falls linearly from
        ``init_log_std`` at step 0 to this value then, and stays there (at
        ``log_std_anneal_steps`` 0 it stays at ``init_log_std``). ``inf``, the default, leaves
        the learned log std unbounded, as the paper does.
      final_log_std_rest: the same bound for the action entries after the first
        ``StaticConfig.log_std_bound_dims`` (unused where that is 0, which bounds every entry
        by ``final_log_std``); it falls on the same schedule. ``inf``, the default, leaves them
        unbounded.
      log_std_anneal_steps: env steps over which those bounds fall (unused at ``inf``).
      dual_anneal_steps: env steps over which both dual step sizes (``alpha_l``, ``alpha_s``;
        K_i of the pid optimiser) fall linearly to 0, as the learning rates do over
        ``lr_anneal_steps``: the two-timescale schedule of RCPO (Tessler et al., 2019), whose
        multiplier settles as the policy does. The default is the paper's budget, 1e7 (a
        deviation); 0 holds them constant, as the paper does.
    """

    learning_rate: Any = 3e-4
    validation_learning_rate: Any = 3e-4
    gamma: Any = 0.99
    gae_lambda: Any = 0.95
    value_target_lambda: Any = 0.95
    clip_epsilon: Any = 0.2
    entropy_coef: Any = 0.0
    max_grad_norm: Any = 0.5
    init_log_std: Any = -0.5
    init_throttle_mean: Any = 0.5
    lambda_s_init: Any = 2.0
    lambda_l_init: Any = 0.1
    alpha_s: Any = 0.0
    alpha_l: Any = 0.025
    cost_limit: Any = 1.5
    validation_margin: Any = 1.0
    pid_kp: Any = 0.1
    pid_kd: Any = 0.01
    lambda_max: Any = math.inf
    exit_cost_scale: Any = 10.0
    lr_anneal_steps: Any = 1e7
    final_log_std: Any = math.inf
    final_log_std_rest: Any = math.inf
    log_std_anneal_steps: Any = 1e7
    dual_anneal_steps: Any = 1e7


HYPERPARAM_NAMES = tuple(f.name for f in dataclasses.fields(Hyperparams))

#: Hyperparameters added after run folders of the same format were written, with the value such
#: a folder's run used: a run without the field resumes, and is evaluated, as it was trained.
HYPERPARAMS_BEFORE_THEIR_FIELD = {"exit_cost_scale": 1.0, "final_log_std": math.inf,
                                  "final_log_std_rest": math.inf,
                                  "log_std_anneal_steps": 1e7, "init_throttle_mean": 0.0,
                                  "dual_anneal_steps": 0.0}

# Allowed range of each float: (low, high, low_inclusive, high_inclusive).
HYPERPARAM_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "learning_rate": (0.0, 1.0, False, True),
    "validation_learning_rate": (0.0, 1.0, False, True),
    "gamma": (0.0, 1.0, True, True),
    "gae_lambda": (0.0, 1.0, True, True),
    "value_target_lambda": (0.0, 1.0, True, True),
    "clip_epsilon": (0.0, 1.0, False, False),
    "entropy_coef": (0.0, math.inf, True, False),
    "max_grad_norm": (0.0, math.inf, False, False),
    "init_log_std": (-10.0, 2.0, True, True),
    "init_throttle_mean": (-1.0, 1.0, True, True),
    "lambda_s_init": (0.0, math.inf, True, False),
    "lambda_l_init": (0.0, math.inf, True, False),
    "alpha_s": (0.0, math.inf, True, False),
    "alpha_l": (0.0, math.inf, True, False),
    "cost_limit": (0.0, math.inf, True, False),
    "validation_margin": (0.0, math.inf, True, False),
    "pid_kp": (0.0, math.inf, True, False),
    "pid_kd": (0.0, math.inf, True, False),
    "lambda_max": (0.0, math.inf, False, True),
    "exit_cost_scale": (0.0, math.inf, True, False),
    "lr_anneal_steps": (0.0, math.inf, True, False),
    "final_log_std": (-10.0, math.inf, True, True),
    "final_log_std_rest": (-10.0, math.inf, True, True),
    "log_std_anneal_steps": (0.0, math.inf, True, False),
    "dual_anneal_steps": (0.0, math.inf, True, False),
}


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Control of the Python loop around the compiled iteration.

    Attributes:
      env: environment name for ``lstc_jax.env_factory.make_env``.
      seed: integer seed of the run (network init, env resets, sampling).
      total_steps: env steps to train for; rounded up to whole iterations.
      checkpoint_every: iterations between checkpoints (one is also written at the end, on
        Ctrl-C and before stopping on a non-finite value).
      eval_groups: evaluation groups (paper: 10; 30 by default, the paper's protocol three times
        over: the success of one policy over one 200-episode set ranged from 0.57 to 0.725 with
        the evaluation seed).
      eval_episodes_per_group: episodes per group (paper: 20).
      eval_max_steps: step cap of one evaluation episode (SafeDrive truncates at 1000 itself).
      train_maps: maps in a SafeDrive env's training bank (the paper: 20; at most 100, so that
        the training seeds ``1000 .. 1000+train_maps-1`` stay below the test seeds from 1100).
    """

    env: str = "SafeDrive-v1"
    seed: int = 0
    total_steps: int = 10_000_000
    checkpoint_every: int = 10
    eval_groups: int = 30
    eval_episodes_per_group: int = 20
    eval_max_steps: int = 1000
    train_maps: int = DEFAULT_TRAIN_MAPS


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _require_int(name: str, value: Any, low: int, high: int | None = None) -> None:
    if not _is_int(value) or value < low or (high is not None and value > high):
        allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an integer {allowed}, got {value!r}")


def validate_static(config: StaticConfig) -> StaticConfig:
    """Check every static field; returns ``config`` or raises ``ValueError`` naming the field."""
    if not isinstance(config.algo, str) or config.algo not in agents.REGISTRY:
        raise ValueError(f"algo must be one of {', '.join(agents.REGISTRY)}, got {config.algo!r}")
    for name, value in agents.REGISTRY[config.algo].static_overrides:
        if getattr(config, name) != value:
            raise ValueError(f"{name} must be {value!r} for algo {config.algo} (it defines the "
                             f"algorithm), got {getattr(config, name)!r}")
    _require_int("num_envs", config.num_envs, 1)
    _require_int("rollout_length", config.rollout_length, 1)
    _require_int("num_epochs", config.num_epochs, 1)
    _require_int("num_minibatches", config.num_minibatches, 1, config.batch_size)
    if config.batch_size % config.num_minibatches:
        raise ValueError(
            f"num_minibatches must divide the batch num_envs*rollout_length = "
            f"{config.num_envs}*{config.rollout_length} = {config.batch_size}, "
            f"got {config.num_minibatches}"
        )
    _require_int("window_length", config.window_length, 1, config.rollout_length)
    _require_int("hidden_size", config.hidden_size, 1)
    _require_int("num_hidden_layers", config.num_hidden_layers, 1)
    _require_int("cost_window_episodes", config.cost_window_episodes, 1)
    _require_int("log_std_bound_dims", config.log_std_bound_dims, 0)
    for name, allowed in (("dual_optimizer", DUAL_OPTIMIZERS),
                          ("penalty_scale", PENALTY_SCALES),
                          ("cost_estimate", COST_ESTIMATES),
                          ("cost_normalization", COST_NORMALIZATIONS),
                          ("obs_normalization", OBS_NORMALIZATIONS),
                          ("cost_advantage_normalization", COST_ADVANTAGE_NORMALIZATIONS),
                          ("validation_baseline", VALIDATION_BASELINES)):
        if getattr(config, name) not in allowed:
            raise ValueError(f"{name} must be one of {', '.join(allowed)}, "
                             f"got {getattr(config, name)!r}")
    return config


def for_algo(algo: str, **fields: Any) -> StaticConfig:
    """``StaticConfig(algo=algo, **fields)`` with the fields the algorithm fixes filled in
    (``cppo_pid``: ``dual_optimizer="pid"``) where ``fields`` leaves them out."""
    overrides = dict(agents.get_spec(algo).static_overrides) if algo in agents.REGISTRY else {}
    return StaticConfig(algo=algo, **{**overrides, **fields})


def _check_float(name: str, value: Any) -> None:
    low, high, low_inclusive, high_inclusive = HYPERPARAM_RANGES[name]
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a real number, got {value!r}") from None
    above = number >= low if low_inclusive else number > low
    below = number <= high if high_inclusive else number < high
    finite = math.isfinite(number) or (number == math.inf and high == math.inf and high_inclusive)
    if not (finite and above and below):
        interval = f"{'[' if low_inclusive else '('}{low}, {high}{']' if high_inclusive else ')'}"
        kind = "number" if high == math.inf and high_inclusive else "finite number"
        raise ValueError(f"{name} must be a {kind} in {interval}, got {value!r}")


def validate_hyperparams(hparams: Hyperparams) -> Hyperparams:
    """Check every float (each entry of it, for a sweep's batch); raise ``ValueError`` naming it."""
    for name in HYPERPARAM_NAMES:
        values = jnp.ravel(jnp.asarray(getattr(hparams, name))).tolist()
        if not values:
            raise ValueError(f"{name} has no value")
        for value in values:
            _check_float(name, value)
    return hparams


def validate_run(run: RunConfig, static: StaticConfig) -> RunConfig:
    """Check the loop settings (``static`` is accepted for checks that relate the two)."""
    if not isinstance(run.env, str) or not run.env:
        raise ValueError(f"env must be a non-empty name, got {run.env!r}")
    _require_int("seed", run.seed, 0, 2**31 - 1)
    _require_int("total_steps", run.total_steps, 1)
    _require_int("checkpoint_every", run.checkpoint_every, 1)
    _require_int("eval_groups", run.eval_groups, 0)
    _require_int("eval_episodes_per_group", run.eval_episodes_per_group, 1)
    _require_int("eval_max_steps", run.eval_max_steps, 1)
    _require_int("train_maps", run.train_maps, 1, 100)
    del static
    return run


def hyperparams_as_float32(hparams: Hyperparams) -> Hyperparams:
    """The same values as strongly typed float32 arrays (weak types would retrace the iteration)."""
    return Hyperparams(
        **{name: jnp.asarray(getattr(hparams, name), dtype=jnp.float32) for name in HYPERPARAM_NAMES}
    )


def hyperparams_to_dict(hparams: Hyperparams) -> dict[str, float]:
    """Plain Python floats, for JSON."""
    return {name: float(getattr(hparams, name)) for name in HYPERPARAM_NAMES}


def static_to_dict(config: StaticConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def run_to_dict(run: RunConfig) -> dict[str, Any]:
    return dataclasses.asdict(run)
