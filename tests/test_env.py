"""Batched Go1 env: standing, episodes, assignments, observations, bad input, seeds."""

import numpy as np
import pytest

from common.tasks import STUDENT, TEACHER, TERRAINS
from cts.config import make_config
from sim.env import Go1VecEnv, classify_episode
from sim.observations import HEIGHT_SCAN_POINTS

FLAT, ASCEND, GAP = TERRAINS.index("flat"), TERRAINS.index("ascend"), TERRAINS.index("gap")


def make_env(n: int = 4, seed: int = 0, **env_overrides) -> Go1VecEnv:
    cfg = make_config({"env": env_overrides})
    return Go1VecEnv(cfg.env, seed=seed, num_envs=n)


def assign_all(env: Go1VecEnv, task: int, level: int = 0, group: int = TEACHER) -> None:
    n = env.num_envs
    env.assign(np.arange(n), np.full(n, task), np.full(n, level), np.full(n, group))


def zeros(env: Go1VecEnv) -> np.ndarray:
    return np.zeros((env.num_envs, 12), np.float32)


@pytest.fixture(scope="module")
def flat_env() -> Go1VecEnv:
    return make_env(4)


def test_stands_two_seconds_under_pd(flat_env: Go1VecEnv) -> None:
    assign_all(flat_env, FLAT)
    flat_env.reset()
    for _ in range(100):  # 100 policy steps = 2 s
        res = flat_env.step(zeros(flat_env))
        assert not res.terminated.any() and not res.timed_out.any()
    q = flat_env.qpos
    assert np.all(q[:, 2] > 0.22), q[:, 2]
    assert np.all(res.obs.proprio[:, 8] < -0.98)  # projected gravity z: upright
    assert np.all(np.linalg.norm(flat_env.qvel[:, 0:3], axis=1) < 0.05)


def test_observation_shapes_and_groups() -> None:
    env = make_env(4)
    env.assign(np.arange(4), np.array([FLAT, ASCEND, GAP, FLAT]), np.array([0, 2, 3, 5]),
               np.array([TEACHER, STUDENT, TEACHER, STUDENT]))  # fmt: skip
    obs = env.reset()
    assert obs.proprio.shape == (4, 45) and obs.proprio.dtype == np.float32
    assert obs.proprio_history.shape == (4, 10, 45) and obs.proprio_history.dtype == np.float32
    assert obs.depth.shape == (4, 48, 64) and obs.depth.dtype == np.float32
    assert obs.heightmap.shape == (4, 187) and obs.heightmap.dtype == np.float32
    assert obs.privileged.shape == (4, 56) and obs.privileged.dtype == np.float32
    np.testing.assert_array_equal(obs.task_id, [FLAT, ASCEND, GAP, FLAT])
    np.testing.assert_array_equal(obs.group, [TEACHER, STUDENT, TEACHER, STUDENT])
    assert not obs.depth[[0, 2]].any(), "teacher envs get no depth"
    assert obs.depth[1].std() > 0 and obs.depth[3].std() > 0
    np.testing.assert_array_equal(obs.proprio_history[:, -1], obs.proprio)
    res = env.step(zeros(env))
    np.testing.assert_array_equal(res.obs.proprio_history[:, -2], obs.proprio)
    # privileged: robot mass column and nominal gains
    e = res.obs.privileged
    np.testing.assert_allclose(e[:, 31], 12.74, rtol=0.01)
    np.testing.assert_allclose(e[:, 32:44], 28.0)
    np.testing.assert_allclose(e[:, 44:56], 0.65)
    np.testing.assert_allclose(e[:, 19:31], env.dof_acc)


