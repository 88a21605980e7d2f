"""SafeDrive: a pure-JAX SafeMetaDriveEnv in the LSTC paper's setting.

Data flows one way: map bank -> reset (scene and traffic sampling) -> step (ego dynamics,
localisation, traffic, collisions, lidar, observation, reward / cost / feasibility).

Example::

    import jax, envs
    env = envs.make("SafeDrive-v1")
    params = env.default_params                     # the training map bank
    state, ts = jax.jit(env.reset)(jax.random.key(0), params)
    step = jax.jit(env.step)
    for _ in range(100):
        state, ts = step(state, jax.numpy.array([0.0, 1.0]), params)
    print(ts.obs.shape, ts.reward, ts.cost, ts.info.route_completion)
"""
from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.core import Environment, TimeStep
from envs.safedrive import (contacts, dynamics, feasibility, generator, observation, reward, scene,
                             traffic)
from envs.safedrive.road import (LINE_CONTINUOUS, RoadMap, frenet_on_segment, frenet_to_world,
                                 localize, reference_pose, world_to_frenet)
from envs.safedrive.config import EnvConfig, most_cars_asked, validate_params
from envs.safedrive.geometry import box_segment_overlap
from envs.safedrive.types import OBS_SIZE, EgoState, EnvParams, Info, State, road_of, road_view

@struct.dataclass
class StepEvents:
    """What happened in a step (() each): the contacts, the road exit, the arrival, and how many
    action entries were non-finite."""

    crash_vehicle: jax.Array
    crash_object: jax.Array
    out_of_road: jax.Array
    arrive: jax.Array
    nonfinite_action: jax.Array


SPAWN_LONGITUDE = 5.0
ARRIVE_WINDOW = 5.0
#: Half the width of MetaDrive's line bodies (``LANE_LINE_WIDTH / 4``, metres).
STRAY_LINE_HALF_WIDTH = 0.0375


