"""The SafeDrive env's static configuration, and the host-side checks of it and of ``EnvParams``.

``EnvConfig`` fixes every array shape (a frozen dataclass, hashed into the compiled function).
Both are validated before anything compiles; a bad value raises a ``ValueError`` that names the
field and its allowed range.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from envs.safedrive import generator
from envs.safedrive.types import CONES_PER_SCENE, EnvParams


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
      max_traffic: traffic car slots per env (every pairwise traffic rule costs K squared);
        a density asking for more cars is capped here (``make_params`` warns). ``None``
        (default): the most cars any map of the training and test banks asks for at
        ``EnvParams``' default density (0.12, the paper's), rounded up to a multiple of 4
        (``traffic_slots``): 16 on ``SafeDrive-v1``'s banks, 20 on ``SafeDrive-v0``'s.
      num_lidar_rays: lidar rays (30).
      train_start_seed, num_train_maps: the training map bank (seeds ``[start, start+num)``).
      test_start_seed, num_test_maps: the unseen test bank; its range must not meet the training one.
      block_vocabulary: ``"straight_curve"`` (Straight and Curve blocks, the default) or ``"full"``
        (MetaDrive's V2 table: ramps, roundabouts, intersections too).
      scenario: a named scenario family (``envs.safedrive.generator.SCENARIOS``: ``in_ramp``,
        ``sharp_left``, ``roundabout``, ``intersection``) for both banks instead of random maps.
      stray_lines: whether the continuous lines MetaDrive 0.4.3 misplaces on ramp blocks end an
        episode as out of road when the ego touches them, as in MetaDrive (``RoadMap.stray_lines``,
        ``blocks.ramp_stray_lines``). Off by default: on a ramp whose road does not head +x they
        stand across the carriageway, so no driver gets past them.
      brake_onset: whether ``default_params`` and ``test_params`` carry MetaDrive's brake-onset
        transient (``dynamics.with_metadrive_brake_onset``: the first step of a brake pulse
        decelerates more, as MetaDrive's does). Off by default: LSTC trained with it paid nearly
        twice the test cost (README, *Does it learn?*); ``SafeDrive-BrakeOnset-v1`` turns it on.
    """

    num_blocks: int = 3
    num_lanes: int = 3
    lane_width: float = 3.5
    max_segments: int | None = None
    max_traffic: int | None = None
    num_lidar_rays: int = 30
    train_start_seed: int = 1000
    num_train_maps: int = 20
    test_start_seed: int = 1100
    num_test_maps: int = 20
    block_vocabulary: str = "straight_curve"
    scenario: str | None = None
    stray_lines: bool = False
    brake_onset: bool = False

    def __post_init__(self):
        _check("num_blocks", self.num_blocks, 1, 12, integer=True)
        _check("num_lanes", self.num_lanes, 1, 6, integer=True)
        _check("lane_width", self.lane_width, 2.0, 6.0)
        for flag in ("stray_lines", "brake_onset"):
            if not isinstance(getattr(self, flag), bool):
                raise ValueError(f"{flag} must be True or False, got {getattr(self, flag)!r}")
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
        if self.max_traffic is not None:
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
        if self.max_traffic is None:
            object.__setattr__(self, "max_traffic", traffic_slots(self))

    def map_bank(self, start_seed: int, num_maps: int):
        """The ``RoadMap`` bank of the maps of seeds ``[start_seed, start_seed + num_maps)``
        (made once per process and config). Cached without the traffic slots, which
        ``traffic_slots`` resolves from these very banks."""
        return _map_bank(dataclasses.replace(self, max_traffic=1, stray_lines=False,
                                             brake_onset=False), start_seed,
                         num_maps)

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


@functools.lru_cache(maxsize=16)
def _map_bank(config: EnvConfig, start_seed: int, num_maps: int):
    return generator.make_map_bank(range(start_seed, start_seed + num_maps), config.map_spec())


def most_cars_asked(maps, num_blocks: int, density: float) -> int:
    """The most cars any map of the bank ``maps`` asks for at ``density``
    (``generator.block_car_counts`` summed over its blocks)."""
    counts = generator.block_car_counts(maps, num_blocks, float(density))
    return int(np.max(np.sum(np.asarray(counts), axis=-1)))


def traffic_slots(config: EnvConfig) -> int:
    """The default ``max_traffic`` of ``config``: the most cars a map of its training or test
    bank asks for at ``EnvParams``' default density, rounded up to a multiple of 4 (at least 4)."""
    density = EnvParams.__dataclass_fields__["traffic_density"].default
    most = max(most_cars_asked(config.map_bank(start, num), config.num_blocks, density)
               for start, num in ((config.train_start_seed, config.num_train_maps),
                                  (config.test_start_seed, config.num_test_maps)))
    return max(4, 4 * math.ceil(most / 4))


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
