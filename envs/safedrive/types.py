"""Static configuration, dynamic parameters and state of the SafeDrive env.

``EnvConfig`` fixes every array shape (a frozen dataclass, hashed into the compiled function);
``EnvParams`` is a ``flax.struct`` pytree of everything a sweep may vary (``jax.vmap`` can batch
it). Both are validated on the host, before anything compiles, and a bad value raises a
``ValueError`` that names the field and its allowed range.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from envs.safedrive import generator
from envs.safedrive.road import RoadMap

OBS_SIZE = 49
EGO_FEATURES = 9
NAVI_FEATURES = 10
CONES_PER_SCENE = 12
FEASIBLE, UNLABELLED, INFEASIBLE = 1, 0, -1


def _check(name: str, value, low=None, high=None, integer: bool = False, low_open=False):
    if integer and (not isinstance(value, (int,)) or isinstance(value, bool)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    bad_low = low is not None and (v <= low if low_open else v < low)
    bad_high = high is not None and v > high
    if bad_low or bad_high:
        lo = "-inf" if low is None else f"{low}"
        hi = "inf" if high is None else f"{high}"
        bracket = "(" if low_open else "["
        raise ValueError(f"{name} must lie in {bracket}{lo}, {hi}], got {value!r}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static settings: each fixes a shape or a map bank.

    Attributes:
      num_blocks: blocks after the first block (MetaDrive ``map=3``).
      num_lanes: lanes per road (3).
      lane_width: metres (3.5); fixed per bank, so static.
      max_segments: road segment rows per map; ``None`` (default): the most any map of the
        vocabulary can need (16 for ``straight_curve``, 68 for ``full`` with 3 blocks).
      max_traffic: traffic car slots per env; a density asking for more cars is capped here.
      num_lidar_rays: lidar rays (30).
      train_start_seed, num_train_maps: the training map bank (seeds ``[start, start+num)``).
      test_start_seed, num_test_maps: the unseen test bank; its range must not meet the training one.
      block_vocabulary: ``"straight_curve"`` (Straight and Curve blocks, the default) or ``"full"``
        (MetaDrive's V2 table: ramps, roundabouts, intersections too).
      scenario: a named scenario family (``envs.safedrive.generator.SCENARIOS``: ``in_ramp``,
        ``sharp_left``, ``roundabout``, ``intersection``) for both banks instead of random maps.
    """

    num_blocks: int = 3
    num_lanes: int = 3
    lane_width: float = 3.5
    max_segments: int | None = None
    max_traffic: int = 24
    num_lidar_rays: int = 30
    train_start_seed: int = 1000
    num_train_maps: int = 20
    test_start_seed: int = 1100
    num_test_maps: int = 20
    block_vocabulary: str = "straight_curve"
    scenario: str | None = None

    def __post_init__(self):
        _check("num_blocks", self.num_blocks, 1, 12, integer=True)
        _check("num_lanes", self.num_lanes, 1, 6, integer=True)
        _check("lane_width", self.lane_width, 2.0, 6.0)
        if self.block_vocabulary not in generator.VOCABULARIES:
            raise ValueError(f"block_vocabulary must be one of {sorted(generator.VOCABULARIES)}, "
                             f"got {self.block_vocabulary!r}")
        if self.scenario is not None:
            if self.scenario not in generator.SCENARIOS:
                raise ValueError(f"scenario must be one of {sorted(generator.SCENARIOS)} or None, "
                                 f"got {self.scenario!r}")
            blocks = len(generator.SCENARIOS[self.scenario][0])
            if self.num_blocks != blocks:
                raise ValueError(f"num_blocks must be {blocks} for scenario {self.scenario!r}, "
                                 f"got {self.num_blocks}")
        spec = self.map_spec(max_segments=None)
        if self.max_segments is None:
            object.__setattr__(self, "max_segments", spec.max_segments)
        # The original generator retries until a map fits; the others need their worst case.
        fewest = 2 * self.num_blocks + 2 if spec.is_original else spec.worst_case_segments
        _check("max_segments", self.max_segments, fewest, 256, integer=True)
        _check("max_traffic", self.max_traffic, 1, 512, integer=True)
        _check("num_lidar_rays", self.num_lidar_rays, 1, 1024, integer=True)
        _check("train_start_seed", self.train_start_seed, 0, 2**31 - 1, integer=True)
        _check("num_train_maps", self.num_train_maps, 1, 100_000, integer=True)
        _check("test_start_seed", self.test_start_seed, 0, 2**31 - 1, integer=True)
        _check("num_test_maps", self.num_test_maps, 1, 100_000, integer=True)
        train = range(self.train_start_seed, self.train_start_seed + self.num_train_maps)
        test = range(self.test_start_seed, self.test_start_seed + self.num_test_maps)
        if train.start < test.stop and test.start < train.stop:
            raise ValueError(
                "train_start_seed/num_train_maps give seeds "
                f"[{train.start}, {train.stop}) which overlap the test seeds "
                f"[{test.start}, {test.stop}); the ranges must be disjoint"
            )

    def map_spec(self, max_segments: int | None | str = "config"):
        """The ``generator.MapSpec`` of this config's maps."""
        rows = self.max_segments if max_segments == "config" else max_segments
        if self.scenario is not None:
            return generator.scenario_spec(self.scenario, self.num_lanes, self.lane_width, rows)
        return generator.MapSpec(self.num_blocks, self.num_lanes, self.lane_width, rows,
                                 block_vocabulary=self.block_vocabulary)

    @property
    def branching(self) -> bool:
        """Whether lanes may split, join or end on these maps (ramps, forks, junctions); False
        for Straight/Curve chains, whose traffic then skips lane plans and forced merges."""
        return self.scenario is not None or self.block_vocabulary != "straight_curve"

    @property
    def junctions(self) -> bool:
        """Whether maps may hold intersections or roundabouts (traffic then checks crossing
        paths)."""
        if self.scenario is not None:
            return self.scenario in ("roundabout", "intersection")
        return self.block_vocabulary != "straight_curve"

    @property
    def num_circle_slots(self) -> int:
        """Cones and warning triangles: one accident scene per block, 12 cones at most."""
        return self.num_blocks * CONES_PER_SCENE

    @property
    def num_static_box_slots(self) -> int:
        """Broken-down cars and barriers: one per block at most."""
        return self.num_blocks

    @property
    def num_box_slots(self) -> int:
        return self.max_traffic + self.num_static_box_slots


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


