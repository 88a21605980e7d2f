"""The one place that turns an environment name into an env and its train/test params.

Names:
  ``SafeDrive-v1``       the project's simulator on MetaDrive's whole block vocabulary (default;
                         ``SafeDrive-v0``: Straight/Curve maps), ``envs.make(name)``;
                         training on ``default_params``, evaluation on ``test_params`` (the
                         unseen map bank).
  ``gymnax:<id>``        a gymnax env through ``lstc_jax.gymnax_adapter`` (e.g. gymnax:CartPole-v1).
  ``probe:target``, ``probe:costly-shortcut``, ``probe:nan-reward``
                         the small envs of ``lstc_jax.testing.probe_envs``.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

DEFAULT_ENV = "SafeDrive-v1"
#: training maps of a SafeDrive env unless asked otherwise (the paper's Table III: 20)
DEFAULT_TRAIN_MAPS = 20


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """An environment and the params it trains and is evaluated on."""

    name: str
    env: Any
    train_params: Any
    test_params: Any


def _probe(name: str):
    from lstc_jax.testing import probe_envs

    makers = {
        "target": lambda: probe_envs.TargetProbe(),
        "costly-shortcut": lambda: probe_envs.CostlyShortcutProbe(),
        "nan-reward": lambda: probe_envs.TargetProbe(episode_length=1000, nan_reward_from_step=20),
    }
    if name not in makers:
        raise ValueError(f"unknown probe env {name!r}; known: {', '.join(sorted(makers))}")
    return makers[name]()


@functools.lru_cache(maxsize=None)
def make_env(name: str = DEFAULT_ENV, train_maps: int = DEFAULT_TRAIN_MAPS) -> EnvSpec:
    """Build (once per process) the env called ``name``; ``ValueError`` if it cannot be made.

    ``train_maps``: maps in a SafeDrive env's training bank (seeds ``1000 .. 1000+train_maps-1``;
    the test bank keeps its 20 maps from seed 1100). Other envs take only the default.
    """
    if name.startswith(("gymnax:", "probe:")) and train_maps != DEFAULT_TRAIN_MAPS:
        raise ValueError(f"train_maps applies to SafeDrive envs only, got {train_maps} for {name!r}")
    if name.startswith("gymnax:"):
        from lstc_jax.gymnax_adapter import make_gymnax

        env = make_gymnax(name.split(":", 1)[1])
    elif name.startswith("probe:"):
        env = _probe(name.split(":", 1)[1])
    else:
        import envs

        env = envs.make(name, num_train_maps=train_maps)
    train_params = env.default_params
    test_params = getattr(env, "test_params", train_params)
    return EnvSpec(name, env, train_params, test_params)
