"""PPO-LSTC (the paper) and its short-term-only ablation: PPO-Lag plus the validation net.

The validation net B_phi scores n-step windows of states (Eq. 13 trains it on the windows'
feasibility labels); the policy's advantage is penalised by ``lambda_s * B(tau^n)`` (Eq. 16,
with B of the net's current parameters, held constant), and lambda_s steps on E[B] (Eq. 10).
Alg. 1 lists the network updates one after the other; they touch disjoint parameters, so doing
them from the same minibatch differs only in that the policy sees B_phi from before, not after,
that minibatch's validation step. ``lstc`` has both constraints, ``lstc_short`` only this one.
"""
from __future__ import annotations

import jax

from lstc_jax import losses, networks, rollout, windows
from lstc_jax.agents.ppo.agent import PPOTrainer
from lstc_jax.trainer import Batch, ShortTermInputs, adam_step, flatten_steps


class LSTCTrainer(PPOTrainer):
    def short_term_inputs(self, params: networks.NetworkParams, transitions: rollout.Transition,
                          label: jax.Array, in_range: jax.Array) -> ShortTermInputs:
        window_obs = windows.build_windows(transitions.obs, transitions.final_obs,
                                           self.config.window_length)
        batch_validation = self.networks.window_validation(params, window_obs)
        return ShortTermInputs(
            violation=losses.masked_mean(batch_validation, in_range),
            accuracy=losses.validation_accuracy(batch_validation.reshape(-1), label.reshape(-1)),
            windows=flatten_steps(window_obs))

    def short_term_terms(self, params: networks.NetworkParams, mb: Batch, hp):
        """One forward pass of B_phi serves the policy's penalty (gradient stopped) and the
        validation loss (Eq. 13)."""
        validation = self.networks.window_validation(params, mb.windows)
        penalty = losses.validation_penalty(jax.lax.stop_gradient(validation),
                                            mb.window_in_range, self.config.validation_baseline)
        return penalty, losses.validation_loss(validation, mb.window_label, hp.validation_margin)

    def auxiliary_update(self, params, grads, opt_states, lr_scale, hp):
        val_params, val_state = adam_step(
            params.validation, grads.validation, opt_states.validation,
            hp.validation_learning_rate * lr_scale, hp.max_grad_norm)
        return params.replace(validation=val_params), opt_states.replace(validation=val_state)