def test_reset_to_given_assignment() -> None:
    env = make_env(2)
    env.assign(
        np.arange(2), np.array([GAP, ASCEND]), np.array([4, 1]), np.array([STUDENT, TEACHER])
    )
    env.reset()
    for i, (task, level) in enumerate([(GAP, 4), (ASCEND, 1)]):
        spawn = env.terrain.spawn_point(task, level)
        assert np.linalg.norm(env.qpos[i, 0:2] - spawn[:2]) < 0.75
        assert env.qpos[i, 2] == pytest.approx(spawn[2] + env.cfg.robot.spawn_height)
        assert env.commands[i, 0] >= -1.0
    assert env.commands[0, 1] == 0 and env.commands[0, 2] == 0 and env.commands[0, 0] >= 0
    course = env.terrain.waypoints(GAP, 4)  # laid on the robot's own line along +x
    course[:, 1] = env.spawn_xy[0, 1]
    np.testing.assert_array_equal(env.waypoints.target()[0], course[0])


def test_timeout_is_not_a_termination() -> None:
    env = make_env(2, sim={"episode_length_s": 0.2})  # 10 policy steps
    assign_all(env, FLAT)
    env.reset()
    for _ in range(10):
        res = env.step(zeros(env))
    assert res.timed_out.all() and not res.terminated.any()
    assert len(res.outcomes) == 2 and all(o.timed_out and not o.terminated for o in res.outcomes)
    assert all(o.length == 10 for o in res.outcomes)
    assert env.episode_step.max() == 0, "finished envs were reset"


def test_upside_down_robot_terminates() -> None:
    env = make_env(2)
    assign_all(env, FLAT)
    env.reset()
    env.qpos[0, 3:7] = (0.0, 1.0, 0.0, 0.0)  # rolled over by 180 degrees
    res = env.step(zeros(env))
    assert res.terminated[0] and not res.timed_out[0]
    assert not res.terminated[1]
    (out,) = res.outcomes
    assert out.slot == 0 and out.terminated and not out.timed_out and not out.success
    assert "termination" in out.returns and out.returns["termination"] < 0


def test_an_early_fall_is_a_failure_against_the_whole_episodes_command() -> None:
    env = make_env(1, sim={"episode_length_s": 20.0})
    assign_all(env, FLAT)
    env.reset()
    env.commands[:] = (0.5, 0.0, 0.0)
    for _ in range(100):  # 2 s of a 20 s episode, standing
        env.step(zeros(env))
    env.qpos[0, 3:7] = (0.0, 1.0, 0.0, 0.0)  # then it falls over
    (out,) = env.step(zeros(env)).outcomes
    assert out.terminated and out.length == 101
    # 2.02 s lived at 0.5 m/s, plus the 17.98 s the fall cut off at the same command (the
    # lived part follows the heading, which drifts a little as the robot stands and falls)
    assert out.commanded_distance == pytest.approx(0.5 * 20.0, abs=0.05)
    assert out.distance < 0.5 * out.commanded_distance
    assert out.failure and not out.success


def test_success_failure_rule() -> None:
    d = np.array([5.0, 3.0, 1.0, 1.0, 0.5, 6.0])
    cmd = np.array([20.0, 4.0, 4.0, 1.0, 0.0, 20.0])
    goal = np.array([False, False, False, False, True, False])
    blown = np.array([False, False, False, False, False, True])
    success, failure = classify_episode(d, cmd, goal, blown, tile_size=8.0)
    np.testing.assert_array_equal(success, [True, False, False, False, True, False])
    np.testing.assert_array_equal(failure, [False, False, True, False, False, True])


def test_outcome_of_a_walked_episode() -> None:
    env = make_env(1, sim={"episode_length_s": 0.1})
    assign_all(env, FLAT)
    env.reset()
    env.commands[:] = (1.0, 0.0, 0.0)
    for _ in range(4):
        env.step(zeros(env))
    env.spawn_xy[0] = env.qpos[0, 0:2] - (4.5, 0.0)  # pretend it travelled 4.5 m
    (out,) = env.step(zeros(env)).outcomes
    assert out.success and not out.failure and out.distance == pytest.approx(4.5, abs=0.05)
    assert out.commanded_distance == pytest.approx(0.1, abs=1e-3)
    assert out.task == FLAT and out.level == 0 and out.slot == 0


