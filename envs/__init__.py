"""Pure-JAX driving environments (SafeDrive: a SafeMetaDriveEnv-like simulator)."""
from envs.core import Environment, TimeStep
from envs.wrappers import AutoResetBatch

__all__ = ["Environment", "TimeStep", "AutoResetBatch"]
