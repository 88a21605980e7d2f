"""The shared core of every on-policy agent: one jitted training iteration (paper Alg. 1).

``OnPolicyTrainer(config, env, env_params, spec)`` builds, for one static config and one
environment:

* ``init(key, hparams) -> TrainState``: fresh networks, optimiser states, reset envs, multipliers.
* ``iteration(train_state, key) -> (train_state, metrics)``: collect B*T env steps with
  ``lax.scan``, compute GAE for reward and cost, cut the short-term windows, take both dual steps
  (first, as Alg. 1 does), then the agent's own update (``optimise``), all in one compiled
  function (compiled once: every leaf of the state keeps its dtype and shape).
* ``collect`` and ``update``: the two halves, jitted separately, for benchmarks.

An algorithm is a subclass in ``lstc_jax/agents/<name>/agent.py`` that implements ``optimise``
(and, for the short-term constraint, ``short_term_inputs``), registered in ``lstc_jax.agents``;
``make_trainer(config, env, env_params)`` builds the one ``config.algo`` names. The registry's
``long_term`` / ``short_term`` flags say which constraints the shared part runs. Unused networks
still have (untouched) parameters so every algorithm's state has the same layout.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from envs.core import Environment
from envs.wrappers import AutoResetBatch
from lstc_jax import agents, dual, episodes, evaluation, losses, networks, rollout, running_moments
from lstc_jax import sharding, windows
from lstc_jax.config import Hyperparams, StaticConfig, hyperparams_as_float32, validate_static
from lstc_jax.gae import generalized_advantages

LOSS_METRICS = ("policy_loss", "value_loss", "cost_value_loss", "validation_loss")


@struct.dataclass
class OptimizerStates:
    """optax states of the four networks' optimisers."""

    policy: Any
    value: Any
    cost_value: Any
    validation: Any


@struct.dataclass
class TrainState:
    """Everything one training run carries between iterations (a pytree; checkpointed whole).

    Attributes:
      params: network parameters.
      opt_states: optimiser states.
      runner: the batched envs, their current observations and running episode sums.
      episodes: the last K finished episodes (J_c and logged episode statistics).
      dual_l, dual_s: the multipliers with their optimiser moments (``lstc_jax.dual``; value 0
        for the constraints an algorithm lacks); ``lambda_l`` / ``lambda_s`` read the values.
      hparams: the run's hyperparameters (float32 scalars; batched in a sweep).
      cost_moments: running moments of the per-step training cost (``cost_normalization``).
      obs_moments: running per-feature moments of the training observations, (D,)
        (``obs_normalization``; the networks read them through ``params.obs_mean/obs_std``).
      cumulative_cost: () float32 cost paid over all training steps so far.
      env_steps: () int32 training env steps so far.
      iteration: () int32 completed iterations.
    """

    params: networks.NetworkParams
    opt_states: OptimizerStates
    runner: rollout.EnvRunner
    episodes: episodes.EpisodeWindow
    dual_l: dual.DualState
    dual_s: dual.DualState
    hparams: Hyperparams
    cost_moments: running_moments.RunningMoments
    obs_moments: running_moments.RunningMoments
    cumulative_cost: jax.Array
    env_steps: jax.Array
    iteration: jax.Array

    @property
    def lambda_l(self) -> jax.Array:
        return self.dual_l.value

    @property
    def lambda_s(self) -> jax.Array:
        return self.dual_s.value


@struct.dataclass
class Batch:
    """One iteration's training data, flat over the N = T*B steps.

    Attributes:
      obs: (N, D); raw_action: (N, A); old_log_prob: (N,).
      advantage: (N,) standardised reward advantage; cost_advantage: (N,) centred cost advantage.
      value_target, cost_value_target: (N,) TD(lambda_v) targets.
      windows: (N, n+1, D) short-term windows, or None without the short-term constraint.
      window_label: (N,) int32 in {-1, 0, +1}; window_in_range: (N,) bool.
    """

    obs: jax.Array
    raw_action: jax.Array
    old_log_prob: jax.Array
    advantage: jax.Array
    cost_advantage: jax.Array
    value_target: jax.Array
    cost_value_target: jax.Array
    windows: Any
    window_label: jax.Array
    window_in_range: jax.Array