class SafeDriveEnv(Environment[State, EnvParams]):
    """One SafeDrive environment; jit/vmap ``reset`` and ``step`` for speed.

    Args:
      config: the static ``EnvConfig`` (shapes and map banks).
    """

    observation_size = OBS_SIZE
    action_size = 2
    #: index of the throttle/brake entry of the action (a learner may start it away from 0)
    throttle_action = 1

    def __init__(self, config: EnvConfig | None = None):
        self.config = config if config is not None else EnvConfig()

    def _bank(self, start_seed: int, num_maps: int) -> RoadMap:
        return self.config.map_bank(start_seed, num_maps)

    def make_params(self, test: bool = False, seeds: range | None = None,
                    scenario: str | None = None, **overrides) -> EnvParams:
        """``EnvParams`` on the training bank (``test=True``: the test bank; ``seeds``: maps of
        those seeds; ``scenario``: maps of a named scenario family, ``generator.SCENARIOS``, on
        the test seeds unless ``seeds`` are given), validated."""
        c = self.config
        if seeds is not None and (not isinstance(seeds, range) or len(seeds) < 1
                                  or seeds.step != 1 or seeds.start < 0):
            raise ValueError(f"seeds must be a non-empty range of map seeds >= 0, got {seeds!r}")
        if scenario is not None:
            if scenario not in generator.SCENARIOS:
                raise ValueError(f"scenario must be one of {sorted(generator.SCENARIOS)}, "
                                 f"got {scenario!r}")
            seeds = seeds if seeds is not None else range(c.test_start_seed,
                                                          c.test_start_seed + c.num_test_maps)
            maps = generator.make_map_bank(
                seeds, generator.scenario_spec(scenario, c.num_lanes, c.lane_width))
        elif seeds is not None:
            maps = self._bank(seeds.start, len(seeds))
        elif test:
            maps = self._bank(c.test_start_seed, c.num_test_maps)
        else:
            maps = self._bank(c.train_start_seed, c.num_train_maps)
        spawn_roads = np.asarray(jnp.sum(maps.spawnable & maps.valid & (maps.block >= 1), axis=-1))
        most = scene.max_spawn_rows(maps.num_segments, c.num_blocks)
        if spawn_roads.max() > most:
            raise ValueError(f"a map has {int(spawn_roads.max())} traffic spawn roads; resets "
                             f"sample traffic on at most {most}")
        unknown = set(overrides) - set(EnvParams.__dataclass_fields__) - {"maps", "dynamics"}
        if unknown:
            raise ValueError(f"unknown EnvParams field(s): {sorted(unknown)}")
        # Every leaf strongly typed (an explicit dtype), so no value ever changes the signature.
        default_dynamics = dynamics.default_dynamics_params()
        if c.brake_onset:
            default_dynamics = dynamics.with_metadrive_brake_onset(default_dynamics)
        defaults = jax.tree_util.tree_map(
            lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype),
            EnvParams(maps=maps, dynamics=default_dynamics))
        for name, value in overrides.items():
            if name not in ("maps", "dynamics"):
                try:
                    value = np.asarray(value, dtype=np.float64)
                except (TypeError, ValueError):
                    raise ValueError(f"{name} must be a number, got {value!r}") from None
            overrides[name] = value
        validated = validate_params(defaults.replace(**overrides))
        density = float(np.max(np.asarray(validated.traffic_density)))
        asked = most_cars_asked(maps, c.num_blocks, density)
        if asked > c.max_traffic:
            warnings.warn(f"traffic_density={density:g} asks for up to {asked} cars on a map of "
                          f"this bank, but max_traffic={c.max_traffic} caps them; pass "
                          f"max_traffic={asked} (or more) to envs.make for all of them",
                          stacklevel=2)
        # Overrides take the dtype of the default, so an int 0 for a float field neither retraces
        # nor mixes dtypes in a batch.
        typed = {k: v if k in ("maps", "dynamics") else jnp.asarray(v, getattr(defaults, k).dtype)
                 for k, v in overrides.items()}
        return defaults.replace(**typed)

    @property
    def default_params(self) -> EnvParams:
        return self.make_params()

    @property
    def test_params(self) -> EnvParams:
        """Parameters drawing episodes from the unseen test map bank."""
        return self.make_params(test=True)

    @staticmethod
    def with_road(state: State, params: EnvParams) -> State:
        """``state`` (one env or stacked) with its map filled in as ``state.road``, for viewers
        and analysis; the env itself reads the map from ``params``."""
        return state.replace(road=road_of(params.maps, state.map_index))

    # ------------------------------------------------------------------ reset
    def reset(self, key: jax.Array, params: EnvParams) -> tuple[State, TimeStep]:
        c = self.config
        k_map, k_lane, k_acc, k_traffic, k_ego, k_phase, k_next = jax.random.split(key, 7)
        num_maps = params.maps.length.shape[0]
        map_index = jax.random.randint(k_map, (), 0, num_maps)
        road = road_view(params.maps, map_index)

        seg = road.route[0]
        lane = jax.random.randint(k_lane, (), 0, road.num_lanes[seg])
        s = jnp.float32(SPAWN_LONGITUDE)
        d = (lane + 0.5) * road.lane_width[seg]
        xy, heading = frenet_to_world(road, seg, s, d)
        kin = dynamics.rest_kinematics(xy[0], xy[1], heading)
        ego = EgoState(kin=kin, seg=seg, s=s, d=d, route_pos=jnp.int32(0),
                       last_action=jnp.zeros(2), prev_heading=heading,
                       spec=dynamics.sample_ego_spec(k_ego))

        objects, accident_lane = scene.sample_accidents(k_acc, road, c, params)
        cars = scene.sample_traffic(k_traffic, road, c, params, accident_lane, objects)
        cars = cars.replace(lane_change_phase=jax.random.randint(
            k_phase, cars.lane_change_phase.shape, 0, traffic.LANE_CHANGE_FREQ))
        zero = jnp.bool_(False)
        info, obs = self._observe(road, ego, cars, objects, params,
                                  StepEvents(zero, zero, zero, zero, jnp.int32(0)), map_index,
                                  jnp.int32(0))
        state = State(ego=ego, traffic=cars, objects=objects, info=info, step=jnp.int32(0),
                      map_index=map_index, key=k_next)
        ts = TimeStep(obs=obs, reward=jnp.float32(0.0), cost=jnp.float32(0.0),
                      terminated=zero, truncated=zero, final_obs=obs, info=info)
        return state, ts

    # ------------------------------------------------------------------ step
    def step(self, state: State, action: jax.Array, params: EnvParams) -> tuple[State, TimeStep]:
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(
                f"action must have shape ({self.action_size},) = [steering, throttle/brake] in "
                f"[-1, 1]; got shape {action.shape} (vmap the env for a batch)")
        c = self.config
        road, ego = road_view(params.maps, state.map_index), state.ego
        nonfinite = jnp.sum(~jnp.isfinite(action)).astype(jnp.int32)
        action = dynamics.sanitize_action(action)

        kin = dynamics.step_vehicle(ego.kin, action, ego.spec, params.dynamics)
        new_xy = jnp.stack([kin.x, kin.y])
        last = road.route_length - 1
        next_seg = road.route[jnp.minimum(ego.route_pos + 1, last)]
        ego_frenet = world_to_frenet(road, new_xy)  # (S,) each: localisation and traffic share it
        loc = localize(road, new_xy, jnp.stack([ego.seg, next_seg]), frenet=ego_frenet)

        ego_on_road = traffic.EgoOnRoad(
            route_pos=ego.route_pos, seg=loc.seg, s=loc.s, d=loc.d, frenet=ego_frenet,
            speed=kin.speed, length=ego.spec.length, width=ego.spec.width)
        cars = traffic.step_traffic(state.traffic, state.objects, road, ego_on_road,
                                    params.traffic_speed_kmh, params.dynamics, state.step,
                                    junctions=c.junctions, branching=c.branching)

        rolled = contacts.roll(state.objects, params.dynamics.dt)
        hit = contacts.detect(kin, ego.spec, cars, rolled)
        crash_vehicle, crash_object = hit.crash_vehicle, hit.crash_object
        old = ego.kin
        kin, cars, objects, crashed = contacts.respond(old, kin, ego.spec, state.traffic, cars,
                                                       rolled, hit)
        seg = jnp.where(crashed, ego.seg, loc.seg)
        s = jnp.where(crashed, ego.s, loc.s)
        d = jnp.where(crashed, ego.d, loc.d)
        on_road = jnp.where(crashed, True, loc.on_road)
        xy = jnp.stack([kin.x, kin.y])

        pos_of_seg = road.seg_route_pos[seg]
        route_pos = jnp.maximum(ego.route_pos, pos_of_seg)
        final_seg = road.route[last]
        width = road.road_width[seg]
        arrive = ((seg == final_seg) & (s > road.length[seg] - ARRIVE_WINDOW)
                  & (s < road.length[seg] + ARRIVE_WINDOW) & (d >= 0.0) & (d <= width))
        off_edge = self._touches_edge(road, seg, s, d, kin, ego.spec)
        if self.config.stray_lines:
            off_edge = off_edge | self._touches_stray_line(road, kin, ego.spec)
        out_of_road = ~arrive & (~on_road | off_edge)

        # Progress along the ego's lane since the last step (MetaDrive projects both positions
        # on the current lane; off the route, on the route's current segment instead).
        on_route = pos_of_seg >= 0
        ref_seg = jnp.where(on_route, seg, road.route[route_pos])
        ref_s, ref_d = frenet_on_segment(road, ref_seg, xy)
        s_last, _ = frenet_on_segment(road, ref_seg, jnp.stack([old.x, old.y]))
        lane_d = (jnp.clip(jnp.floor(ref_d / road.lane_width[ref_seg]), 0,
                           road.num_lanes[ref_seg] - 1) + 0.5) * road.lane_width[ref_seg]
        progress = (ref_s - s_last) * (1.0 + road.curvature[ref_seg] * lane_d)
        yaw_rate = observation.yaw_rate_feature(kin.heading, old.heading)
        yaw_ref, steer_ref = reward.curve_references(road, seg, lane_d, kin.speed)
        r = reward.step_reward(params, progress, kin.speed, arrive, out_of_road, crash_vehicle,
                               crash_object, yaw_rate, yaw_ref, action[0], steer_ref)
        cost = reward.step_cost(params, out_of_road, crash_vehicle, crash_object)

        new_ego = EgoState(kin=kin, seg=seg, s=s, d=d, route_pos=route_pos, last_action=action,
                           prev_heading=old.heading, spec=ego.spec)
        step_count = state.step + 1
        events = StepEvents(crash_vehicle, crash_object, out_of_road, arrive, nonfinite)
        info, obs = self._observe(road, new_ego, cars, objects, params, events, state.map_index,
                                  step_count)
        terminated = arrive | out_of_road
        truncated = ~terminated & (step_count >= params.horizon)
        key, _ = jax.random.split(state.key)
        new_state = state.replace(ego=new_ego, traffic=cars, objects=objects, info=info,
                                  step=step_count, key=key)
        ts = TimeStep(obs=obs, reward=r.astype(jnp.float32), cost=cost.astype(jnp.float32),
                      terminated=terminated, truncated=truncated, final_obs=obs, info=info)
        return new_state, ts

    # ------------------------------------------------------------------ pieces
    @staticmethod
    def _touches_edge(road: RoadMap, seg, s, d, kin, spec):
        """Whether a corner of the ego's body lies beyond a continuous road edge."""
        _, lane_heading = reference_pose(road, seg, s)
        rel = kin.heading - lane_heading
        half_l, half_w = 0.5 * spec.length, 0.5 * spec.width
        corner_x = jnp.array([1.0, 1.0, -1.0, -1.0]) * half_l
        corner_y = jnp.array([1.0, -1.0, 1.0, -1.0]) * half_w
        left_offset = corner_x * jnp.sin(rel) + corner_y * jnp.cos(rel)
        corner_d = d - left_offset
        beyond_left = (jnp.min(corner_d) < 0.0) & (road.left_line[seg] == LINE_CONTINUOUS)
        beyond_right = (jnp.max(corner_d) > road.road_width[seg]) & (road.right_line[seg] == LINE_CONTINUOUS)
        return beyond_left | beyond_right

    @staticmethod
    def _touches_stray_line(road: RoadMap, kin, spec):
        """Whether the ego's body touches one of the map's stray ramp lines (``RoadMap``)."""
        touch = box_segment_overlap(jnp.stack([kin.x, kin.y]), kin.heading, spec.length,
                                    spec.width, road.stray_lines[:, 0], road.stray_lines[:, 1],
                                    STRAY_LINE_HALF_WIDTH)
        return jnp.any(touch & road.stray_line_valid)

    def _observe(self, road, ego, cars, objects, params, events: StepEvents, map_index, step_count):
        kin = ego.kin
        xy = jnp.stack([kin.x, kin.y])
        ego_obs = observation.ego_features(road, ego.seg, ego.s, ego.d, kin.heading, kin.speed,
                                           ego.last_action, ego.prev_heading)
        navi = observation.navigation_features(road, ego.route_pos, xy, kin.heading)
        boxes = observation.all_boxes(cars, objects)
        scan = observation.lidar_features(xy, kin.heading, boxes, objects,
                                          self.config.num_lidar_rays, params.lidar_range)
        obs = jnp.concatenate([ego_obs, navi, scan]).astype(jnp.float32)

        ttc = feasibility.min_ttc(observation.ego_box(ego), boxes, objects, params.lidar_range)
        _, lane_heading = reference_pose(road, ego.seg, ego.s)
        rel_heading = dynamics.wrap_angle(kin.heading - lane_heading)
        width = road.road_width[ego.seg]
        label = feasibility.label(params, kin.speed, ttc, rel_heading, ego.d, width - ego.d, width,
                                  ego.spec.width, events.crash_vehicle | events.crash_object,
                                  events.out_of_road, events.arrive)
        total = road.route_s0[road.route_length - 1] + road.length[road.route[road.route_length - 1]]
        # Along the route: on the ego's route segment (off the route: the last one it reached).
        route_seg = road.route[ego.route_pos]
        s_on_route = jnp.where(road.seg_route_pos[ego.seg] >= 0, ego.s,
                               frenet_on_segment(road, route_seg, xy)[0])
        done_s = road.route_s0[ego.route_pos] + jnp.clip(s_on_route, 0.0, road.length[route_seg])
        info = Info(crash_vehicle=events.crash_vehicle, crash_object=events.crash_object,
                    out_of_road=events.out_of_road, arrive_dest=events.arrive,
                    route_completion=jnp.clip(done_s / total, 0.0, 1.0).astype(jnp.float32),
                    feasibility=label, min_ttc=ttc.astype(jnp.float32),
                    speed_kmh=(kin.speed * 3.6).astype(jnp.float32),
                    nonfinite_action=events.nonfinite_action, map_index=map_index.astype(jnp.int32),
                    step=step_count)
        return info, obs