def test_physics_blowup_ends_only_that_env() -> None:
    def run(inject: bool) -> tuple[Go1VecEnv, list]:
        env = make_env(3)
        assign_all(env, FLAT)
        env.reset()
        env.step(zeros(env))
        if inject:
            env.qvel[1, 2] = np.nan
        results = [env.step(zeros(env)) for _ in range(20)]
        return env, results

    clean_env, clean = run(False)
    env, res = run(True)
    assert res[0].terminated[1] and not res[0].terminated[[0, 2]].any()
    (out,) = res[0].outcomes
    assert out.slot == 1 and out.blew_up and out.failure and not out.success
    assert env.physics_blowups == 1
    assert all(np.isfinite(v).all() for v in out.returns.values())
    for r in res:
        assert np.isfinite(r.reward).all()
        assert all(np.isfinite(t).all() for t in r.reward_terms.values())
        assert all(np.isfinite(v).all() for v in r.obs.as_dict().values())
    assert not any(r.terminated.any() for r in res[1:]), "the reset robot runs on"
    # the neighbours never notice: same states as in a run without the blow-up
    np.testing.assert_allclose(env.qpos[[0, 2]], clean_env.qpos[[0, 2]], atol=1e-9)
    np.testing.assert_allclose(res[0].obs.proprio[[0, 2]], clean[0].obs.proprio[[0, 2]], atol=1e-9)


def test_assignment_applies_from_the_next_episode() -> None:
    env = make_env(1, sim={"episode_length_s": 0.2})
    assign_all(env, FLAT)
    env.reset()
    env.step(zeros(env))
    env.assign(np.array([0]), GAP, 5, STUDENT)
    for _ in range(8):
        res = env.step(zeros(env))
        assert res.obs.task_id[0] == FLAT and res.obs.group[0] == TEACHER
    res = env.step(zeros(env))  # timeout: the finished episode is reported as it ran
    (out,) = res.outcomes
    assert (out.task, out.level, out.group) == (FLAT, 0, TEACHER)
    assert res.obs.task_id[0] == GAP and res.obs.group[0] == STUDENT and env.level[0] == 5
    spawn = env.terrain.spawn_point(GAP, 5)
    assert np.linalg.norm(env.qpos[0, 0:2] - spawn[:2]) < 0.75


def test_commanded_distance_follows_the_heading() -> None:
    env = make_env(1, sim={"episode_length_s": 0.4})  # 20 policy steps
    assign_all(env, FLAT)
    env.reset()
    env.commands[:] = (0.5, 0.0, 0.0)
    env.qpos[0, 3:7] = (1.0, 0.0, 0.0, 0.0)  # facing +x
    for k in range(20):
        if k == 10:  # turn the robot by 90 degrees: the rest of the command points along +y
            env.qpos[0, 3:7] = (np.cos(np.pi / 4) * np.array([1, 0, 0, 0])
                                + np.sin(np.pi / 4) * np.array([0, 0, 0, 1]))  # fmt: skip
        res = env.step(zeros(env))
    (out,) = res.outcomes
    leg = 0.5 * 10 * env.policy_dt  # 0.1 m per half
    assert out.commanded_distance == pytest.approx(np.hypot(leg, leg), rel=0.05)


