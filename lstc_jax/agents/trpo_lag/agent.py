"""TRPO-Lag: TRPO's natural-gradient step on the Lagrangian advantage, the paper's TRPO-Lag row.

The policy takes one trust-region step per iteration on the whole batch: the surrogate
``mean(ratio * A_L)`` with ``A_L = (A - lambda_l A^c) / (1 + lambda_l)`` (``penalty_scale``;
OmniSafe's TRPOLag), its gradient ``g``, the step direction ``x = F^-1 g`` by conjugate gradient
on the Fisher matrix of the Gaussian policy (the Hessian of the mean KL, plus damping), scaled to
the trust region ``sqrt(2 delta / x^T F x)``, then a backtracking line search that accepts the
first step that improves the surrogate and keeps the KL within ``delta``. The paper gives no
settings; these are OmniSafe's TRPOLag defaults (``configs/on-policy/TRPOLag.yaml``: target KL
0.01, damping 0.1, 15 CG iterations) and its line search (15 steps, decay 0.8). The value and
cost value nets are trained as in PPO-Lag (``num_epochs`` x ``num_minibatches`` Adam steps on
Eqs. 17-18), so the two differ only in the policy step; OmniSafe's critics take 10 epochs of
128-sample minibatches at learning rate 1e-3 instead.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from lstc_jax import losses, networks
from lstc_jax.agents.trpo_lag.trust_region import backtracking_line_search, conjugate_gradient
from lstc_jax.trainer import (Batch, OnPolicyTrainer, TrainState, adam_step, learning_rate_scale,
                              shuffled_minibatches)

TARGET_KL = 0.01
CG_DAMPING = 0.1
CG_ITERATIONS = 15
LINE_SEARCH_STEPS = 15
LINE_SEARCH_DECAY = 0.8


def gaussian_kl(mean_old, log_std_old, mean_new, log_std_new) -> jax.Array:
    """Mean over samples of KL(old || new) of diagonal Gaussians ((N, A) means, (A,) or (N, A)
    log standard deviations)."""
    var_old, var_new = jnp.exp(2.0 * log_std_old), jnp.exp(2.0 * log_std_new)
    per_dim = (log_std_new - log_std_old
               + (var_old + jnp.square(mean_old - mean_new)) / (2.0 * var_new) - 0.5)
    return jnp.mean(jnp.sum(per_dim, axis=-1))


class TRPOLagTrainer(OnPolicyTrainer):
    def optimise(self, train_state: TrainState, batch: Batch, lambda_l: jax.Array,
                 lambda_s: jax.Array, key: jax.Array):
        config, nets = self.config, self.networks
        params = train_state.params
        theta, unravel = ravel_pytree((params.policy_mean, params.policy_log_std))

        def policy_of(flat):
            mean_params, log_std = unravel(flat)
            return nets.policy(params.replace(policy_mean=mean_params, policy_log_std=log_std),
                               batch.obs)

        old_mean, old_log_std = jax.lax.stop_gradient(policy_of(theta))
        advantage = losses.penalized_advantage(
            batch.advantage, batch.cost_advantage, jnp.zeros_like(batch.advantage), lambda_l,
            lambda_s, config.penalty_scale)

        def surrogate(flat):
            mean, log_std = policy_of(flat)
            log_prob = networks.gaussian_log_prob(mean, log_std, batch.raw_action)
            return jnp.mean(jnp.exp(log_prob - batch.old_log_prob) * advantage)

        def kl(flat):
            mean, log_std = policy_of(flat)
            return gaussian_kl(old_mean, old_log_std, mean, log_std)

        def fisher_vector(v):
            return jax.jvp(jax.grad(kl), (theta,), (v,))[1] + CG_DAMPING * v

        gradient = jax.grad(surrogate)(theta)
        direction = conjugate_gradient(fisher_vector, gradient, CG_ITERATIONS)
        curvature = jnp.vdot(direction, fisher_vector(direction))
        full_step = jnp.sqrt(2.0 * TARGET_KL / jnp.maximum(curvature, 1e-12)) * direction
        full_step = jnp.where(jnp.all(jnp.isfinite(full_step)), full_step, 0.0)
        new_theta, fraction = backtracking_line_search(
            surrogate, kl, theta, full_step, TARGET_KL, LINE_SEARCH_STEPS, LINE_SEARCH_DECAY)
        mean_params, log_std = unravel(new_theta)
        _, new_log_std = policy_of(new_theta)

        critics, critic_opt, critic_stats = self._fit_critics(train_state, batch, key)
        new_params = critics.replace(policy_mean=mean_params, policy_log_std=log_std)
        stats = {
            "policy_loss": -surrogate(new_theta),
            **critic_stats,
            "validation_loss": jnp.float32(0.0),
            "entropy": networks.gaussian_entropy(new_log_std),
            "approx_kl": kl(new_theta),
            "clip_fraction": jnp.float32(0.0),
            "trust_region_step": fraction,
        }
        return new_params, critic_opt, stats

    def _fit_critics(self, train_state: TrainState, batch: Batch, key: jax.Array):
        """V and V^c on Eqs. 17-18, ``num_epochs`` x ``num_minibatches`` Adam steps."""
        config, nets, hp = self.config, self.networks, train_state.hparams
        learning_rate = hp.learning_rate * learning_rate_scale(train_state.env_steps,
                                                               hp.lr_anneal_steps)

        def critic_loss(p, mb):
            value_loss = losses.value_loss(nets.state_value(p, mb.obs), mb.value_target)
            cost_value_loss = losses.value_loss(nets.state_cost_value(p, mb.obs),
                                                mb.cost_value_target)
            return value_loss + cost_value_loss, {"value_loss": value_loss,
                                                  "cost_value_loss": cost_value_loss}

        def minibatch_step(carry, mb):
            p, opt = carry
            grads, stats = jax.grad(critic_loss, has_aux=True)(p, mb)
            value, value_state = adam_step(p.value, grads.value, opt.value, learning_rate,
                                           hp.max_grad_norm)
            cost, cost_state = adam_step(p.cost_value, grads.cost_value, opt.cost_value,
                                         learning_rate, hp.max_grad_norm)
            return (p.replace(value=value, cost_value=cost),
                    opt.replace(value=value_state, cost_value=cost_state)), stats

        def epoch(carry, epoch_key):
            return jax.lax.scan(minibatch_step, carry, shuffled_minibatches(
                epoch_key, batch, config.batch_size, config.num_minibatches))

        (p, opt), stats = jax.lax.scan(epoch, (train_state.params, train_state.opt_states),
                                       jax.random.split(key, config.num_epochs))
        return p, opt, {name: jnp.mean(value) for name, value in stats.items()}
