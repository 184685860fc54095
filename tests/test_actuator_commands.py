"""PD actuator with latency, command sampling and waypoint tracking."""

import numpy as np

from common.tasks import TERRAINS
from sim.actuator import DelayedPDActuator
from sim.commands import WaypointTracker, heading_yaw_rate, sample_commands
from sim.config import CommandConfig

LIMIT = np.array([23.7, 23.7, 35.55] * 4, np.float32)


def make_pd(latency: list[int]) -> DelayedPDActuator:
    pd = DelayedPDActuator(len(latency), LIMIT, max_latency=max(latency))
    pd.kp[:], pd.kd[:], pd.latency[:] = 28.0, 0.65, latency
    return pd


def test_pd_law_and_clipping() -> None:
    pd = make_pd([0])
    q, qd = np.zeros((1, 12), np.float32), np.full((1, 12), 2.0, np.float32)
    pd.set_target(np.full((1, 12), 0.1, np.float32))
    np.testing.assert_allclose(pd.torques(q, qd), 28.0 * 0.1 - 0.65 * 2.0, rtol=1e-6)
    pd.set_target(np.full((1, 12), 5.0, np.float32))
    np.testing.assert_allclose(pd.torques(q, qd)[0], LIMIT)  # 140 N*m clipped to the motor limit
    pd.strength[:] = 0.5
    pd.set_target(np.full((1, 12), 0.1, np.float32))
    np.testing.assert_allclose(pd.torques(q, qd), 0.5 * (2.8 - 1.3), rtol=1e-6)


def test_latency_delays_targets_by_k_physics_steps() -> None:
    pd = make_pd([0, 3])
    q = qd = np.zeros((2, 12), np.float32)
    pd.reset(np.array([0, 1]), np.zeros((2, 12), np.float32))
    pd.set_target(np.full((2, 12), 0.5, np.float32))
    seen = [pd.torques(q, qd)[:, 0].copy() for _ in range(5)]
    np.testing.assert_allclose([s[0] for s in seen], [14.0] * 5)
    np.testing.assert_allclose([s[1] for s in seen], [0, 0, 0, 14.0, 14.0])


def test_commands_per_task() -> None:
    cfg, rng = CommandConfig(), np.random.default_rng(0)
    ids = np.array([TERRAINS.index(t) for t in ["flat", "gap", "climb_up", "ascend"] * 500])
    cmd, heading = sample_commands(ids, cfg, rng)
    point = np.isin(ids, [TERRAINS.index(t) for t in ("gap", "climb_up")])
    assert np.all(cmd[point, 1:] == 0) and np.all((cmd[point, 0] >= 0) & (cmd[point, 0] <= 1))
    vel = cmd[~point]
    assert vel[:, 0].min() < -0.9 and vel[:, 0].max() > 0.9
    assert np.abs(vel[:, 1]).max() <= 0.5 and np.abs(vel[:, 1]).max() > 0.45
    assert np.abs(heading).max() <= np.pi and heading.min() < -3.0 and heading.max() > 3.0


def test_the_yaw_rate_command_turns_towards_the_heading_within_the_papers_range() -> None:
    cfg = CommandConfig()
    heading = np.array([0.5, -0.5, 3.0, -3.0, 0.1], np.float32)
    yaw = np.array([0.0, 0.0, -3.0, 3.0, 0.1], np.float32)
    w = heading_yaw_rate(heading, yaw, cfg)
    # k * error, the error wrapped the short way round (6 rad apart is 0.28 rad the other way)
    np.testing.assert_allclose(w[:2], [0.25, -0.25], rtol=1e-5)
    np.testing.assert_allclose(w[2:4], [-0.5 * (2 * np.pi - 6.0), 0.5 * (2 * np.pi - 6.0)],
                               rtol=1e-4)  # fmt: skip
    assert w[4] == 0.0
    far = heading_yaw_rate(np.array([3.0], np.float32), np.array([0.0], np.float32), cfg)
    assert far[0] == cfg.velocity_wz[1], "clipped to the paper's w_z range"


def test_waypoints_advance_and_goal() -> None:
    wp = WaypointTracker(2, 4, radius=0.2)
    wp.reset(np.array([0, 1]), [np.array([[1.0, 0, 0], [2.0, 0, 0]]), np.array([[5.0, 0, 0]])])
    wp.update(np.array([[0.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_array_equal(wp.target()[:, 0], [1.0, 5.0])
    wp.update(np.array([[0.9, 0.05], [0.0, 0.0]]))
    np.testing.assert_array_equal(wp.target()[:, 0], [2.0, 5.0])
    assert not wp.goal_reached.any()
    wp.update(np.array([[1.95, 0.0], [4.9, 0.0]]))
    np.testing.assert_array_equal(wp.goal_reached, [True, True])
    np.testing.assert_array_equal(wp.target()[:, 0], [2.0, 5.0])  # stays on the final goal


def test_a_waypoint_passed_off_the_centreline_counts_as_reached() -> None:
    wp = WaypointTracker(1, 3, radius=0.2)
    wp.reset(np.array([0]), [np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])])
    wp.update(np.array([[0.99, 0.3]]))  # 0.3 m to the side, not yet past
    assert wp.target()[0, 0] == 1.0
    wp.update(np.array([[1.01, 0.3]]))  # past its x, never within 0.2 m
    assert wp.target()[0, 0] == 2.0
    wp.update(np.array([[2.5, 0.3]]))
    wp.update(np.array([[3.05, -0.3]]))  # past the goal line: the goal counts as reached
    assert wp.goal_reached[0]
