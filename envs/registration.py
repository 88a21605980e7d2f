"""Environment ids: ``envs.make("SafeDrive-v1", **config_fields)``.

``SafeDrive-v1`` (the default): random maps from MetaDrive's whole block vocabulary with its V2
probabilities (Straight, Curve, ramps, roundabouts, X and T intersections): SafeMetaDriveEnv's
``map=3``, the paper's setting. ``SafeDriveFull-v0`` is the same env under its older name.
``SafeDrive-StrayLines-v1``: ``SafeDrive-v1`` whose episodes also end where the ego touches the
continuous lines MetaDrive 0.4.3 misplaces on ramp blocks (``EnvConfig.stray_lines``), as
MetaDrive's own do.
``SafeDrive-BrakeOnset-v1``: ``SafeDrive-v1`` whose params carry MetaDrive's brake-onset
transient (``EnvConfig.brake_onset``, ``dynamics.with_metadrive_brake_onset``).
``SafeDrive-v0``: random Straight/Curve maps only, for quick experiments.
``SafeDrive-<Scenario>-v0`` (``InRamp``, ``SharpLeft``, ``Roundabout``, ``Intersection``): the
paper's named scenario families, train and test banks alike.
"""
from __future__ import annotations

from envs.safedrive.env import SafeDriveEnv
from envs.safedrive.generator import SCENARIOS
from envs.safedrive.config import EnvConfig


def _maker(**preset):
    def make(**kw):
        clash = sorted(set(kw) & set(preset))
        if clash:
            raise ValueError(f"{clash} are fixed by this env id")
        return SafeDriveEnv(EnvConfig(**preset, **kw))
    return make


def _camel(name: str) -> str:
    return "".join(part.capitalize() for part in name.split("_"))


DEFAULT_ENV_ID = "SafeDrive-v1"
_REGISTRY = {"SafeDrive-v1": _maker(block_vocabulary="full"), "SafeDrive-v0": _maker(),
             "SafeDriveFull-v0": _maker(block_vocabulary="full"),
             "SafeDrive-StrayLines-v1": _maker(block_vocabulary="full", stray_lines=True),
             "SafeDrive-BrakeOnset-v1": _maker(block_vocabulary="full", brake_onset=True)}
_REGISTRY.update({f"SafeDrive-{_camel(name)}-v0": _maker(scenario=name) for name in SCENARIOS})


def registered() -> list[str]:
    return sorted(_REGISTRY)


def make(env_id: str = DEFAULT_ENV_ID, **config):
    """Build a registered env; keyword arguments are fields of its static config."""
    if env_id not in _REGISTRY:
        raise ValueError(f"unknown env id {env_id!r}; registered: {registered()}")
    return _REGISTRY[env_id](**config)
