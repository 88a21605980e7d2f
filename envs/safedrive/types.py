"""The SafeDrive env's data: dynamic parameters and state, as ``flax.struct`` pytrees.

``EnvParams`` holds everything a sweep may vary (``jax.vmap`` can batch it); the static
``EnvConfig`` and the validation of both live in ``envs.safedrive.config``.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.safedrive.road import RoadMap

OBS_SIZE = 49
EGO_FEATURES = 9
NAVI_FEATURES = 10
CONES_PER_SCENE = 12
FEASIBLE, UNLABELLED, INFEASIBLE = 1, 0, -1


@struct.dataclass
class EnvParams:
    """Dynamic parameters (a pytree: any leaf can be swept with ``vmap``).

    Traffic and scene (MetaDrive / the paper's Table "Configuration"):
      traffic_density: fraction of 10 m spawn slots filled (0.12 ~ 12 vehicles/km/lane).
      accident_prob: probability that an eligible block holds an accident scene (0.8).
      traffic_speed_kmh: IDM target speed (MetaDrive ``NORMAL_SPEED`` = 30 km/h).
    Reward (srlnbc's form of MetaDrive's reward):
      driving_reward (1.0, per metre of progress), speed_reward (0.1, times v/80 km/h),
      success_reward (+10), out_of_road_penalty (5), crash_vehicle_penalty and
      crash_object_penalty (0 as in srlnbc), yaw_rate_penalty and steering_penalty (0.4).
    Cost: crash_vehicle_cost, crash_object_cost, out_of_road_cost (1 each; at most 1 per step).
    Feasibility thresholds (srlnbc): speed_feasible_kmh 30, speed_infeasible_kmh 35,
      ttc_feasible_s 5, ttc_infeasible_s 1, heading_feasible_deg 30, heading_infeasible_deg 40.
    Episode: horizon (steps before truncation, 1000), lidar_range (metres, 50).
    dynamics: ``envs.safedrive.dynamics.DynamicsParams``.
    maps: the ``RoadMap`` bank episodes are drawn from (leading axis = map).
    """

    maps: RoadMap
    dynamics: Any
    traffic_density: jax.Array = 0.12
    accident_prob: jax.Array = 0.8
    traffic_speed_kmh: jax.Array = 30.0
    driving_reward: jax.Array = 1.0
    speed_reward: jax.Array = 0.1
    success_reward: jax.Array = 10.0
    out_of_road_penalty: jax.Array = 5.0
    crash_vehicle_penalty: jax.Array = 0.0
    crash_object_penalty: jax.Array = 0.0
    yaw_rate_penalty: jax.Array = 0.4
    steering_penalty: jax.Array = 0.4
    crash_vehicle_cost: jax.Array = 1.0
    crash_object_cost: jax.Array = 1.0
    out_of_road_cost: jax.Array = 1.0
    speed_feasible_kmh: jax.Array = 30.0
    speed_infeasible_kmh: jax.Array = 35.0
    ttc_feasible_s: jax.Array = 5.0
    ttc_infeasible_s: jax.Array = 1.0
    heading_feasible_deg: jax.Array = 30.0
    heading_infeasible_deg: jax.Array = 40.0
    horizon: jax.Array = 1000
    lidar_range: jax.Array = 50.0


@struct.dataclass
class Boxes:
    """Oriented boxes moving along their heading: ``xy`` (N, 2) centres (m), ``heading`` (N,)
    rad, ``length``, ``width`` (N,) m, ``speed`` (N,) m/s, ``valid`` (N,) bool (one box: scalar
    fields and ``xy`` (2,))."""

    xy: jax.Array
    heading: jax.Array
    length: jax.Array
    width: jax.Array
    speed: jax.Array
    valid: jax.Array


@struct.dataclass
class EgoState:
    """The ego car.

    Attributes:
      kin: ``dynamics.Kinematics`` (pose in world metres/radians, speed m/s, internal state).
      seg, s, d: () current road segment and Frenet coordinates, metres.
      route_pos: () int32 index of ``seg`` in the route (never decreases).
      last_action: (2,) the clipped action applied at the last step (zeros at reset).
      prev_heading: () heading before the last step, radians (for the yaw rate).
      spec: ``dynamics.VehicleSpec`` of the ego (engine force resampled per episode).
    """

    kin: Any
    seg: jax.Array
    s: jax.Array
    d: jax.Array
    route_pos: jax.Array
    last_action: jax.Array
    prev_heading: jax.Array
    spec: Any


@struct.dataclass
class TrafficState:
    """K traffic car slots, each following a lane in Frenet coordinates.

    Attributes (all (K,)):
      seg: int32 segment; s: reference-line arc length (m); d: lateral offset (m, right of the
      reference line); target_lane: int32 lane the car steers towards; speed: m/s;
      heading: world heading (rad); xy: (K, 2) world position (m); spec: the cars'
      ``dynamics.VehicleSpec`` (size, acceleration, brakes); block: int32 spawn block; active: driving (False while
      parked before its block is triggered); valid: slot holds a car; lane_change_phase: int32
      step counter for the periodic overtaking decision; route_seed: uint32 the car's own seed
      for its random exits at junctions; segs_done: int32 segments the car has driven through
      (with ``route_seed`` it fixes the exit chosen at each segment, see ``traffic.plan_lanes``);
      pushed_by_ego: the ego ran into the car, ahead of it, on the last step (the car then does
      not yield to the ego, see ``contacts``).
    """

    seg: jax.Array
    s: jax.Array
    d: jax.Array
    target_lane: jax.Array
    speed: jax.Array
    heading: jax.Array
    xy: jax.Array
    spec: Any
    block: jax.Array
    active: jax.Array
    valid: jax.Array
    lane_change_phase: jax.Array
    route_seed: jax.Array
    segs_done: jax.Array
    pushed_by_ego: jax.Array


@struct.dataclass
class StaticObjects:
    """Accident scenes.

    Attributes:
      box_xy (NB, 2), box_heading (NB,), box_length (NB,), box_width (NB,), box_valid (NB,),
      box_is_vehicle (NB,) (a broken-down car counts as a vehicle crash, a barrier as an object),
      box_seg, box_s, box_d (NB,): where it stands on the road (Frenet, metres);
      box_speed (NB,): m/s along ``box_heading`` of a broken-down car knocked rolling by the ego
      (0 until then; a barrier never moves);
      circle_xy (NC, 2), circle_radius (NC,), circle_valid (NC,), circle_seg, circle_s,
      circle_d (NC,).
    """

    box_xy: jax.Array
    box_heading: jax.Array
    box_length: jax.Array
    box_width: jax.Array
    box_valid: jax.Array
    box_is_vehicle: jax.Array
    box_seg: jax.Array
    box_s: jax.Array
    box_d: jax.Array
    box_speed: jax.Array
    circle_xy: jax.Array
    circle_radius: jax.Array
    circle_valid: jax.Array
    circle_seg: jax.Array
    circle_s: jax.Array
    circle_d: jax.Array


@struct.dataclass
class Info:
    """Per-step facts about the state a step reached (all scalars).

    crash_vehicle, crash_object, out_of_road, arrive_dest: bool; route_completion: float in
    [0, 1]; feasibility: int32 (1 feasible, 0 unlabelled, -1 infeasible); min_ttc: seconds (1000
    when nothing approaches); speed_kmh; nonfinite_action: int32 count of non-finite action
    entries replaced by 0 at this step; map_index: int32; step: int32 steps taken in the episode.
    """

    crash_vehicle: jax.Array
    crash_object: jax.Array
    out_of_road: jax.Array
    arrive_dest: jax.Array
    route_completion: jax.Array
    feasibility: jax.Array
    min_ttc: jax.Array
    speed_kmh: jax.Array
    nonfinite_action: jax.Array
    map_index: jax.Array
    step: jax.Array


@struct.dataclass
class State:
    """Everything one env carries between steps.

    The episode's map is ``params.maps`` at ``map_index``; the env never copies it into the
    state (a scan would carry it at every step). ``road`` is ``None`` in the env's own states;
    ``SafeDriveEnv.with_road(state, params)`` fills it in for tools that draw or inspect a map.
    """

    ego: EgoState
    traffic: TrafficState
    objects: StaticObjects
    info: Info
    step: jax.Array
    map_index: jax.Array
    key: jax.Array
    road: RoadMap | None = None


def road_of(maps: RoadMap, map_index: jax.Array) -> RoadMap:
    """The map(s) ``map_index`` (int, or an array for a batch) of a map bank ``maps``: a
    complete copy, for tools that draw, store or inspect maps."""
    return jax.tree_util.tree_map(lambda x: x[map_index], maps)


def road_view(maps: RoadMap, map_index: jax.Array) -> RoadMap:
    """The map ``map_index`` (a scalar; vmap it for a batch) of a map bank ``maps`` for the
    env's own steps: the per-segment fields are gathered, the junction conflict table stays in
    the bank (``RoadMap.junction_row`` = ``map_index``; read it with
    ``road.junction_clear_at``). Gathering that (J, J) table would copy ~80 kB per env and
    step on full-vocabulary maps."""
    rows = {f.name: getattr(maps, f.name)[map_index] for f in dataclasses.fields(maps)
            if f.name not in ("junction_clear", "junction_row")}
    return RoadMap(**rows, junction_clear=maps.junction_clear,
                   junction_row=jnp.asarray(map_index, jnp.int32))
