"""A few iterations of each algorithm on a probe env, to check that a restructure of the trainer
leaves every algorithm's numbers as they were.

    python -m lstc_jax.testing.agent_reference      # rewrites tests/data/agent_reference.json

``reference_metrics(algo)`` trains ``ITERATIONS`` iterations on ``CostlyShortcutProbe`` (it
reports feasibility labels, so the short-term constraint is exercised) and returns every logged
metric of the last iteration, the multipliers and the sum of absolute parameter values of each
network. The committed file holds these for the algorithms that existed when it was written.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import jax
import numpy as np

from lstc_jax.config import Hyperparams, StaticConfig, for_algo
from lstc_jax.testing.probe_envs import CostlyShortcutProbe

ITERATIONS = 3
REFERENCE_FILE = Path(__file__).resolve().parents[2] / "tests" / "data" / "agent_reference.json"


def reference_config(algo: str) -> StaticConfig:
    return for_algo(algo, num_envs=8, rollout_length=12, num_epochs=2, num_minibatches=2,
                        window_length=3, hidden_size=16, cost_window_episodes=8)


def reference_metrics(algo: str, make_trainer) -> dict[str, float]:
    """The last iteration's metrics (floats) of ``ITERATIONS`` iterations of ``algo``;
    ``make_trainer(config, env, env_params)`` builds the trainer under test."""
    from lstc_jax.trainer import iteration_key, run_keys

    env = CostlyShortcutProbe()
    trainer = make_trainer(reference_config(algo), env, env.default_params)
    init_key, loop_key = run_keys(0)
    state = trainer.init(init_key, Hyperparams(alpha_s=0.01, cost_limit=0.5))
    metrics = {}
    for i in range(ITERATIONS):
        state, metrics = trainer.iteration(state, iteration_key(loop_key, i))
    out = {name: float(value) for name, value in jax.device_get(metrics).items()}
    for name in ("policy_mean", "value", "cost_value", "validation"):
        leaves = jax.tree_util.tree_leaves(getattr(state.params, name))
        out[f"params_abs_sum/{name}"] = float(sum(np.abs(np.asarray(x)).sum() for x in leaves))
    out["params_abs_sum/policy_log_std"] = float(np.abs(np.asarray(state.params.policy_log_std)).sum())
    return out


def main() -> int:
    from lstc_jax.agents import make_trainer

    algos = sys.argv[1:] or ["ppo", "ppo_lag", "lstc", "lstc_short"]
    data = {algo: reference_metrics(algo, make_trainer) for algo in algos}
    REFERENCE_FILE.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    print(f"wrote {REFERENCE_FILE.name}: {', '.join(algos)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
