"""A trained policy as one ``.npz`` file and a pure-numpy ``act(obs)`` that needs no JAX.

The file holds the weights of the policy-mean MLP (tanh hidden layers, linear output), the
Gaussian log standard deviation (kept for reference; ``act`` is deterministic), and a JSON header
with the architecture and what the observation must be: no pickle anywhere (it loads with
``allow_pickle=False``). A policy trained with observation normalisation has it folded into its
first layer, so ``act`` always reads the observation as the env gives it. The action is the
mean, clipped to [-1, 1], as in evaluation, or with ``act(obs, policy="expected")`` the mean
of the clipped Gaussian action that training executed.

Any simulator that produces the same 49-d observation can be driven with it, MetaDrive's
``SafeMetaDriveEnv`` with a 30-laser lidar among them::

    from lstc_jax.portable_policy import NumpyPolicy
    policy = NumpyPolicy.load("policy.npz")
    action = policy.act(obs)          # obs (49,) or (B, 49) -> (2,) or (B, 2)

This module imports only numpy and the standard library.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

import numpy as np

FORMAT = "lstc-jax-policy-v1"


def _dense_layers(policy_mean_params: Mapping[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(kernel, bias) pairs in order from flax params ``{"params": {"Dense_0": ...}}``."""
    tree = policy_mean_params.get("params", policy_mean_params)
    names = sorted(tree, key=lambda n: int(n.rsplit("_", 1)[1]))
    return [(np.asarray(tree[n]["kernel"], np.float32), np.asarray(tree[n]["bias"], np.float32))
            for n in names]


def export_policy(path, policy_mean_params, policy_log_std, observation_size: int,
                  action_size: int, metadata: Mapping[str, Any] | None = None,
                  obs_mean=None, obs_std=None) -> Path:
    """Write the policy to ``path`` (``.npz``) atomically; returns the path. ``obs_mean`` and
    ``obs_std`` (D,): the normalisation the policy reads its observation through,
    ``(obs - obs_mean) / obs_std``, folded into the first layer (kernel rows divided by
    ``obs_std``, the bias less ``(obs_mean / obs_std) @ kernel``)."""
    layers = _dense_layers(policy_mean_params)
    if layers[0][0].shape[0] != observation_size or layers[-1][0].shape[1] != action_size:
        raise ValueError(
            f"the policy maps {layers[0][0].shape[0]} -> {layers[-1][0].shape[1]}, not "
            f"observation_size={observation_size} -> action_size={action_size}")
    mean = np.zeros(observation_size) if obs_mean is None else np.asarray(obs_mean, np.float64)
    std = np.ones(observation_size) if obs_std is None else np.asarray(obs_std, np.float64)
    if mean.shape != (observation_size,) or std.shape != (observation_size,):
        raise ValueError(f"obs_mean and obs_std must have shape ({observation_size},), got "
                         f"{mean.shape} and {std.shape}")
    kernel, bias = (np.asarray(a, np.float64) for a in layers[0])
    layers[0] = ((kernel / std[:, None]).astype(np.float32),
                 (bias - (mean / std) @ kernel).astype(np.float32))
    header = dict(format=FORMAT, activation="tanh", num_layers=len(layers),
                  observation_size=int(observation_size), action_size=int(action_size),
                  observation_normalisation="none", action="mean clipped to [-1, 1]",
                  metadata=dict(metadata or {}))
    arrays = {"header": np.frombuffer(json.dumps(header).encode("utf-8"), dtype=np.uint8),
              "log_std": np.asarray(policy_log_std, np.float32)}
    for i, (kernel, bias) in enumerate(layers):
        arrays[f"layer{i}_kernel"] = kernel
        arrays[f"layer{i}_bias"] = bias
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return path


class NumpyPolicy:
    """The deterministic policy of an exported file, in numpy."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], log_std: np.ndarray,
                 header: dict[str, Any]):
        self.layers = layers
        self.log_std = log_std
        self.header = header
        self.observation_size = header["observation_size"]
        self.action_size = header["action_size"]

    @classmethod
    def load(cls, path) -> "NumpyPolicy":
        """Read and check a file written by ``export_policy``; ``ValueError`` if it is not one."""
        try:
            with np.load(path, allow_pickle=False) as data:
                header = json.loads(bytes(data["header"]).decode("utf-8"))
                if header.get("format") != FORMAT:
                    raise ValueError(f"format {header.get('format')!r}, expected {FORMAT!r}")
                layers = [(data[f"layer{i}_kernel"], data[f"layer{i}_bias"])
                          for i in range(int(header["num_layers"]))]
                log_std = data["log_std"]
        except (OSError, KeyError, ValueError, json.JSONDecodeError) as error:
            raise ValueError(f"{path} is not a portable lstc-jax policy: {error}") from None
        width = header["observation_size"]
        for i, (kernel, bias) in enumerate(layers):
            if kernel.ndim != 2 or kernel.shape[0] != width or bias.shape != (kernel.shape[1],):
                raise ValueError(f"{path} is not a portable lstc-jax policy: layer {i} has "
                                 f"kernel {kernel.shape} and bias {bias.shape} after width {width}")
            width = kernel.shape[1]
        if width != header["action_size"]:
            raise ValueError(f"{path}: the last layer gives {width} actions, the header says "
                             f"{header['action_size']}")
        return cls(layers, log_std, header)

    def act(self, obs, policy: str = "mean") -> np.ndarray:
        """obs (D,) or (B, D) -> action (A,) or (B, A) in [-1, 1] (float32).

        ``policy="mean"``: the mean action, clipped; ``"expected"``: E[clip(a, -1, 1)] under the
        Gaussian, the mean of the action the env received in training (``lstc_jax.evaluate
        --policy expected``).
        """
        if policy not in ("mean", "expected"):
            raise ValueError(f"policy must be 'mean' or 'expected', got {policy!r}")
        x = np.asarray(obs, np.float32)
        if x.shape[-1] != self.observation_size:
            raise ValueError(f"obs must have {self.observation_size} entries in its last axis, "
                             f"got shape {x.shape}")
        for kernel, bias in self.layers[:-1]:
            x = np.tanh(x @ kernel + bias)
        kernel, bias = self.layers[-1]
        mean = x @ kernel + bias
        if policy == "mean":
            return np.clip(mean, -1.0, 1.0).astype(np.float32)
        return _expected_clipped_gaussian(mean, np.broadcast_to(self.log_std, mean.shape))


_erf = np.vectorize(math.erf, otypes=[np.float64])


def _expected_clipped_gaussian(mean: np.ndarray, log_std: np.ndarray) -> np.ndarray:
    """E[clip(a, -1, 1)] for a ~ N(mean, exp(log_std)^2), elementwise, in float32."""
    mean = np.asarray(mean, np.float64)
    std = np.exp(np.asarray(log_std, np.float64))
    z_lo, z_hi = (-1.0 - mean) / std, (1.0 - mean) / std
    cdf_lo = 0.5 * (1.0 + _erf(z_lo / math.sqrt(2.0)))
    cdf_hi = 0.5 * (1.0 + _erf(z_hi / math.sqrt(2.0)))
    pdf = lambda z: np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)  # noqa: E731
    value = -cdf_lo + (1.0 - cdf_hi) + mean * (cdf_hi - cdf_lo) + std * (pdf(z_lo) - pdf(z_hi))
    return np.clip(value, -1.0, 1.0).astype(np.float32)
