"""The registry of training algorithms: one ``AgentSpec`` line per algorithm.

Each algorithm lives in its own folder, ``lstc_jax/agents/<folder>/``, whose ``agent.py`` holds a
subclass of ``lstc_jax.trainer.OnPolicyTrainer`` (the shared rollout, advantages, dual steps and
bookkeeping) that implements the algorithm's update. ``train``, ``sweep`` and ``evaluate`` build
the trainer of ``StaticConfig.algo`` with ``make_trainer``. A new algorithm is a new folder plus
one ``register`` call; ``tests/test_agents.py`` adds one in a few lines.

This module imports nothing of the trainer, so ``lstc_jax.config`` can ask it which algorithms
exist and which constraints each one has.
"""
from __future__ import annotations

import dataclasses
import importlib
from typing import Any, Callable


@dataclasses.dataclass(frozen=True)
class AgentSpec:
    """One algorithm.

    Attributes:
      name: the ``--algo`` value.
      trainer: ``"module:Class"`` of its ``OnPolicyTrainer`` subclass (imported on first use), or
        the class itself.
      long_term: it has the long-term constraint (cost value net, lambda_l, J_c <= b).
      short_term: it has the short-term constraint (validation net over n-step windows,
        lambda_s).
      summary: one line for ``--help``.
      static_overrides: ``StaticConfig`` fields the algorithm fixes (``cppo_pid``: the pid dual
        optimiser); ``lstc_jax.config.validate_static`` refuses a config that sets them otherwise.
    """

    name: str
    trainer: str | Callable[..., Any]
    long_term: bool
    short_term: bool
    summary: str
    static_overrides: tuple[tuple[str, Any], ...] = ()

    def trainer_class(self) -> Callable[..., Any]:
        if not isinstance(self.trainer, str):
            return self.trainer
        module, _, name = self.trainer.partition(":")
        return getattr(importlib.import_module(module), name)


REGISTRY: dict[str, AgentSpec] = {}


def register(spec: AgentSpec) -> AgentSpec:
    """Add (or replace) an algorithm; returns ``spec``."""
    REGISTRY[spec.name] = spec
    return spec


def get_spec(name: str) -> AgentSpec:
    if name not in REGISTRY:
        raise ValueError(f"algo must be one of {', '.join(REGISTRY)}, got {name!r}")
    return REGISTRY[name]


def make_trainer(config, env, env_params, mesh=None):
    """The trainer of ``config.algo`` for ``env`` trained with ``env_params``; with a ``mesh``
    (``lstc_jax.sharding.env_mesh``) its env batch is split over the mesh's devices."""
    spec = get_spec(config.algo)
    return spec.trainer_class()(config, env, env_params, spec, mesh)


_PPO = "lstc_jax.agents.ppo.agent:PPOTrainer"
_LSTC = "lstc_jax.agents.lstc.agent:LSTCTrainer"
_TRPO = "lstc_jax.agents.trpo_lag.agent:TRPOLagTrainer"

register(AgentSpec("ppo", _PPO, False, False, "PPO, no constraint"))
register(AgentSpec("ppo_lag", _PPO, True, False, "PPO with the long-term Lagrangian constraint"))
register(AgentSpec("cppo_pid", _PPO, True, False,
                   "PPO-Lag with the PID Lagrangian (Stooke et al. 2020)",
                   static_overrides=(("dual_optimizer", "pid"),)))
register(AgentSpec("trpo_lag", _TRPO, True, False,
                   "TRPO with the long-term Lagrangian constraint (the paper's TRPO-Lag)"))
register(AgentSpec("lstc", _LSTC, True, True, "PPO-LSTC: long- and short-term constraints (the paper)"))
register(AgentSpec("lstc_short", _LSTC, False, True, "the short-term constraint only (an ablation)"))