@pytest.mark.parametrize(
    ("actions", "message"),
    [
        (np.zeros((3, 12)), "shape"),
        (np.zeros((4, 11)), "shape"),
        (np.zeros(48), "shape"),
        (np.full((4, 12), np.nan), "NaN or inf"),
        (np.full((4, 12), np.inf), "NaN or inf"),
    ],
)
def test_bad_actions_raise(flat_env: Go1VecEnv, actions: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        flat_env.step(actions)


def test_bad_assignment_lengths_and_values_raise(flat_env: Go1VecEnv) -> None:
    with pytest.raises(ValueError, match="2 values for 3 env ids"):
        flat_env.assign(np.arange(3), np.array([0, 1]), 0, 0)
    with pytest.raises(ValueError, match="whole numbers"):
        flat_env.assign(np.array([0]), 0, 2.7, 0)
    with pytest.raises(ValueError, match="env ids"):
        flat_env.assign(np.array([7]), 0, 0, 0)


@pytest.mark.parametrize(
    ("task", "level", "group", "message"),
    [(len(TERRAINS), 0, 0, "unknown task"), (-1, 0, 0, "unknown task"), (0, 6, 0, "outside 0..5"),
     (0, -1, 0, "outside 0..5"), (0, 0, 2, "group")],
)  # fmt: skip
def test_bad_assignments_raise(
    flat_env: Go1VecEnv, task: int, level: int, group: int, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        flat_env.assign(np.array([0]), np.array([task]), np.array([level]), np.array([group]))


def test_seeds_reproduce() -> None:
    def run(seed: int) -> np.ndarray:
        env = make_env(3, seed=seed, domain_rand={"enabled": True})
        env.assign(np.arange(3), np.array([FLAT, ASCEND, GAP]), np.array([1, 3, 2]),
                   np.array([TEACHER, STUDENT, TEACHER]))  # fmt: skip
        env.reset()
        rng = np.random.default_rng(7)
        for _ in range(15):
            obs = env.step(rng.normal(0, 0.3, (3, 12)).astype(np.float32)).obs
        return np.concatenate([obs.proprio.ravel(), obs.privileged.ravel(), obs.depth.ravel()])

    a, b, c = run(1), run(1), run(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_domain_randomization_switch() -> None:
    off = make_env(8)
    assign_all(off, FLAT)
    off.reset()
    assert np.all(off.actuator.kp == 28.0) and np.all(off.robot_mass == off.robot_mass[0])
    on = make_env(8, domain_rand={"enabled": True})
    assign_all(on, FLAT)
    on.reset()
    assert on.actuator.kp.std() > 0 and on.robot_mass.std() > 0
    assert on.actuator.latency.max() <= 4
    obs = on.step(zeros(on)).obs
    np.testing.assert_allclose(obs.privileged[:, 31], on.robot_mass, rtol=1e-6)
    np.testing.assert_allclose(obs.privileged[:, 32:44], on.actuator.kp, rtol=1e-6)


def test_physics_dt_and_decimation_configurable() -> None:
    env = make_env(1, sim={"dt": 0.004, "decimation": 5})
    assert env.model.opt.timestep == pytest.approx(0.004)
    assert env.policy_dt == pytest.approx(0.02)
    assign_all(env, FLAT)
    env.reset()
    t0 = env.data.time
    env.step(zeros(env))
    assert env.data.time - t0 == pytest.approx(0.02)


def test_heightmap_scan_on_a_known_step() -> None:
    env = make_env(1)
    assign_all(env, ASCEND, level=5)
    env.reset()
    grid = env.terrain.grid
    x0, y = env.terrain.spawn_point(ASCEND, 5)[:2]
    xs = x0 + (np.arange(0, 150) + 0.5) * grid.cell  # 3 m profile along +x at the centre line
    profile = grid.sample(xs, np.full_like(xs, y))
    first = np.flatnonzero(profile > profile[0] + 0.01)[0]
    riser = xs[first] - grid.cell / 2
    assert profile[first] - profile[0] == pytest.approx(env.terrain.parameter(ASCEND, 5), abs=1e-4)
    base_x = riser - 0.35  # the riser lies midway between scan rows at 0.3 and 0.4 m
    for yaw in (0.0, np.pi / 2):
        env.qpos[0, 0:3] = (base_x, y, profile[0] + 0.6)
        env.qpos[0, 3:7] = (np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
        obs = env.step(zeros(env)).obs  # in the air for one step: it drops by ~2 mm
        now_x = env.qpos[0, 0]
        px, py = HEIGHT_SCAN_POINTS[:, 0], HEIGHT_SCAN_POINTS[:, 1]
        dx = np.cos(yaw) * px - np.sin(yaw) * py  # world x offset of each scan point
        h = np.interp(now_x + dx, xs, profile)  # profile is constant away from risers
        expect = np.clip(env.qpos[0, 2] - 0.5 - h, -1, 1) * 5.0
        np.testing.assert_allclose(obs.heightmap[0], expect, atol=1e-4)
        sees_step = obs.heightmap[0] < obs.heightmap[0].max() - 0.1
        if yaw == 0.0:
            np.testing.assert_array_equal(sees_step, px > 0.35)
        else:  # facing +y, the step is on the robot's right (negative scan y)
            np.testing.assert_array_equal(sees_step, py < -0.35)


def test_depth_held_between_updates() -> None:
    env = make_env(1, observations={"depth": {"update_interval": 5}})
    assign_all(env, ASCEND, level=5, group=STUDENT)
    env.reset()
    images = []
    for _ in range(10):
        env.qpos[0, 0] += 0.05  # move the robot so the view changes every step
        images.append(env.step(zeros(env)).obs.depth[0].copy())
    changed = [not np.array_equal(images[i], images[i - 1]) for i in range(1, 10)]
    # episode_step after step k is k+1; updates happen when it is a multiple of 5
    assert changed == [False, False, False, True, False, False, False, False, True]


def test_observation_noise_per_group() -> None:
    def first_obs(noisy_students: bool):
        noise = {"enabled": noisy_students}
        env = make_env(2, seed=3, observations={"noise_student": noise})
        env.assign(np.arange(2), np.full(2, FLAT), np.zeros(2), np.array([TEACHER, STUDENT]))
        return env.reset()

    clean, noisy = first_obs(False), first_obs(True)
    np.testing.assert_array_equal(clean.proprio[0], noisy.proprio[0])
    np.testing.assert_array_equal(clean.heightmap[0], noisy.heightmap[0])
    diff = noisy.proprio[1] - clean.proprio[1]
    assert np.all(diff[:3] == 0), "commands carry no noise"
    assert np.abs(diff[3:6]).max() <= 0.2 * 0.25 + 1e-6 and np.abs(diff[3:6]).max() > 0
    assert np.abs(diff[21:33]).max() <= 1.5 * 0.05 + 1e-6 and np.abs(diff[21:33]).max() > 0
    assert not np.array_equal(clean.heightmap[1], noisy.heightmap[1])


def test_contact_friction_is_the_robot_geoms() -> None:
    env = make_env(4, domain_rand={"enabled": True})
    assign_all(env, FLAT)
    env.reset()
    for _ in range(5):
        env.step(zeros(env))
    m, d = env.model, env.data
    seen = 0
    for c in d.contact[: d.ncon]:
        robot_geom = c.geom2 if m.geom_bodyid[c.geom1] == 0 else c.geom1
        assert c.friction[0] == pytest.approx(m.geom_friction[robot_geom, 0])
        seen += 1
    assert seen >= 4 * 4  # every foot of every robot is down
    drawn = [m.geom_friction[g[0], 0] for g in env.robot_geoms]
    lo, hi = env.cfg.domain_rand.friction
    assert all(lo <= f <= hi for f in drawn) and np.std(drawn) > 0


def test_domain_randomization_covers_every_parameter() -> None:
    env = make_env(16, domain_rand={"enabled": True, "push_interval_s": 0.04})  # push every 2
    assign_all(env, FLAT)
    env.reset()
    dr = env.cfg.domain_rand
    offset = env.model.body_ipos[env.trunk_ids] - env._base_ipos
    assert np.all((offset >= dr.com_offset[0]) & (offset <= dr.com_offset[1])) and offset.std() > 0
    s = env.actuator.strength
    assert np.all((s >= dr.motor_strength[0]) & (s <= dr.motor_strength[1])) and s.std() > 0
    lat = env.actuator.latency
    assert lat.min() >= dr.latency_steps[0] and lat.max() <= dr.latency_steps[1]
    assert len(set(lat.tolist())) > 1
    kd = env.actuator.kd / env.cfg.robot.kd
    assert np.all((kd >= dr.kd_scale[0]) & (kd <= dr.kd_scale[1])) and kd.std() > 0
    env.step(zeros(env))
    before = env.qvel[:, 0:2].copy()
    env.step(zeros(env))  # episode step 2: a push adds up to 0.5 m/s to the base velocity
    kick = np.abs(env.qvel[:, 0:2] - before)
    assert kick.max() > 0.05 and kick.max() <= dr.push_velocity + 0.1


def test_fixed_commands_hold_for_the_episode_and_robots_face_the_course() -> None:
    """Fixed commands hold for whole episodes: set or cleared, they take effect at each
    env's next reset, and neither resampling nor heading following touches them."""
    from sim.math_utils import quat_to_rot, yaw_of

    env = make_env(n=3, commands={"resample_interval_s": 0.1})  # 5 policy steps
    assign_all(env, TERRAINS.index("flat"))  # a velocity task: random headings when sampled
    fixed = np.array([[0.5, 0.0, 0.0], [0.75, 0.0, 0.0], [1.0, 0.0, 0.2]], np.float32)
    env.fix_commands(fixed)
    env.reset()
    assert np.abs(yaw_of(quat_to_rot(env.qpos[:, 3:7]))).max() <= 0.1
    for _ in range(12):  # past two resampling times
        res = env.step(zeros(env))
    np.testing.assert_array_equal(env.commands, fixed)
    assert res.base_lin_vel.shape == (3, 3) and res.base_ang_vel.shape == (3, 3)
    env.fix_commands(None)  # from the next episode on: this one keeps its commands
    for _ in range(6):
        env.step(zeros(env))
    np.testing.assert_array_equal(env.commands, fixed)
    env.end_episodes(np.arange(3))
    for _ in range(6):
        env.step(zeros(env))
    assert not np.array_equal(env.commands, fixed)  # sampled again
    with pytest.raises(ValueError, match="finite"):
        env.fix_commands(np.zeros((2, 3)))


def test_end_episodes_times_out_the_slots_at_the_next_step_under_their_new_assignment() -> None:
    env = make_env(n=3)
    assign_all(env, TERRAINS.index("flat"))
    env.reset()
    for _ in range(3):
        env.step(zeros(env))
    env.assign(np.array([1]), TERRAINS.index("gap"), 2, TEACHER)
    env.end_episodes(np.array([1]))
    res = env.step(zeros(env))
    assert res.timed_out.tolist() == [False, True, False]
    assert not res.terminated.any()
    assert [o.slot for o in res.outcomes] == [1] and res.outcomes[0].length == 4
    assert env.task.tolist() == [0, TERRAINS.index("gap"), 0] and env.level[1] == 2
    assert env.episode_step.tolist() == [4, 0, 4]
    assert not env.step(zeros(env)).timed_out.any()  # a request ends one episode only


@pytest.mark.parametrize("terrain", ["gap", "climb_up"])
def test_base_height_is_measured_from_the_ground_under_the_robot(terrain: str) -> None:
    # stand a robot on flat ground just before a pit or a riser (level 5): the ground
    # ahead, which the heightmap scan covers, must not move its base height
    env = make_env(1)
    task = TERRAINS.index(terrain)
    assign_all(env, task, level=5)
    env.reset()
    grid = env.terrain.grid
    spawn = env.terrain.spawn_point(task, 5)
    xs = spawn[0] + np.arange(0.0, 6.0, 0.02)
    ys = np.full_like(xs, spawn[1])
    h = grid.sample(xs, ys)
    step = np.flatnonzero(np.abs(np.diff(h)) > 0.3)[0]  # the first edge of 0.3 m or more
    x = xs[step] - 0.45  # base 0.45 m before it: all four feet on the near side
    ground = float(grid.sample(np.array([x]), np.array([spawn[1]]))[0])
    assert np.allclose(grid.sample(x + np.linspace(-0.4, 0.3, 36), np.full(36, spawn[1])), ground)
    env.qpos[0, 0:3] = (x, spawn[1], ground + 0.32)
    env.qpos[0, 3:7] = (1.0, 0.0, 0.0, 0.0)
    env.qvel[0] = 0.0
    env.step(zeros(env))
    height = env.base_height()[0]
    assert height == pytest.approx(env.qpos[0, 2] - ground, abs=1e-4)
    scan = env._scan(env.qpos, np.zeros(1))[0]
    assert abs((env.qpos[0, 2] - scan.mean()) - height) > 0.02  # what the scan mean read


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_waypoint_term_rewards_a_straight_walk_from_the_spawn(seed: int) -> None:
    # the env's waypoints for a robot spawned off the centreline (up to 0.3 m), walked
    # straight along +x at the command's speed by script (the tracker and the term, not
    # the physics) over the whole tile to its goal
    from test_rewards import call, make_state

    env = make_env(1, seed=seed)
    assign_all(env, GAP, level=2)
    env.reset()
    offset = env.spawn_xy[0, 1] - env.terrain.spawn_point(GAP, 2)[1]
    vx, pos, values = 0.6, env.spawn_xy.copy(), []
    while not env.waypoints.goal_reached[0]:
        env.waypoints.update(pos)
        s = make_state(
            1,
            commands=[[vx, 0.0, 0.0]],
            lin_vel_world=[[vx, 0.0, 0.0]],
            base_pos=[[pos[0, 0], pos[0, 1], 0.3]],
            waypoint=env.waypoints.target(),
        )
        values.append(float(call("waypoint", s)[0]))
        pos[0, 0] += vx * env.policy_dt
        assert len(values) < 2000, "the walk never reached the goal"
    assert min(values) > 0.99, f"a step of the walk {offset:+.2f} m off was not fully rewarded"


@pytest.mark.parametrize("leg_contact_ends", [False, True])
def test_hip_or_thigh_contact_ends_an_episode_only_when_configured(
    leg_contact_ends: bool,
) -> None:
    env = make_env(2, termination={"leg_contact_ends": leg_contact_ends})
    assign_all(env, FLAT)
    env.reset()
    env.qpos[0, 2] = 0.10  # crouched, thighs swung back onto the ground, trunk clear
    env.qpos[0, 7:] = np.tile([0.0, -0.5, -0.9], 4)
    res = env.step(zeros(env))
    assert res.terminated[0] == leg_contact_ends and not res.terminated[1]
    if leg_contact_ends:
        (out,) = res.outcomes
        assert out.ended_by == "leg_contact" and out.leg_contact
        return
    env.end_episodes(np.arange(2))  # the episode runs on; its outcome records the touch
    outs = {o.slot: o for o in env.step(zeros(env)).outcomes}
    assert outs[0].ended_by == outs[1].ended_by == "timeout"
    assert outs[0].leg_contact and not outs[1].leg_contact


def test_each_end_names_its_cause() -> None:
    env = make_env(3)
    assign_all(env, FLAT)
    env.reset()
    env.qpos[0, 3:7] = (0.7071, 0.7071, 0.0, 0.0)  # on its side: tilt (hips touch too)
    env.qpos[0, 2] = 0.12
    env.qpos[1, 2] = 0.06  # trunk on the ground, legs folded forward
    env.qpos[1, 7:] = np.tile([0.0, 1.57, -0.9], 4)
    outs = {o.slot: o for o in env.step(zeros(env)).outcomes}
    assert outs[0].ended_by == "tilt" and outs[0].leg_contact
    assert outs[1].ended_by == "trunk_contact"
    assert 2 not in outs


def test_an_episodes_total_return_is_the_reward_the_env_gave_not_the_unclipped_terms() -> None:
    # short episodes under random actions: the clip at 0 of only_positive_rewards bites
    env = make_env(4, seed=1, sim={"episode_length_s": 1.0})
    assign_all(env, ASCEND, level=3)
    env.reset()
    rng = np.random.default_rng(0)
    running, ended = np.zeros(4), []
    for _ in range(120):
        res = env.step(rng.normal(0.0, 1.0, (4, 12)).astype(np.float32))
        running += res.reward
        for o in res.outcomes:
            ended.append((o.total_return, running[o.slot], sum(o.returns.values())))
            running[o.slot] = 0.0
    assert len(ended) >= 4
    for total, given, _ in ended:
        assert total == pytest.approx(given, rel=1e-5, abs=1e-5)
    assert any(abs(total - terms) > 1e-3 for total, _, terms in ended)  # the clip bit


def test_velocity_tasks_turn_towards_their_heading_and_point_tasks_do_not_turn() -> None:
    """The yaw-rate command of a velocity task is the heading controller's at the robot's
    yaw, after a reset and after every step; a course's stays 0."""
    from sim.commands import heading_yaw_rate
    from sim.math_utils import quat_to_rot, yaw_of

    env = make_env(6, seed=3)
    env.assign(np.arange(6), np.array([FLAT, ASCEND, FLAT, GAP, FLAT, GAP]), np.zeros(6),
               np.full(6, TEACHER))  # fmt: skip
    env.reset()
    for _ in range(3):
        yaw = yaw_of(quat_to_rot(env.qpos[:, 3:7]))
        vel = np.array([True, True, True, False, True, False])
        want = heading_yaw_rate(env.heading[vel], yaw[vel], env.cfg.commands)
        np.testing.assert_allclose(env.commands[vel, 2], want, atol=1e-6)
        assert np.all(env.commands[~vel, 2] == 0.0)
        assert np.abs(env.commands[vel, 2]).max() > 0.0, "random headings ask for turns"
        env.step(zeros(env))


def test_the_first_failure_cause_that_holds_is_the_one_recorded() -> None:
    """``sim/terminations.py`` without MuJoCo: each cause alone, the order between them, a
    hip contact that ends an episode only where the config says so."""
    from sim.config import TerminationConfig
    from sim.terminations import END_CAUSES, NO_FAILURE, failure_causes

    t = TerminationConfig()
    n = 6
    blown = np.zeros(n, bool)
    force = np.zeros((n, 13))
    gravity = np.tile([0.0, 0.0, -1.0], (n, 1))
    z, floor = np.full(n, 0.3), np.zeros(n)
    blown[0] = True
    force[0, 0] = force[1, 0] = 2 * t.contact_force  # env 0: blown first, env 1: trunk
    force[2, 3] = 2 * t.contact_force  # a thigh
    gravity[3] = [1.0, 0.0, 0.0]  # on its side
    z[4] = -2 * t.fall_depth
    cause, legs = failure_causes(t, blown, force, gravity, z, floor)
    names = [END_CAUSES[c] for c in cause]
    leg = "leg_contact" if t.leg_contact_ends else "timeout"
    assert names == ["blow_up", "trunk_contact", leg, "tilt", "fall", "timeout"]
    assert legs.tolist() == [False, False, True, False, False, False]
    assert cause[5] == NO_FAILURE
    ends = t.model_copy(update={"leg_contact_ends": not t.leg_contact_ends})
    cause, _ = failure_causes(ends, blown, force, gravity, z, floor)
    assert END_CAUSES[cause[2]] == ("leg_contact" if ends.leg_contact_ends else "timeout")