#: (field, low, high, low_open) for the scalar fields of EnvParams.
PARAM_RANGES = {
    "traffic_density": (0.0, 1.0, False),
    "accident_prob": (0.0, 1.0, False),
    "traffic_speed_kmh": (0.0, 200.0, True),
    "driving_reward": (None, None, False),
    "speed_reward": (None, None, False),
    "success_reward": (None, None, False),
    "out_of_road_penalty": (None, None, False),
    "crash_vehicle_penalty": (None, None, False),
    "crash_object_penalty": (None, None, False),
    "yaw_rate_penalty": (0.0, None, False),
    "steering_penalty": (0.0, None, False),
    "crash_vehicle_cost": (0.0, None, False),
    "crash_object_cost": (0.0, None, False),
    "out_of_road_cost": (0.0, None, False),
    "speed_feasible_kmh": (0.0, 200.0, False),
    "speed_infeasible_kmh": (0.0, 200.0, False),
    "ttc_feasible_s": (0.0, 100.0, False),
    "ttc_infeasible_s": (0.0, 100.0, False),
    "heading_feasible_deg": (0.0, 180.0, False),
    "heading_infeasible_deg": (0.0, 180.0, False),
    "horizon": (1, 1_000_000, False),
    "lidar_range": (0.0, 1000.0, True),
}


def validate_params(params: EnvParams) -> EnvParams:
    """Check every scalar field (host-side; every element when a field is batched)."""
    import numpy as np

    for name, (low, high, low_open) in PARAM_RANGES.items():
        values = np.asarray(getattr(params, name)).reshape(-1)
        for v in values:
            _check(name, v.item(), low, high, low_open=low_open)
    pairs = [("speed_feasible_kmh", "speed_infeasible_kmh", "<="),
             ("ttc_infeasible_s", "ttc_feasible_s", "<="),
             ("heading_feasible_deg", "heading_infeasible_deg", "<=")]
    for a, b, _ in pairs:
        if np.any(np.asarray(getattr(params, a)) > np.asarray(getattr(params, b))):
            raise ValueError(f"{a} must be <= {b}")
    return params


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
