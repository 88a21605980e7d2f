"""The four networks of the method (paper Fig. 2): policy, value, cost value, validation.

All are MLPs of ``num_hidden_layers`` x ``hidden_size`` tanh units (paper: 2 x 64), separate
(no shared torso). The policy is a diagonal Gaussian whose mean comes from its MLP and whose
log standard deviation is a learned, state-independent vector. The validation net B_phi reads a
window of n+1 observations flattened to one vector and returns a scalar: B <= 0 means "the
window stays in the feasible set" (Eq. 8_2).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
from flax import struct

from lstc_jax.config import StaticConfig

LOG_2PI = math.log(2.0 * math.pi)


class MLP(nn.Module):
    """tanh MLP with orthogonal init; ``output_scale`` is the gain of the last layer."""

    hidden_sizes: Sequence[int]
    output_size: int
    output_scale: float

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden_sizes:
            x = nn.Dense(
                width, kernel_init=nn.initializers.orthogonal(math.sqrt(2.0)),
                bias_init=nn.initializers.zeros,
            )(x)
            x = jnp.tanh(x)
        return nn.Dense(
            self.output_size, kernel_init=nn.initializers.orthogonal(self.output_scale),
            bias_init=nn.initializers.zeros,
        )(x)


@struct.dataclass
class NetworkParams:
    """Parameters of all four networks.

    Attributes:
      policy_mean: flax params of the policy-mean MLP, obs (D,) -> mean (A,).
      policy_log_std: (A,) float32, log standard deviation of the Gaussian policy.
      value: flax params of V, obs (D,) -> ().
      cost_value: flax params of V^c, obs (D,) -> ().
      validation: flax params of B_phi, window (n+1, D) flattened -> ().
      obs_mean, obs_std: (D,) float32: every network reads ``(obs - obs_mean) / obs_std``. Not
        trained by gradient: 0 and 1 (the observation as it is) unless the trainer's
        ``obs_normalization`` sets them to the running moments of the observations seen.
    """

    policy_mean: Any
    policy_log_std: jax.Array
    value: Any
    cost_value: Any
    validation: Any
    obs_mean: jax.Array
    obs_std: jax.Array


@struct.dataclass
class Networks:
    """The flax modules (static, no arrays) and the apply functions built on them."""

    policy_mean: MLP = struct.field(pytree_node=False)
    value: MLP = struct.field(pytree_node=False)
    cost_value: MLP = struct.field(pytree_node=False)
    validation: MLP = struct.field(pytree_node=False)
    window_states: int = struct.field(pytree_node=False)

    def policy(self, params: NetworkParams, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """obs (..., D) -> (mean (..., A), log_std (A,))."""
        return (self.policy_mean.apply(params.policy_mean, normalized(params, obs)),
                params.policy_log_std)

    def state_value(self, params: NetworkParams, obs: jax.Array) -> jax.Array:
        """obs (..., D) -> V(obs) (...,), in reward units."""
        return self.value.apply(params.value, normalized(params, obs))[..., 0]

    def state_cost_value(self, params: NetworkParams, obs: jax.Array) -> jax.Array:
        """obs (..., D) -> V^c(obs) (...,), in cost units."""
        return self.cost_value.apply(params.cost_value, normalized(params, obs))[..., 0]

    def window_validation(self, params: NetworkParams, windows: jax.Array) -> jax.Array:
        """windows (..., n+1, D) -> B_phi (...,); B <= 0 means judged feasible."""
        windows = normalized(params, windows)
        flat = windows.reshape(windows.shape[:-2] + (-1,))
        return self.validation.apply(params.validation, flat)[..., 0]


def normalized(params: NetworkParams, obs: jax.Array) -> jax.Array:
    """obs (..., D) as the networks read it: ``(obs - obs_mean) / obs_std``."""
    return (obs - params.obs_mean) / params.obs_std


def make_networks(config: StaticConfig, action_size: int) -> Networks:
    hidden = (config.hidden_size,) * config.num_hidden_layers
    return Networks(
        policy_mean=MLP(hidden, action_size, 0.01),
        value=MLP(hidden, 1, 1.0),
        cost_value=MLP(hidden, 1, 1.0),
        validation=MLP(hidden, 1, 1.0),
        window_states=config.window_length + 1,
    )


def init_network_params(
    networks: Networks, key: jax.Array, observation_size: int, action_size: int,
    init_log_std: jax.Array, init_action_mean: jax.Array | None = None,
) -> NetworkParams:
    """Fresh parameters; ``init_log_std`` may be traced (it is a sweepable hyperparameter).

    ``init_action_mean`` (A,), may be traced: the bias of the policy mean's output layer, so the
    policy starts with (about) this mean, the output weights being small; zeros if ``None``."""
    k_pi, k_v, k_c, k_b = jax.random.split(key, 4)
    obs = jnp.zeros((observation_size,), jnp.float32)
    window = jnp.zeros((networks.window_states * observation_size,), jnp.float32)
    policy_mean = networks.policy_mean.init(k_pi, obs)
    if init_action_mean is not None:
        layers = policy_mean["params"]
        last = max(layers, key=lambda name: int(name.rsplit("_", 1)[1]))
        bias = jnp.broadcast_to(jnp.asarray(init_action_mean, jnp.float32), (action_size,))
        policy_mean = {"params": {**layers, last: {**layers[last], "bias": bias}}}
    return NetworkParams(
        policy_mean=policy_mean,
        policy_log_std=jnp.full((action_size,), init_log_std, dtype=jnp.float32),
        value=networks.value.init(k_v, obs),
        cost_value=networks.cost_value.init(k_c, obs),
        validation=networks.validation.init(k_b, window),
        obs_mean=jnp.zeros((observation_size,), jnp.float32),
        obs_std=jnp.ones((observation_size,), jnp.float32),
    )


def gaussian_log_prob(mean: jax.Array, log_std: jax.Array, action: jax.Array) -> jax.Array:
    """Log density of ``action`` (..., A) under N(mean, exp(log_std)^2), summed over A -> (...,)."""
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * LOG_2PI, axis=-1)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of the diagonal Gaussian (nats), () from log_std (A,)."""
    return jnp.sum(log_std + 0.5 * (1.0 + LOG_2PI))


