"""Environment ids: ``envs.make("SafeDrive-v0", **config_fields)``."""
from __future__ import annotations

from envs.safedrive.env import SafeDriveEnv
from envs.safedrive.types import EnvConfig

_REGISTRY = {"SafeDrive-v0": lambda **kw: SafeDriveEnv(EnvConfig(**kw))}


def registered() -> list[str]:
    return sorted(_REGISTRY)


def make(env_id: str = "SafeDrive-v0", **config):
    """Build a registered env; keyword arguments are fields of its static config."""
    if env_id not in _REGISTRY:
        raise ValueError(f"unknown env id {env_id!r}; registered: {registered()}")
    return _REGISTRY[env_id](**config)
