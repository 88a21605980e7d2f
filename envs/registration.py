"""Environment ids: ``envs.make("SafeDrive-v0", **config_fields)``.

``SafeDrive-v0``: random Straight/Curve maps (the paper's training setting).
``SafeDriveFull-v0``: random maps from MetaDrive's whole block vocabulary (ramps, roundabouts,
intersections).
``SafeDrive-<Scenario>-v0`` (``InRamp``, ``SharpLeft``, ``Roundabout``, ``Intersection``): the
paper's named scenario families, train and test banks alike.
"""
from __future__ import annotations

from envs.safedrive.env import SafeDriveEnv
from envs.safedrive.generator import SCENARIOS
from envs.safedrive.types import EnvConfig


def _maker(**preset):
    def make(**kw):
        clash = sorted(set(kw) & set(preset))
        if clash:
            raise ValueError(f"{clash} are fixed by this env id")
        return SafeDriveEnv(EnvConfig(**preset, **kw))
    return make


def _camel(name: str) -> str:
    return "".join(part.capitalize() for part in name.split("_"))


_REGISTRY = {"SafeDrive-v0": _maker(), "SafeDriveFull-v0": _maker(block_vocabulary="full")}
_REGISTRY.update({f"SafeDrive-{_camel(name)}-v0": _maker(scenario=name) for name in SCENARIOS})


def registered() -> list[str]:
    return sorted(_REGISTRY)


def make(env_id: str = "SafeDrive-v0", **config):
    """Build a registered env; keyword arguments are fields of its static config."""
    if env_id not in _REGISTRY:
        raise ValueError(f"unknown env id {env_id!r}; registered: {registered()}")
    return _REGISTRY[env_id](**config)
