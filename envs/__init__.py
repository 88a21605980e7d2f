"""Pure-JAX driving environments (SafeDrive: a SafeMetaDriveEnv-like simulator)."""
from envs.core import Environment, TimeStep
from envs.registration import make, registered
from envs.safedrive.env import SafeDriveEnv
from envs.safedrive.config import EnvConfig
from envs.safedrive.types import EnvParams
from envs.wrappers import AutoResetBatch

__all__ = ["Environment", "TimeStep", "AutoResetBatch", "SafeDriveEnv", "EnvConfig", "EnvParams",
           "make", "registered"]
