"""Configuration of the PPO-LSTC trainer: static shapes, sweepable hyperparameters, run control.

Three objects, each with one job:

* ``StaticConfig`` fixes every array shape and the algorithm; changing it means a new compile.
* ``Hyperparams`` is a ``flax.struct`` pytree of float32 scalars. It lives inside the train state,
  so a sweep batches it with ``jax.vmap`` and one compile serves every member.
* ``RunConfig`` controls the Python loop around the jitted iteration (length, seed, checkpoints,
  evaluation); it never reaches the compiled code.

Every ``validate_*`` function raises ``ValueError`` naming the field and the allowed range, and is
called before anything is compiled.

Paper defaults (Hu et al., "Long and Short-Term Constraints Driven Safe RL for Autonomous
Driving", Table "Hyperparameters"): 2x64 tanh networks, lr 3e-4 for the policy, value and
validation nets, gamma 0.99, 20,000 environment steps per iteration ("batch size"),
lambda_s init 0.5, lambda_l init 0.1, alpha_s 0.01, alpha_l 0.025, n = 5, 1e7 steps in total.

Where the paper is silent, and what we chose (and why):

* ``clip_epsilon = 0.2``, ``gae_lambda = 0.95``, ``max_grad_norm = 0.5``, Adam with eps 1e-5,
  ``entropy_coef = 0``: the defaults of the PPO paper, CleanRL and PureJaxRL (continuous control).
* ``num_epochs = 5`` and ``num_minibatches = 8`` (minibatches of 2,500 steps, 40 Adam steps per
  iteration): between Brax/PureJaxRL's 4 epochs and CleanRL's 10. On a 2-core CPU the update is
  compute bound (LSTC trains four networks, one of them on 294-d windows), and 10 epochs would
  cost about 0.5 s more per 20,000-step iteration. Minibatches are far larger than CleanRL's 64
  because per-step overhead dominates small ones on a CPU.
* Batch layout 500 envs x 40 steps = 20,000 steps: the simulator gets faster with more envs; the
  paper states only the total.
* ``value_target_lambda = 0.95`` (a deviation, see below): Eqs. 17-18 regress V and V^c onto
  the one-step TD target ``r + gamma * V(s')``, which is the lambda-return target at lambda = 0
  (``--value-target-lambda 0`` restores it). 0.95 gives CleanRL's GAE returns.
* Reward advantages standardised over the batch, cost advantages only centred: OmniSafe and
  SafePO (``safe-rl.md`` section 2). No observation normalisation (SafeDrive observations already
  lie in [0, 1]) and no reward scaling.
* Gaussian policy with a state-independent learned log-std, initialised at -0.5 (std 0.61) as
  Spinning Up and safety-starter-agents do; actions are sampled unsquashed and clipped to
  [-1, 1] before they reach the env (CleanRL, SB3); the log-probability is that of the
  unclipped sample. Evaluation uses the mean action, clipped.
* Separate networks (no shared torso), orthogonal init (sqrt 2 hidden, 0.01 policy output,
  1.0 value outputs) as CleanRL. The validation net B_phi is the same 2x64 tanh MLP over the
  flattened window of n+1 observations.
* ``cost_limit = 1.5`` (b, in cost units per episode): the paper gives none. OmniSafe's
  SafeMetaDrive config uses 0, which makes lambda_l grow for as long as any cost occurs. b = 1
  is the cost of a single road exit, so leaving the road meets it exactly. The last release's
  b = 3 left room for a driving policy (one cone passed costs 4-17 steps) but let the test cost
  settle near 4.5; over 3 seeds at 1e7 steps b = 1.5 cut LSTC's test cost by about 1 per
  episode and its training cost by 18%, for about 0.1 success (README, *Does it learn?*).
* J_c is the mean cost of the last ``cost_window_episodes = 100`` finished episodes (OmniSafe's
  window). Before any episode has finished, J_c is taken to equal b, so the long-term dual step
  is a no-op instead of a NaN (the OmniSafe bug in ``safe-rl.md`` section 4).
* ``cost_estimate = "episodes"`` and ``cost_normalization = "none"`` (OmniSafe's J_c and its
  default outside SafeMetaDrive). ``--cost-estimate batch_rate`` takes J_c as the batch's cost
  per step times the mean episode length, so episodes that are still paying count at once;
  ``--cost-normalization running_std`` divides the costs the cost critic sees by their running
  standard deviation (OmniSafe's SafeMetaDrive config sets ``cost_normalize``). ``--dual-optimizer
  pid`` is Stooke et al.'s PID Lagrangian with ``alpha`` as K_i and ``--pid-kp``, ``--pid-kd``
  (OmniSafe's CPPO-PID gains 0.1 and 0.01).
* The short-term violation driving lambda_s is the batch mean of B_phi over every window that
  stays inside one episode and one rollout: the gradient of Eq. 9 with respect to lambda_s, as
  Eq. 10 steps it (lambda_s falls when the batch is judged feasible, never below 0).
* Both dual steps run at the start of the update, before the networks (Alg. 1), with B_phi of
  the parameters that collected the batch.
* ``validation_margin = 1`` (a deviation): Eqs. 11-12 as printed hinge at 0, and B = 0 on
  every window is then a zero-loss solution, so the short-term penalty ``lambda_s * B`` did
  nothing. A margin m trains B <= -m on feasible and B >= m on infeasible windows (an SVM's
  hinge); ``--validation-margin 0`` restores the printed losses.

Deviations from the paper made so that it learns, each a flag that restores the paper (the
README lists them with their ablation):

* ``alpha_s = 0``: lambda_s is held at its initial value (``--alpha-s 0.01`` restores Table II's
  dual step). With the step, E[B] < 0 as soon as most windows are feasible, so lambda_s fell to
  0 within about 50 iterations and the short-term term stopped acting (training feasible-state
  rate 0.46 against 0.83 held, 6e6 steps, seed 0).
* ``exit_cost_scale = 10`` and ``lambda_s_init = 2`` (Table II: 0.5), together: a road exit ends
  the episode and with it every later cost, so with the env's exit cost of 1 a Lagrangian
  learner is paid to leave the road before a contact, and it learned to (a third of the test
  episodes ended off the road, and PPO-Lag's more). Seen by the cost critic as 10, an exit is
  dearer than most contacts; that alone turned the exits into contacts (LSTC seed 0, 1e7 steps:
  success 0.67 -> 0.81, cost 2.64 -> 4.08), and lambda_s 2 instead of 0.5 makes the short-term
  term avoid them (0.69 and 2.41; sampled actions 0.80 and 1.98; the penalty is divided by
  1 + lambda_l + lambda_s, so at lambda_l near 4 a lambda_s of 0.5 weighed 0.09). Over 3 seeds:
  LSTC 0.69 -> 0.79 success, cost 2.50 -> 2.74; PPO-Lag 0.37 -> 0.86, cost 2.69 -> 2.71 (README).
  ``--exit-cost-scale 1 --lambda-s-init 0.5`` restores both.
* ``dual_optimizer = "adam"`` (OmniSafe, SafePO) instead of Eq. 10's plain gradient step
  (``--dual-optimizer sgd``): with the plain step an episode cost of 100 against b = 1 moved
  lambda_l by 2.5 per iteration.
* ``penalty_scale = "one_plus_lambda"`` (OmniSafe): the penalised advantage of Eq. 16 divided by
  ``1 + lambda_l + lambda_s`` (``--penalty-scale none`` restores Eq. 16).
* ``value_target_lambda = 0.95`` and ``validation_margin = 1``, above.
* ``lr_anneal_steps = 1e7``: every learning rate falls linearly to 0 over the paper's 1e7 steps
  (OmniSafe's ``linear_lr_decay``, CleanRL's ``anneal_lr``; the paper gives no schedule). With
  constant rates (``--lr-anneal-steps 0``) the evaluation cost of LSTC seed 0 at 1e7 steps was
  7.10 +- 7.47 against 3.53 +- 1.57 annealed (success 0.725 both).
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax.numpy as jnp
from flax import struct

from lstc_jax.dual import COST_ESTIMATES, DUAL_OPTIMIZERS
from lstc_jax.env_factory import DEFAULT_TRAIN_MAPS
from lstc_jax.losses import PENALTY_SCALES, VALIDATION_BASELINES

ALGORITHMS = ("ppo", "ppo_lag", "lstc", "lstc_short")
COST_NORMALIZATIONS = ("none", "running_std")


@dataclasses.dataclass(frozen=True)
class StaticConfig:
    """Everything that fixes an array shape or the algorithm (changing it recompiles).

    Attributes:
      algo: one of ``ALGORITHMS``. ``ppo``: no constraint. ``ppo_lag``: long-term constraint only
        (cost value net, lambda_l). ``lstc``: both constraints (the paper). ``lstc_short``:
        short-term constraint only (validation net, lambda_s), an ablation the paper lacks.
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
      penalty_scale: ``"none"`` (Eq. 16 as printed) or ``"one_plus_lambda"`` (OmniSafe: the
        penalised advantage divided by ``1 + lambda_l + lambda_s``).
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
        return self.algo in ("ppo_lag", "lstc")

    @property
    def uses_short_term(self) -> bool:
        """Whether the validation net and lambda_s are active."""
        return self.algo in ("lstc", "lstc_short")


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


HYPERPARAM_NAMES = tuple(f.name for f in dataclasses.fields(Hyperparams))

#: Hyperparameters added after run folders of the same format were written, with the value such
#: a folder's run used: a run without the field resumes, and is evaluated, as it was trained.
HYPERPARAMS_BEFORE_THEIR_FIELD = {"exit_cost_scale": 1.0}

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
    if config.algo not in ALGORITHMS:
        raise ValueError(f"algo must be one of {', '.join(ALGORITHMS)}, got {config.algo!r}")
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
    for name, allowed in (("dual_optimizer", DUAL_OPTIMIZERS),
                          ("penalty_scale", PENALTY_SCALES),
                          ("cost_estimate", COST_ESTIMATES),
                          ("cost_normalization", COST_NORMALIZATIONS),
                          ("validation_baseline", VALIDATION_BASELINES)):
        if getattr(config, name) not in allowed:
            raise ValueError(f"{name} must be one of {', '.join(allowed)}, "
                             f"got {getattr(config, name)!r}")
    return config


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
