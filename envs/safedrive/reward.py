"""The paper's reward and cost (srlnbc's form of MetaDrive's reward), one env step.

reward = driving_reward * progress + speed_reward * v_kmh / 80, where progress is the distance
(metres) gained along the ego's lane between the two steps. A terminal event *replaces* it, in
MetaDrive's order: arrival -> +success_reward; out of road -> -out_of_road_penalty; vehicle crash
-> -crash_vehicle_penalty; object crash -> -crash_object_penalty (both 0 in srlnbc). Then srlnbc
subtracts ``yaw_rate_penalty * (w - w_ref)^2 + steering_penalty * (a0 - a0_ref)^2`` with ``w``
the yaw-rate feature and, on an arc of centre radius R (else 0), ``w_ref = v / R`` (rad/s, the
same 0.1 s normalisation) and ``a0_ref = +-atan(2.469 / R) / 40 deg`` (+ left, - right).

cost = 1 when the ego is out of road, hit a vehicle or hit an object (costs of 1 each, at most
one per step, priority out of road > vehicle > object as MetaDrive).
"""
from __future__ import annotations

import jax.numpy as jnp

from envs.safedrive.road import RoadMap, radius_at

SRLNBC_WHEELBASE = 2.469
MAX_STEER_DEG = 40.0


def curve_references(road: RoadMap, seg, d, speed):
    """Yaw-rate and steering references on the ego's segment (0 on a straight road)."""
    kappa = road.curvature[seg]
    radius, is_arc = radius_at(road, seg, d)
    radius = jnp.maximum(radius, 1.0)
    yaw_ref = jnp.where(is_arc, speed / radius, 0.0)
    steer_ref = jnp.where(
        is_arc, jnp.sign(kappa) * jnp.degrees(jnp.arctan(SRLNBC_WHEELBASE / radius)) / MAX_STEER_DEG, 0.0)
    return yaw_ref, steer_ref


def step_reward(params, progress, speed, arrive, out_of_road, crash_vehicle, crash_object,
                yaw_rate, yaw_ref, steer, steer_ref):
    """Scalar reward of one step (see the module docstring)."""
    dense = params.driving_reward * progress + params.speed_reward * (speed * 3.6 / 80.0)
    terminal = jnp.where(
        arrive, params.success_reward,
        jnp.where(out_of_road, -params.out_of_road_penalty,
                  jnp.where(crash_vehicle, -params.crash_vehicle_penalty, -params.crash_object_penalty)))
    replaced = arrive | out_of_road | crash_vehicle | crash_object
    reward = jnp.where(replaced, terminal, dense)
    penalty = (params.yaw_rate_penalty * (yaw_rate - yaw_ref) ** 2
               + params.steering_penalty * (steer - steer_ref) ** 2)
    return reward - penalty


def step_cost(params, out_of_road, crash_vehicle, crash_object):
    """Scalar cost of one step: the cost of the highest-priority event, 0 if none."""
    return jnp.where(out_of_road, params.out_of_road_cost,
                     jnp.where(crash_vehicle, params.crash_vehicle_cost,
                               jnp.where(crash_object, params.crash_object_cost, 0.0)))
