"""SafeDrive's IDM traffic against MetaDrive's, recorded by ``experiments/record_metadrive.py
--traffic`` (``tests/data/metadrive/traffic.npz``): the steady gap behind a slower or standing
leader, and the speed of traffic driving alone on the paper's maps.
"""
from __future__ import annotations

import numpy as np
import pytest

import envs
from experiments import record_metadrive, traffic_stats


@pytest.fixture(scope="module")
def recorded(metadrive_data):
    with np.load(metadrive_data / "traffic.npz") as f:
        return {k: f[k] for k in f.files}


def test_follow_gaps_match_metadrive(recorded):
    """Behind a leader at 10, 15 or 20 km/h the follower settles 25.3 / 30.0 / 30.0 m back in
    MetaDrive (centre to centre; IDM's desired gap in its mixed units, capped by the 30 m its
    IDM looks ahead) and stops 10.0 m behind a standing car. A jam distance of 5 m or a time
    gap in m/s would miss by metres."""
    ours = traffic_stats.follow_gaps(tuple(float(k) for k in recorded["leader_kmh"]))
    tail = record_metadrive.FOLLOW_TAIL
    steady = ours["gap"][:, -tail:].mean(axis=1)
    steady_md = recorded["gap"][:, -tail:].mean(axis=1)
    np.testing.assert_allclose(steady, steady_md, rtol=0.03)
    moving = recorded["leader_kmh"] > 0
    np.testing.assert_allclose(ours["follower_speed"][moving, -tail:].mean(axis=1) * 3.6,
                               recorded["leader_kmh"][moving], rtol=0.05)


@pytest.mark.slow
def test_traffic_alone_drives_and_changes_lanes_as_metadrives(recorded):
    """Every block's cars started at once, the ego parked off the map: SafeDrive-v1's moving
    cars (256 envs, about 2,500 cars) against MetaDrive's on its maps 1000-1039 (26.7 km/h,
    moving 95% of the time, 0.321 lane crossings per 100 m driven). Measured: 24.4 km/h, 92%
    and 0.293 (-9%). Before overtaking was allowed on the approach to a junction and the
    target lane's gaps counted vehicles by their centre, as MetaDrive's IDM does: 0.252 (-22%),
    outside the 15% band asserted here."""
    env = envs.make("SafeDrive-v1")
    params = env.make_params(traffic_density=0.12, accident_prob=0.8)
    ours = traffic_stats.statistics(*traffic_stats.rollout(env, params, 256, 1000, 11), 200,
                                    float(params.dynamics.dt))
    theirs = record_metadrive.traffic_summary(recorded)
    assert abs(ours["moving_speed_kmh"] / theirs["moving_speed_kmh"] - 1.0) < 0.15
    assert abs(ours["moving_share"] - theirs["moving_share"]) < 0.10
    assert abs(ours["lane_crossings_per_100m"] / theirs["lane_changes_per_100m"] - 1.0) < 0.15
    assert ours["overlapping_pair_steps"] == 0