def sample_action(
    networks: Networks, params: NetworkParams, obs: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Sample from the policy: obs (B, D) -> (raw action (B, A), env action in [-1, 1], log-prob (B,))."""
    mean, log_std = networks.policy(params, obs)
    raw = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return raw, jnp.clip(raw, -1.0, 1.0), gaussian_log_prob(mean, log_std, raw)


def deterministic_action(networks: Networks, params: NetworkParams, obs: jax.Array) -> jax.Array:
    """The mean action, clipped to [-1, 1]: obs (B, D) -> (B, A)."""
    mean, _ = networks.policy(params, obs)
    return jnp.clip(mean, -1.0, 1.0)


def expected_clipped_gaussian(mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """E[clip(a, -1, 1)] for a ~ N(mean, exp(log_std)^2), elementwise (closed form).

    With z_lo = (-1 - mean) / std and z_hi = (1 - mean) / std, the clipped variable is -1 with
    probability Phi(z_lo), 1 with probability 1 - Phi(z_hi), and the Gaussian in between, whose
    part contributes mean (Phi(z_hi) - Phi(z_lo)) + std (phi(z_lo) - phi(z_hi)).
    """
    std = jnp.exp(log_std)
    z_lo, z_hi = (-1.0 - mean) / std, (1.0 - mean) / std
    cdf_lo, cdf_hi = jax.scipy.stats.norm.cdf(z_lo), jax.scipy.stats.norm.cdf(z_hi)
    inside = mean * (cdf_hi - cdf_lo) + std * (jax.scipy.stats.norm.pdf(z_lo)
                                               - jax.scipy.stats.norm.pdf(z_hi))
    return jnp.clip(-cdf_lo + (1.0 - cdf_hi) + inside, -1.0, 1.0)


def expected_action(networks: Networks, params: NetworkParams, obs: jax.Array) -> jax.Array:
    """The mean of the action the env receives in training, E[clip(a, -1, 1)]: (B, D) -> (B, A).

    Training samples a from the Gaussian and the env gets clip(a, -1, 1); where the mean lies
    within a few stds of a bound, clip(mean) acts harder than any sampled action does on average
    (a throttle mean of 0.9 with std 0.25 is executed as 0.84 on average).
    """
    mean, log_std = networks.policy(params, obs)
    return expected_clipped_gaussian(mean, jnp.broadcast_to(log_std, mean.shape))


#: evaluation policies: the clipped mean action, the mean executed action, or sampled actions
EVAL_POLICIES = ("mean", "expected", "sample")


def policy_fn(networks: Networks, policy: str = "mean"):
    """``act(params, obs, key) -> action`` of one of ``EVAL_POLICIES`` (obs (B, D) -> (B, A);
    the key is used only by ``"sample"``); ``ValueError`` for another name."""
    _check_policy(policy)
    return lambda params, obs, key=None: policy_action(networks, params, obs, policy, key)


def _check_policy(policy: str) -> None:
    if policy not in EVAL_POLICIES:
        raise ValueError(f"eval policy must be one of {', '.join(EVAL_POLICIES)}, got {policy!r}")


def policy_action(networks: Networks, params: NetworkParams, obs: jax.Array, policy: str,
                  key: jax.Array | None = None) -> jax.Array:
    """The env action of an evaluation policy (one of ``EVAL_POLICIES``): obs (B, D) -> (B, A).

    ``policy`` is static (Python); ``key`` is needed only for ``"sample"``.
    """
    if policy == "mean":
        return deterministic_action(networks, params, obs)
    if policy == "expected":
        return expected_action(networks, params, obs)
    if policy == "sample":
        return sample_action(networks, params, obs, key)[1]
    _check_policy(policy)  # raises: none of the above