def learner_costs(cost: jax.Array, out_of_road: jax.Array, exit_cost_scale: jax.Array) -> jax.Array:
    """The per-step costs the cost value net and the cost advantages learn from, (T, B).

    A step that leaves the road has its cost multiplied by ``exit_cost_scale``. An exit ends the
    episode, so in the env's own costs it also ends every later cost: with a scale of 1 a
    constrained policy can lower its cost-to-go by leaving the road before a contact.
    """
    return jnp.where(out_of_road, cost * exit_cost_scale, cost)


#: Least standard deviation an observation feature is divided by (``obs_normalization``): a
#: feature that barely varies in training (SafeDrive's lie in [0, 1]) is scaled up 100 times at
#: most.
OBS_STD_FLOOR = 1e-2


def learning_rate_scale(env_steps: jax.Array, anneal_steps: jax.Array) -> jax.Array:
    """The factor () on every network's learning rate (over ``lr_anneal_steps``) and on the dual
    step sizes (over ``dual_anneal_steps``) after ``env_steps`` training steps: linear from 1 at
    step 0 to 0 at ``anneal_steps`` (OmniSafe's ``linear_lr_decay``, CleanRL's ``anneal_lr``); 1
    throughout where ``anneal_steps`` is 0."""
    progress = env_steps.astype(jnp.float32) / jnp.maximum(anneal_steps, 1.0)
    return jnp.where(anneal_steps > 0, jnp.clip(1.0 - progress, 0.0, 1.0), 1.0)


def log_std_bound(env_steps: jax.Array, init_log_std: jax.Array, final_log_std: jax.Array,
                  anneal_steps: jax.Array) -> jax.Array:
    """The bound () on the policy's log std after ``env_steps`` training steps: linear from
    ``init_log_std`` at step 0 to ``final_log_std`` at ``anneal_steps`` and constant after
    (``init_log_std`` throughout where ``anneal_steps`` is 0); ``inf`` where ``final_log_std``
    is ``inf`` (no bound)."""
    progress = 1.0 - learning_rate_scale(env_steps, anneal_steps)
    bounded = init_log_std + (jnp.minimum(final_log_std, 1e30) - init_log_std) * progress
    return jnp.where(jnp.isinf(final_log_std), jnp.inf, bounded)


def bound_log_std(log_std: jax.Array, bound: jax.Array, rest_bound: jax.Array,
                  bound_dims: int) -> jax.Array:
    """``log_std`` (A,) with its first ``bound_dims`` entries (all where 0) held at most at
    ``bound`` () and the others at most at ``rest_bound`` () (``inf``: not held)."""
    dims = bound_dims or log_std.shape[-1]
    leading = jnp.arange(log_std.shape[-1]) < dims
    return jnp.minimum(log_std, jnp.where(leading, bound, rest_bound))


def make_optimizer(learning_rate: jax.Array, max_grad_norm: jax.Array) -> optax.GradientTransformation:
    """Global-norm clip then Adam (eps 1e-5, as CleanRL/PureJaxRL); both may be traced values."""
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(learning_rate, eps=1e-5))


def adam_step(group_params, grads, opt_state, learning_rate, max_grad_norm):
    """One clipped Adam step of one network (``make_optimizer``); ``(params, opt_state)``."""
    optimizer = make_optimizer(learning_rate, max_grad_norm)
    updates, opt_state = optimizer.update(grads, opt_state, group_params)
    return optax.apply_updates(group_params, updates), opt_state


def shuffled_minibatches(key: jax.Array, batch, batch_size: int, num_minibatches: int):
    """``batch`` (leaves (N, ...)) permuted by ``key`` and cut into (num_minibatches, N/M, ...)."""
    order = jax.random.permutation(key, batch_size)
    return jax.tree_util.tree_map(
        lambda x: x[order].reshape((num_minibatches, -1) + x.shape[1:]), batch)


def _all_finite(tree: Any) -> jax.Array:
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves]))


