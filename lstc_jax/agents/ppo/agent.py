"""PPO, PPO-Lag and CPPO-PID: the clipped surrogate of Eq. 14 over epochs x minibatches.

``ppo`` has no constraint; ``ppo_lag`` (and ``cppo_pid``, the same with the PID dual step)
learns the cost value net and weighs the cost advantage by lambda_l (Eq. 16 without its
short-term term). Each minibatch step updates every network the algorithm has from the same
minibatch with its own Adam and gradient clip: the policy on the penalised surrogate, V and V^c
on Eqs. 17-18. ``lstc_jax.agents.lstc`` extends this with the validation net.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from lstc_jax import losses, networks
from lstc_jax.trainer import (Batch, OnPolicyTrainer, TrainState, adam_step, learning_rate_scale,
                              shuffled_minibatches)


class PPOTrainer(OnPolicyTrainer):
    """``optimise``: ``num_epochs`` x ``num_minibatches`` clipped-surrogate steps.

    Subclasses add a term through ``short_term_terms`` and ``auxiliary_update`` (each a no-op
    here)."""

    def short_term_terms(self, params: networks.NetworkParams, mb: Batch, hp
                         ) -> tuple[jax.Array, jax.Array]:
        """``(penalty, auxiliary_loss)``: the per-sample B(tau^n) of Eq. 16 that lambda_s weighs
        (N,), held constant, and a loss () of networks other than the policy and the critics;
        zeros here."""
        del params, hp
        return jnp.zeros_like(mb.old_log_prob), jnp.float32(0.0)

    def auxiliary_update(self, params, grads, opt_states, lr_scale, hp):
        """Step the networks of the auxiliary loss; ``(params, opt_states)`` unchanged here."""
        del grads, lr_scale, hp
        return params, opt_states

    def optimise(self, train_state: TrainState, batch: Batch, lambda_l: jax.Array,
                 lambda_s: jax.Array, key: jax.Array):
        config, nets, hp = self.config, self.networks, train_state.hparams
        long_term = self.long_term

        def loss_fn(p: networks.NetworkParams, mb: Batch):
            mean, log_std = nets.policy(p, mb.obs)
            log_prob = networks.gaussian_log_prob(mean, log_std, mb.raw_action)
            entropy = networks.gaussian_entropy(log_std)
            penalty, auxiliary = self.short_term_terms(p, mb, hp)
            adv = losses.penalized_advantage(
                mb.advantage, mb.cost_advantage, penalty, lambda_l, lambda_s,
                config.penalty_scale)
            policy_loss, (approx_kl, clip_fraction) = losses.clipped_surrogate_loss(
                log_prob, mb.old_log_prob, adv, hp.clip_epsilon)
            value_loss = losses.value_loss(nets.state_value(p, mb.obs), mb.value_target)
            if long_term:
                cost_value_loss = losses.value_loss(
                    nets.state_cost_value(p, mb.obs), mb.cost_value_target)
            else:
                cost_value_loss = jnp.float32(0.0)
            total = (policy_loss - hp.entropy_coef * entropy + value_loss + cost_value_loss
                     + auxiliary)
            stats = {
                "policy_loss": policy_loss, "value_loss": value_loss,
                "cost_value_loss": cost_value_loss, "validation_loss": auxiliary,
                "entropy": entropy, "approx_kl": approx_kl, "clip_fraction": clip_fraction,
            }
            return total, stats

        lr_scale = learning_rate_scale(train_state.env_steps, hp.lr_anneal_steps)
        learning_rate = hp.learning_rate * lr_scale

        def minibatch_step(carry, mb: Batch):
            p, opt = carry
            grads, stats = jax.grad(loss_fn, has_aux=True)(p, mb)
            (mean_params, log_std), pi_state = adam_step(
                (p.policy_mean, p.policy_log_std), (grads.policy_mean, grads.policy_log_std),
                opt.policy, learning_rate, hp.max_grad_norm)
            value_params, value_state = adam_step(p.value, grads.value, opt.value, learning_rate,
                                                  hp.max_grad_norm)
            p = p.replace(policy_mean=mean_params, policy_log_std=log_std, value=value_params)
            opt = opt.replace(policy=pi_state, value=value_state)
            if long_term:
                cost_params, cost_state = adam_step(
                    p.cost_value, grads.cost_value, opt.cost_value, learning_rate,
                    hp.max_grad_norm)
                p = p.replace(cost_value=cost_params)
                opt = opt.replace(cost_value=cost_state)
            p, opt = self.auxiliary_update(p, grads, opt, lr_scale, hp)
            return (p, opt), stats

        def epoch(carry, epoch_key):
            minibatches = shuffled_minibatches(epoch_key, batch, config.batch_size,
                                               config.num_minibatches)
            return jax.lax.scan(minibatch_step, carry, minibatches)

        (new_params, new_opt), stats = jax.lax.scan(
            epoch, (train_state.params, train_state.opt_states),
            jax.random.split(key, config.num_epochs))
        return new_params, new_opt, {name: jnp.mean(value) for name, value in stats.items()}