def flatten_steps(x: jax.Array) -> jax.Array:
    """(T, B, ...) -> (T*B, ...), time-major (oldest step first)."""
    return x.reshape((-1,) + x.shape[2:])


@struct.dataclass
class ShortTermInputs:
    """What the short-term constraint takes from a rollout (zeros and ``None`` without it).

    Attributes:
      violation: () E[B_phi] over the in-range windows, the short-term dual step's violation.
      accuracy: () the validation net's accuracy on the labelled windows.
      windows: (T*B, n+1, D) the windows of the batch, or ``None``.
    """

    violation: jax.Array
    accuracy: jax.Array
    windows: Any


class OnPolicyTrainer:
    """The jitted training functions for one static config and one environment.

    Args:
      config: the static config (validated here, before anything compiles).
      env: an ``envs.core.Environment`` whose state has a ``key`` field.
      env_params: the env's params used for training (e.g. ``env.default_params``).
      spec: the algorithm's ``lstc_jax.agents.AgentSpec`` (which constraints it has).

    Subclasses implement ``optimise`` (and ``short_term_inputs`` where ``spec.short_term``).
    """

    def __init__(self, config: StaticConfig, env: Environment, env_params: Any,
                 spec: agents.AgentSpec, mesh: jax.sharding.Mesh | None = None):
        self.config = validate_static(config)
        if config.log_std_bound_dims > env.action_size:
            raise ValueError(f"log_std_bound_dims must be in [0, {env.action_size}] (the env's "
                             f"action size; 0: all), got {config.log_std_bound_dims}")
        self.spec = spec
        self.long_term = spec.long_term
        self.short_term = spec.short_term
        self.env = env
        self.mesh = mesh
        self.env_params = sharding.replicate(env_params, mesh)
        self.batched_env = AutoResetBatch(env, config.num_envs)
        self.networks = networks.make_networks(config, env.action_size)
        self._init_jit = jax.jit(self.init_impl)
        self._iteration_jit = jax.jit(self.iteration_impl)
        self._collect_jit = jax.jit(self.collect_impl)
        self._update_jit = jax.jit(self.update_impl)
        self._evaluators: dict[tuple[int, int, str], Any] = {}
        self._reports_feasibility: bool | None = None

    # ----------------------------------------------------------------------------- public API
    def init(self, key: jax.Array, hparams: Hyperparams) -> TrainState:
        """Fresh train state for PRNG ``key`` and ``hparams`` (validate them first)."""
        return self.place(self._init_jit(key, hyperparams_as_float32(hparams), self.env_params))

    def place(self, train_state: TrainState) -> TrainState:
        """``train_state`` on the trainer's devices (the env batch split over them); a state
        read back from a checkpoint goes through here."""
        return sharding.place_train_state(train_state, self.mesh)

    def iteration(self, train_state: TrainState, key: jax.Array) -> tuple[TrainState, dict]:
        """One training iteration; ``metrics`` is a dict of () arrays."""
        return self._iteration_jit(train_state, key, self.env_params)

    def collect(self, train_state: TrainState, key: jax.Array):
        """The rollout half of an iteration: ``(runner, transitions)``."""
        return self._collect_jit(train_state, key, self.env_params)

    def update(self, train_state: TrainState, runner, transitions, key: jax.Array):
        """The update half of an iteration (the key is the iteration's update key)."""
        return self._update_jit(train_state, runner, transitions, key)

    def evaluate(
        self, params: networks.NetworkParams, key: jax.Array, env_params: Any, num_episodes: int,
        max_steps: int, policy: str = "mean",
    ) -> evaluation.EpisodeResults:
        """Evaluation of ``num_episodes`` episodes with one of ``networks.EVAL_POLICIES`` (the
        clipped mean action by default; numpy results, see ``lstc_jax.evaluation``); compiled
        once per (num_episodes, max_steps, policy)."""
        size = (num_episodes, max_steps, policy)
        if size not in self._evaluators:
            self._evaluators[size] = jax.jit(evaluation.make_evaluator(
                self.policy(policy), self.env, num_episodes, max_steps))
        return jax.device_get(self._evaluators[size](params, key, env_params))

    def policy(self, policy: str = "mean"):
        """The agent's policy function for evaluation and export: ``act(params, obs, key) ->
        action`` (obs (B, D) -> (B, A)), one of ``networks.EVAL_POLICIES`` (the clipped mean
        action by default; the key is used only by ``"sample"``)."""
        return networks.policy_fn(self.networks, policy)

    def export_policy(self, path, params: networks.NetworkParams, metadata: dict | None = None):
        """Write the portable numpy policy (``lstc_jax.portable_policy``) of ``params``."""
        from lstc_jax.portable_policy import export_policy

        return export_policy(path, params.policy_mean, params.policy_log_std,
                             self.env.observation_size, self.env.action_size, metadata=metadata,
                             obs_mean=params.obs_mean, obs_std=params.obs_std)

    @property
    def reports_feasibility(self) -> bool | None:
        """Whether the env's info carries ``feasibility`` labels; known (a static, trace-time
        fact) once ``init`` has been traced, ``None`` before."""
        return self._reports_feasibility

    def initial_action_mean(self, hparams: Hyperparams) -> jax.Array:
        """(A,): ``init_throttle_mean`` at the env's ``throttle_action`` entry, 0 elsewhere (and
        everywhere for an env that names no throttle)."""
        mean = jnp.zeros((self.env.action_size,), jnp.float32)
        throttle = getattr(self.env, "throttle_action", None)
        if throttle is None:
            return mean
        return mean.at[throttle].set(hparams.init_throttle_mean)

    # ------------------------------------------------------------------------ implementations
    def init_impl(self, key: jax.Array, hparams: Hyperparams, env_params: Any) -> TrainState:
        config = self.config
        key_net, key_env = jax.random.split(key)
        params = networks.init_network_params(
            self.networks, key_net, self.env.observation_size, self.env.action_size,
            hparams.init_log_std, self.initial_action_mean(hparams),
        )
        template = make_optimizer(1.0, 1.0)  # optax states do not depend on the step sizes
        opt_states = OptimizerStates(
            policy=template.init((params.policy_mean, params.policy_log_std)),
            value=template.init(params.value),
            cost_value=template.init(params.cost_value),
            validation=template.init(params.validation),
        )
        env_state, timestep = self.batched_env.reset(key_env, env_params)
        self._reports_feasibility = rollout.has_info_field(timestep.info, "feasibility")
        zero = jnp.float32(0.0)
        return TrainState(
            params=params,
            opt_states=opt_states,
            runner=sharding.constrain_env_axis(rollout.start_runner(env_state, timestep),
                                               self.mesh),
            episodes=episodes.empty_window(config.cost_window_episodes),
            dual_l=dual.init_dual(hparams.lambda_l_init if self.long_term else zero),
            dual_s=dual.init_dual(hparams.lambda_s_init if self.short_term else zero),
            hparams=hparams,
            cost_moments=running_moments.empty_moments(),
            obs_moments=running_moments.empty_moments((self.env.observation_size,)),
            cumulative_cost=zero,
            env_steps=jnp.int32(0),
            iteration=jnp.int32(0),
        )

    def collect_impl(self, train_state: TrainState, key: jax.Array, env_params: Any):
        def act(params, obs, step_key):
            return networks.sample_action(self.networks, params, obs, step_key)

        runner, transitions = rollout.collect_rollout(
            self.batched_env, env_params, act, train_state.params, train_state.runner, key,
            self.config.rollout_length,
        )
        return (sharding.constrain_env_axis(runner, self.mesh),
                sharding.constrain_env_axis(transitions, self.mesh, axis=1))

    def iteration_impl(self, train_state: TrainState, key: jax.Array, env_params: Any):
        key_collect, key_update = jax.random.split(key)
        runner, transitions = self.collect_impl(train_state, key_collect, env_params)
        return self.update_impl(train_state, runner, transitions, key_update)

    def update_impl(
        self, train_state: TrainState, runner: rollout.EnvRunner, transitions: rollout.Transition,
        key: jax.Array,
    ) -> tuple[TrainState, dict]:
        config, nets = self.config, self.networks
        hp, params = train_state.hparams, train_state.params
        done = transitions.done

        # --- advantages and targets (rollout-time parameters) ---------------------------------
        values = nets.state_value(params, transitions.obs)
        next_values = nets.state_value(params, transitions.final_obs)
        reward_gae = lambda lam: generalized_advantages(
            transitions.reward, values, next_values, transitions.terminated, done, hp.gamma, lam)
        advantage = reward_gae(hp.gae_lambda)
        value_target = reward_gae(hp.value_target_lambda) + values
        learner_cost = learner_costs(transitions.cost, transitions.out_of_road, hp.exit_cost_scale)
        cost_moments = running_moments.update(train_state.cost_moments, learner_cost)
        if config.cost_normalization == "running_std":
            critic_cost = learner_cost / running_moments.standard_deviation(cost_moments)
        else:
            critic_cost = learner_cost
        if self.long_term:
            cost_values = nets.state_cost_value(params, transitions.obs)
            next_cost_values = nets.state_cost_value(params, transitions.final_obs)
            cost_gae = lambda lam: generalized_advantages(
                critic_cost, cost_values, next_cost_values, transitions.terminated, done,
                hp.gamma, lam)
            cost_advantage = cost_gae(hp.gae_lambda)
            cost_value_target = cost_gae(hp.value_target_lambda) + cost_values
        else:
            cost_advantage = jnp.zeros_like(advantage)
            cost_value_target = jnp.zeros_like(advantage)

        # --- short-term windows -----------------------------------------------------------------
        n = config.window_length
        in_range = windows.window_in_range(done, n)
        label = windows.window_labels(transitions.obs_label, transitions.next_label, in_range, n)
        short = self.short_term_inputs(params, transitions, label, in_range)

        # --- episode statistics and dual steps (first, as in Alg. 1) -----------------------------
        flat = flatten_steps
        episode_window = episodes.push_episodes(
            train_state.episodes, flat(done), flat(transitions.episode_return),
            flat(transitions.episode_cost), flat(transitions.episode_length),
            flat(transitions.success),
        )
        sums = episodes.window_sums(episode_window)
        if config.cost_estimate == "batch_rate":
            episode_cost = dual.batch_rate_cost_estimate(
                transitions.cost, sums["length"], episode_window.count, hp.cost_limit)
        else:
            episode_cost = dual.episode_cost_estimate(
                sums["cost"], episode_window.count, hp.cost_limit)
        dual_l, dual_s = train_state.dual_l, train_state.dual_s
        dual_scale = learning_rate_scale(train_state.env_steps, hp.dual_anneal_steps)
        if self.long_term:
            dual_l = dual.dual_step(dual_l, episode_cost - hp.cost_limit, hp.alpha_l * dual_scale,
                                    config.dual_optimizer, hp.pid_kp, hp.pid_kd, hp.lambda_max)
        if self.short_term:
            dual_s = dual.dual_step(dual_s, short.violation, hp.alpha_s * dual_scale,
                                    config.dual_optimizer, hp.pid_kp, hp.pid_kd, hp.lambda_max)
        lambda_l, lambda_s = dual_l.value, dual_s.value

        batch = Batch(
            obs=flat(transitions.obs),
            raw_action=flat(transitions.raw_action),
            old_log_prob=flat(transitions.log_prob),
            advantage=losses.standardize(flat(advantage)),
            cost_advantage=(losses.standardize(flat(cost_advantage))
                            if config.cost_advantage_normalization == "standardize"
                            else flat(cost_advantage) - jnp.mean(cost_advantage)),
            value_target=flat(value_target),
            cost_value_target=flat(cost_value_target),
            windows=short.windows,
            window_label=flat(label),
            window_in_range=flat(in_range),
        )

        new_params, new_opt, stats = self.optimise(train_state, batch, lambda_l, lambda_s, key)
        env_steps = train_state.env_steps + config.batch_size
        new_params = new_params.replace(policy_log_std=bound_log_std(
            new_params.policy_log_std,
            log_std_bound(env_steps, hp.init_log_std, hp.final_log_std, hp.log_std_anneal_steps),
            log_std_bound(env_steps, hp.init_log_std, hp.final_log_std_rest,
                          hp.log_std_anneal_steps),
            config.log_std_bound_dims))

        # --- bookkeeping ------------------------------------------------------------------------
        step_cost = jnp.sum(transitions.cost)
        cumulative_cost = train_state.cumulative_cost + step_cost
        means = episodes.window_means(episode_window)
        reached = transitions.next_label
        params_finite = _all_finite(new_params)
        losses_finite = jnp.all(jnp.isfinite(jnp.stack([stats[k] for k in LOSS_METRICS])))
        metrics = {
            **stats,
            "episode_reward": means["return"],
            "episode_cost": means["cost"],
            "episode_length": means["length"],
            "success_rate": means["success"],
            "episodes_in_window": episode_window.count.astype(jnp.float32),
            "episodes_finished": jnp.sum(done).astype(jnp.float32),
            "feasible_state_rate": jnp.mean((reached == windows.FEASIBLE).astype(jnp.float32)),
            "infeasible_state_rate": jnp.mean((reached == windows.INFEASIBLE).astype(jnp.float32)),
            "labelled_window_fraction": jnp.mean((label != 0).astype(jnp.float32)),
            "validation_accuracy": short.accuracy,
            "short_term_violation": short.violation,
            "long_term_episode_cost": episode_cost,
            "advantage_std": jnp.std(advantage),
            "cost_advantage_std": jnp.std(cost_advantage),
            "lambda_l": lambda_l,
            "lambda_s": lambda_s,
            "iteration_cost": step_cost,
            "cumulative_cost": cumulative_cost,
            "cost_rate": cumulative_cost / env_steps.astype(jnp.float32),
            "reset_repeats": jnp.sum(runner.env_state.repeats).astype(jnp.float32),
            "params_finite": params_finite.astype(jnp.float32),
            "losses_finite": losses_finite.astype(jnp.float32),
        }
        obs_moments = train_state.obs_moments
        if config.obs_normalization == "running":
            # After the epochs, so that they read the batch as the rollout's policy did.
            obs_moments = running_moments.update(obs_moments, transitions.obs)
            new_params = new_params.replace(
                obs_mean=obs_moments.mean,
                obs_std=running_moments.standard_deviation(obs_moments, OBS_STD_FLOOR))
        new_state = train_state.replace(
            params=new_params,
            opt_states=new_opt,
            runner=runner,
            episodes=episode_window,
            dual_l=dual_l,
            dual_s=dual_s,
            cost_moments=cost_moments,
            obs_moments=obs_moments,
            cumulative_cost=cumulative_cost,
            env_steps=env_steps,
            iteration=train_state.iteration + 1,
        )
        return new_state, metrics


    # ------------------------------------------------------------------ what agents implement
    def short_term_inputs(self, params: networks.NetworkParams, transitions: rollout.Transition,
                          label: jax.Array, in_range: jax.Array) -> ShortTermInputs:
        """The short-term constraint's view of a rollout; ``label`` and ``in_range`` (T, B) are
        the windows' labels and validity. Without the constraint: zeros and no windows."""
        del params, transitions, label, in_range
        return ShortTermInputs(jnp.float32(0.0), jnp.float32(0.0), None)

    def optimise(self, train_state: TrainState, batch: Batch, lambda_l: jax.Array,
                 lambda_s: jax.Array, key: jax.Array):
        """The agent's update of its networks from one batch, with the multipliers of this
        iteration. Returns ``(params, opt_states, stats)``, ``stats`` a dict of () arrays with
        at least ``LOSS_METRICS``, ``entropy``, ``approx_kl`` and ``clip_fraction``."""
        raise NotImplementedError


def iteration_key(run_key: jax.Array, iteration: int | jax.Array) -> jax.Array:
    """The PRNG key of iteration ``iteration`` of a run: a pure function of both, so a resumed
    run draws exactly what the uninterrupted one would have."""
    return jax.random.fold_in(run_key, iteration)


def run_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """``(init_key, run_key)`` of a run with integer ``seed``."""
    init_key, loop_key = jax.random.split(jax.random.PRNGKey(seed))
    return init_key, loop_key
