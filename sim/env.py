"""Batched Go1 environment: N robots in one MuJoCo model, stepped together.

Each env slot runs the assignment (task, level, group) it was given from outside; the env
never chooses assignments (the curriculum does). Robots collide with the terrain only, so
one ``mj_step`` advances N independent robots; NaN or runaway state in one robot ends that
env's episode as a failure and leaves the others untouched.

Step order: actions -> PD at every physics step (decimation) -> state -> rewards and
terminations -> episode outcomes -> reset of finished envs -> command resampling and the
velocity tasks' heading-following w_z -> observations.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np

from common.tasks import NUM_LEVELS, STUDENT, TERRAINS
from sim import domain_rand, go1
from sim import observations as obs_terms
from sim.actuator import DelayedPDActuator
from sim.commands import WaypointTracker, heading_yaw_rate, is_point_task, sample_commands
from sim.config import EnvConfig
from sim.depth_camera import DepthCamera
from sim.math_utils import quat_to_rot, to_body, yaw_of, yaw_quat
from sim.obs_spec import ACTION_CLIP, PROPRIO_DIM, RUNAWAY_SPEED
from sim.reward_terms import RewardState
from sim.rewards import RewardManager
from sim.terminations import END_CAUSES, NO_FAILURE, failure_causes
from sim.terrain_map import TerrainMap, build_terrain_map
from sim.terrains import TERRAIN_SPECS

_log = logging.getLogger(__name__)


def _mujoco_warning(message: str) -> None:
    """MuJoCo's warnings (e.g. an unstable robot) go to logging, not to a log file."""
    _log.warning("mujoco: %s", message.strip())


def _as_ints(name: str, a: np.ndarray | int) -> np.ndarray:
    """1-D int64 array of ``a``; raises ValueError if a value is not a whole number."""
    arr = np.atleast_1d(np.asarray(a))
    if arr.ndim != 1 or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name} must be a 1-D array of integers, got {arr!r}")
    if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
        raise ValueError(f"{name} must hold whole numbers, got {arr.tolist()}")
    return arr.astype(np.int64)


def _per_id(name: str, a: np.ndarray | int, n: int) -> np.ndarray:
    """``a`` as n integers (a single value is repeated); raises on a length mismatch."""
    arr = _as_ints(name, a)
    if arr.size == 1:
        return np.full(n, arr[0])
    if arr.size != n:
        raise ValueError(f"{name} has {arr.size} values for {n} env ids")
    return arr


@dataclass
class EpisodeOutcome:
    """What one finished episode of one env slot achieved."""

    slot: int
    task: int
    level: int
    group: int
    success: bool  # goal reached or more than half the tile traversed
    failure: bool  # travelled less than half the commanded distance (and not a success)
    terminated: bool  # ended by a failure condition (not by timeout)
    timed_out: bool
    blew_up: bool  # physics became non-finite or ran away
    ended_by: str  # END_CAUSES: what ended it
    leg_contact: bool  # a hip or thigh touched something above the termination force
    distance: float  # m, xy distance from the spawn point
    commanded_distance: float  # m, the commands' displacement over the whole episode length
    length: int  # policy steps
    total_return: float = 0.0  # summed reward the env gave (clipped as the learner saw it)
    returns: dict[str, float] = field(default_factory=dict)  # weighted return per reward
    # term, each unclipped (with ``only_positive_rewards`` they need not sum to the total)


def classify_episode(
    distance: np.ndarray,
    commanded_distance: np.ndarray,
    goal_reached: np.ndarray,
    blew_up: np.ndarray,
    tile_size: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's curriculum rule, per episode [K]: success if the goal was reached or more
    than half the tile traversed; failure if it travelled less than half the commanded
    distance (and is no success). A physics blow-up is always a failure. Distances in m."""
    success = (goal_reached | (distance > tile_size / 2)) & ~blew_up
    failure = (~success & (distance < 0.5 * commanded_distance)) | blew_up
    return success, failure


@dataclass
class StepResult:
    """One policy step. Finished envs are already reset: their ``obs`` row is the first of
    the new episode, and no terminal observation is kept; a learner bootstraps a timeout
    from the value it computed before the step (as rsl-rl does)."""

    obs: obs_terms.Observations  # post-reset for envs that finished
    reward: np.ndarray  # [N] float32, the env's task reward
    terminated: np.ndarray  # [N] bool, failure ends (no bootstrap)
    timed_out: np.ndarray  # [N] bool, time limit (bootstrap from the value)
    outcomes: list[EpisodeOutcome]
    reward_terms: dict[str, np.ndarray]  # weighted contribution per term [N]
    base_lin_vel: np.ndarray  # [N, 3] float32, body frame, m/s, at the step's end (pre-reset)
    base_ang_vel: np.ndarray  # [N, 3] float32, body frame, rad/s, likewise


class Go1VecEnv:
    """Steps ``num_envs`` Go1 robots with actions [N, 12] at the policy rate."""

    def __init__(
        self,
        cfg: EnvConfig,
        seed: int = 0,
        num_envs: int | None = None,
        terrain: TerrainMap | None = None,
    ) -> None:
        """``terrain``: the map to run on (default: the curriculum map of ``cfg.terrain``;
        ``build_course_map`` makes a long evaluation course)."""
        self.cfg = cfg
        self.num_envs = n = num_envs or cfg.num_envs
        self.rng = np.random.default_rng(seed)
        self.terrain = terrain or build_terrain_map(cfg.terrain, seed)
        xml = go1.scene_xml(
            self.terrain.geoms_xml,
            n,
            dt=cfg.sim.dt,
            iterations=cfg.sim.solver_iterations,
            ls_iterations=cfg.sim.solver_ls_iterations,
            extra_assets=self.terrain.assets_xml,
            robot=cfg.robot,
        )
        if mujoco.get_mju_user_warning() is None:
            mujoco.set_mju_user_warning(_mujoco_warning)
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
        self.data = mujoco.MjData(self.model)
        self._index_model()
        self.policy_dt = cfg.sim.policy_dt
        self.max_episode_steps = round(cfg.sim.episode_length_s / self.policy_dt)
        self._resample_steps = max(1, round(cfg.commands.resample_interval_s / self.policy_dt))
        self._push_steps = max(1, round(cfg.domain_rand.push_interval_s / self.policy_dt))
        self.default_pose = np.array(cfg.robot.default_pose, np.float32)

        max_latency = max(cfg.robot.latency_steps, cfg.domain_rand.latency_steps[1])
        self.actuator = DelayedPDActuator(n, go1.TORQUE_LIMIT, max_latency)
        self.rewards = RewardManager(cfg.rewards, self.policy_dt)
        self.camera = DepthCamera(cfg.observations.depth)
        self.waypoints = WaypointTracker(n, 8, cfg.commands.waypoint_radius)
        self.on_episode_end: Callable[[list[EpisodeOutcome]], None] | None = None
        self._floor_ref = self._fall_reference()
        o = cfg.observations
        self._noise = np.stack(
            [obs_terms.proprio_noise_scale(o.noise_teacher, o),
             obs_terms.proprio_noise_scale(o.noise_student, o)]
        )  # fmt: skip
        self._height_noise = np.array(
            [o.noise_teacher.heightmap * o.noise_teacher.enabled,
             o.noise_student.heightmap * o.noise_student.enabled], np.float32
        )  # fmt: skip
        self._depth_noise = o.noise_student  # only student envs see depth

        self.task = np.zeros(n, np.int64)
        self.level = np.zeros(n, np.int64)
        self.group = np.zeros(n, np.int8)
        self._next = np.zeros((3, n), np.int64)  # pending task, level, group per slot
        self._alloc_buffers()
        self.physics_blowups = 0  # count of episodes ended by non-finite / runaway physics

    # ------------------------------------------------------------------ setup
    def _index_model(self) -> None:
        m, n = self.model, self.num_envs

        def bid(name: str) -> int:
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

        root = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"r{i}_root") for i in range(n)]
        qadr = m.jnt_qposadr[root]
        vadr = m.jnt_dofadr[root]
        if not (np.all(np.diff(qadr) == go1.NQ) and np.all(np.diff(vadr) == go1.NV)):
            raise RuntimeError("robot state is not laid out contiguously in the model")
        self._q0, self._v0 = int(qadr[0]), int(vadr[0])

        def legs(part: str) -> np.ndarray:
            return np.array([[bid(f"r{i}_{leg}_{part}") for leg in go1.LEGS] for i in range(n)])

        self.trunk_ids = np.array([bid(f"r{i}_trunk") for i in range(n)])
        self.foot_ids = legs("foot")
        self.body_contact_ids = np.concatenate(
            [self.trunk_ids[:, None], legs("hip"), legs("thigh"), legs("calf")], axis=1
        )  # [N, 13]: trunk, hips, thighs, calves (see _terminations for which end an episode)
        robot_bodies = [np.arange(t, t + go1.NBODY) for t in self.trunk_ids]
        self.robot_geoms = [np.flatnonzero(np.isin(m.geom_bodyid, b)) for b in robot_bodies]
        self._base_mass = m.body_mass[self.trunk_ids].copy()
        self._base_ipos = m.body_ipos[self.trunk_ids].copy()
        self.robot_mass = np.full(n, go1.TOTAL_MASS, np.float32)

    def _fall_reference(self) -> np.ndarray:
        """Lowest walkable surface per (terrain, level) [9, 6], m (gap pits excluded)."""
        if self.terrain.fall_reference is not None:
            return self.terrain.fall_reference.astype(np.float32)
        ref = np.zeros((len(TERRAINS), NUM_LEVELS), np.float32)
        g, ts = self.terrain.grid, self.terrain.tile_size
        cells = round(ts / g.cell)
        for t in range(len(TERRAINS)):
            for lv in range(NUM_LEVELS):
                x0, y0 = self.terrain.tile_origin(t, lv)
                i, j = divmod(
                    int(g.index(np.array([x0 + g.cell / 2]), np.array([y0 + g.cell / 2]))[0]),
                    g.shape[1],
                )
                low = float(g.heights[i : i + cells, j : j + cells].min())
                ref[t, lv] = low + self.cfg.terrain.floor_depth if TERRAIN_SPECS[t].pits else low
        return ref

    def _alloc_buffers(self) -> None:
        n, H = self.num_envs, self.cfg.observations.history_length
        d = self.cfg.observations.depth
        z12 = lambda: np.zeros((n, 12), np.float32)  # noqa: E731
        self.actions, self.last_actions, self.last_last_actions = z12(), z12(), z12()
        self.torques, self.dof_acc, self._last_dof_vel = z12(), z12(), z12()
        self.commands = np.zeros((n, 3), np.float32)
        self.heading = np.zeros(n, np.float32)  # world heading the w_z command follows, rad
        self._held = np.zeros(n, bool)  # this episode runs under fixed commands
        self.fixed_commands: np.ndarray | None = None  # [N, 3]: evaluation, see fix_commands
        self.episode_step = np.zeros(n, np.int64)
        self.spawn_xy = np.zeros((n, 2), np.float32)
        self._spawn_z = np.zeros(n, np.float32)
        self.commanded_disp = np.zeros((n, 2), np.float32)  # world xy, m
        self.episode_returns = np.zeros((n, len(self.rewards.term_names)), np.float64)
        self.episode_reward = np.zeros(n, np.float64)
        self.foot_force = np.zeros((n, 4, 3), np.float32)
        self.body_force = np.zeros((n, 13), np.float32)
        self.history = np.zeros((n, H, PROPRIO_DIM), np.float32)
        self.depth = np.zeros((n, d.height, d.width), np.float32)
        self._blown = np.zeros(n, bool)
        self._end = np.zeros(n, bool)  # end_episodes: time out at the next step
        self._cause = np.full(n, NO_FAILURE, np.int8)  # index into END_CAUSES
        self._leg_contact = np.zeros(n, bool)  # a hip or thigh touched, this episode

    # ------------------------------------------------------------------ views
    @property
    def qpos(self) -> np.ndarray:
        """[N, 19] view: base pos (3), base quat (4), joint pos (12)."""
        return self.data.qpos[self._q0 : self._q0 + go1.NQ * self.num_envs].reshape(-1, go1.NQ)

    @property
    def qvel(self) -> np.ndarray:
        """[N, 18] view: base lin vel world (3), base ang vel body (3), joint vel (12)."""
        return self._dof_rows(self.data.qvel)

    def _dof_rows(self, arr: np.ndarray) -> np.ndarray:
        """[N, 18] view of a per-dof MjData array."""
        return arr[self._v0 : self._v0 + go1.NV * self.num_envs].reshape(-1, go1.NV)

    # ------------------------------------------------------------------ assignments
    def assign(
        self,
        ids: np.ndarray,
        task: np.ndarray,
        level: np.ndarray,
        group: np.ndarray,
    ) -> None:
        """Set what env slots ``ids`` run from their next reset on (an episode in progress
        keeps its assignment). ``task``, ``level``, ``group``: integers, one per id or one
        for all. Raises ValueError naming the problem; nothing changes then."""
        ids = _as_ints("ids", ids)
        task, level, group = (
            _per_id(name, a, ids.size)
            for name, a in (("task", task), ("level", level), ("group", group))
        )
        if ids.size and (ids.min() < 0 or ids.max() >= self.num_envs):
            raise ValueError(f"env ids must lie in 0..{self.num_envs - 1}, got {ids.tolist()}")
        bad_task = task[(task < 0) | (task >= len(TERRAINS))]
        if bad_task.size:
            raise ValueError(
                f"unknown task id(s) {bad_task.tolist()}; known 0..{len(TERRAINS) - 1}"
            )
        bad_level = level[(level < 0) | (level >= NUM_LEVELS)]
        if bad_level.size:
            raise ValueError(f"level(s) {bad_level.tolist()} outside 0..{NUM_LEVELS - 1}")
        bad_group = group[(group != 0) & (group != 1)]
        if bad_group.size:
            raise ValueError(f"group must be 0 (teacher) or 1 (student), got {bad_group.tolist()}")
        self._next[:, ids] = task, level, group

    def next_assignment(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copies of what each env runs from its next reset: (task, level, group), [N] each."""
        return self._next[0].copy(), self._next[1].copy(), self._next[2].copy()

    def fix_commands(self, commands: np.ndarray | None) -> None:
        """Evaluation: from each env's next reset on, hold commands [N, 3] (v_x m/s, v_y m/s,
        w_z rad/s) for the whole episode and spawn every robot facing along its course
        (+x, as point-tracking tasks do); None returns to sampled commands from each env's
        next reset on."""
        if commands is not None:
            commands = np.asarray(commands, np.float32)
            if commands.shape != (self.num_envs, 3) or not np.isfinite(commands).all():
                raise ValueError(
                    f"commands must be finite [{self.num_envs}, 3], got {commands.shape}"
                )
        self.fixed_commands = commands

    def end_episodes(self, ids: np.ndarray) -> None:
        """End the episodes of slots ``ids`` at the next step, as a time limit does (they
        restart under their pending assignment): e.g. an evaluation that has what it
        needs from them."""
        self._end[_as_ints("ids", ids)] = True

    # ------------------------------------------------------------------ reset
    def reset(self) -> obs_terms.Observations:
        """Reset every env slot to its assignment; returns the observations."""
        ids = np.arange(self.num_envs)
        self._reset_ids(ids)
        q = self.qpos
        yaw = yaw_of(quat_to_rot(q[:, 3:7]))
        self._follow_headings(yaw)
        return self._observe(ids, self._scan(q, yaw))

    def _reset_ids(self, ids: np.ndarray) -> None:
        if ids.size == 0:
            return
        k, rng, cfg = ids.size, self.rng, self.cfg
        self.task[ids], self.level[ids] = self._next[0, ids], self._next[1, ids]
        self.group[ids] = self._next[2, ids]
        spawn = self.terrain.spawns[self.task[ids], self.level[ids]]  # [k, 3]
        point = is_point_task(self.task[ids]) | (self.fixed_commands is not None)
        jitter = rng.uniform(-1, 1, (k, 2)) * np.where(point, 0.3, 0.5)[:, None]
        yaw = np.where(point, rng.uniform(-0.1, 0.1, k), rng.uniform(-np.pi, np.pi, k))
        q, v = self.qpos, self.qvel
        q[ids, 0:2] = spawn[:, :2] + jitter
        q[ids, 2] = spawn[:, 2] + cfg.robot.spawn_height
        q[ids, 3:7] = yaw_quat(yaw)
        q[ids, 7:] = self.default_pose
        v[ids] = 0.0
        self._dof_rows(self.data.qacc_warmstart)[ids] = 0.0  # NaN must not survive a reset
        self._dof_rows(self.data.qacc)[ids] = 0.0
        self.spawn_xy[ids] = q[ids, 0:2]
        self._spawn_z[ids] = spawn[:, 2]
        self._randomize(ids)
        self.actuator.reset(ids, np.broadcast_to(self.default_pose, (k, 12)))
        # the course's waypoints on the robot's own line along +x: the tiles do not vary
        # along y, and a robot spawned off the centreline then tracks them walking straight
        courses = []
        for i, t, lv in zip(ids, self.task[ids], self.level[ids], strict=True):
            wp = self.terrain.waypoints(t, lv)
            wp[:, 1] = self.spawn_xy[i, 1]
            courses.append(wp)
        self.waypoints.reset(ids, courses)
        self._held[ids] = self.fixed_commands is not None
        if self.fixed_commands is None:
            cmd, heading = sample_commands(self.task[ids], cfg.commands, rng)
            self.commands[ids], self.heading[ids] = cmd, heading
        else:
            self.commands[ids] = self.fixed_commands[ids]
        for buf in (self.actions, self.last_actions, self.last_last_actions, self.torques,
                    self.dof_acc, self._last_dof_vel, self.body_force):  # fmt: skip
            buf[ids] = 0.0
        self.foot_force[ids] = 0.0
        self.episode_step[ids] = 0
        self.commanded_disp[ids] = 0.0
        self.episode_returns[ids] = 0.0
        self.episode_reward[ids] = 0.0
        self._blown[ids] = False
        self._end[ids] = False
        self._leg_contact[ids] = False
        self.history[ids] = 0.0

    def _randomize(self, ids: np.ndarray) -> None:
        """Per-env physical parameters: nominal, or drawn when domain randomisation is on
        (``sim/domain_rand.py``)."""
        p = domain_rand.draw(self.cfg.domain_rand, self.cfg.robot, self.rng, ids.size)
        m = self.model
        if p.friction is not None:
            for i, f in zip(ids.tolist(), p.friction, strict=True):
                m.geom_friction[self.robot_geoms[i], 0] = f
            m.body_mass[self.trunk_ids[ids]] = self._base_mass[ids] + p.added_mass
            self.robot_mass[ids] = go1.TOTAL_MASS + p.added_mass
            m.body_ipos[self.trunk_ids[ids]] = self._base_ipos[ids] + p.com_offset
        self.actuator.kp[ids] = p.kp
        self.actuator.kd[ids] = p.kd
        self.actuator.strength[ids] = p.strength
        self.actuator.latency[ids] = p.latency

    # ------------------------------------------------------------------ step
    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every env by one policy step with actions [N, 12] (offsets / action_scale)."""
        actions = self._check_actions(actions)
        cfg = self.cfg
        self.last_last_actions[:] = self.last_actions
        self.last_actions[:] = self.actions
        self.actions[:] = np.clip(actions, -ACTION_CLIP, ACTION_CLIP)
        self.actuator.set_target(self.default_pose + self.actions * cfg.robot.action_scale)
        self._simulate()

        q, v = self.qpos, self.qvel
        rot = quat_to_rot(q[:, 3:7])
        gravity = -rot[:, 2, :].astype(np.float32)
        lin_vel = to_body(rot, v[:, 0:3]).astype(np.float32)
        ang_vel = v[:, 3:6].astype(np.float32)
        dof_vel = v[:, 6:].astype(np.float32)
        self.dof_acc[:] = (dof_vel - self._last_dof_vel) / self.policy_dt
        self._last_dof_vel[:] = dof_vel
        self._read_contacts()
        yaw = yaw_of(rot)
        terrain_h = self._scan(q, yaw)  # [N, 187] terrain heights under the scan points
        base_height = self.base_height()
        self.waypoints.update(q[:, 0:2])

        terminated = self._terminations(q, gravity)
        self.episode_step += 1
        timed_out = ((self.episode_step >= self.max_episode_steps) | self._end) & ~terminated
        self._end[:] = False
        state = RewardState(
            commands=self.commands, lin_vel=lin_vel, ang_vel=ang_vel,
            lin_vel_world=v[:, 0:3].astype(np.float32), base_pos=q[:, 0:3].astype(np.float32),
            waypoint=self.waypoints.target(), projected_gravity=gravity,
            dof_pos=q[:, 7:].astype(np.float32), dof_vel=dof_vel, dof_acc=self.dof_acc,
            torques=self.torques, actions=self.actions, last_actions=self.last_actions,
            last_last_actions=self.last_last_actions, episode_step=self.episode_step - 1,
            base_height=base_height.astype(np.float32), body_contact_force=self.body_force,
            foot_force=self.foot_force, terminated=terminated, default_pose=self.default_pose,
            joint_lower=go1.JOINT_LOWER, joint_upper=go1.JOINT_UPPER, hip_ids=go1.HIP_JOINT_IDS,
        )  # fmt: skip
        reward, terms = self.rewards.compute(state, self.task)
        reward = np.where(self._blown, 0.0, reward).astype(np.float32)
        self.episode_reward += reward
        for j, name in enumerate(self.rewards.term_names):
            self.episode_returns[:, j] += terms[name]
        # what the commands asked for: the commanded body velocity turned by the actual heading
        c, si = np.cos(yaw), np.sin(yaw)
        vx, vy = self.commands[:, 0], self.commands[:, 1]
        self.commanded_disp[:, 0] += (c * vx - si * vy) * self.policy_dt
        self.commanded_disp[:, 1] += (si * vx + c * vy) * self.policy_dt

        done = np.flatnonzero(terminated | timed_out)
        outcomes = self._outcomes(done, terminated, timed_out)
        if outcomes and self.on_episode_end is not None:
            self.on_episode_end(outcomes)
        self._reset_ids(done)
        self._resample_commands()
        if cfg.domain_rand.enabled:
            self._push()
        if done.size:  # reset robots moved: scan again where they are now
            yaw[done] = yaw_of(quat_to_rot(q[done, 3:7]))
            terrain_h[done] = self._scan(q[done], yaw[done])
        self._follow_headings(yaw)
        obs = self._observe(done, terrain_h)
        return StepResult(obs, reward, terminated, timed_out, outcomes, terms, lin_vel, ang_vel)

    def base_height(self) -> np.ndarray:
        """Height of each base above the ground under its robot [N] (m): the base's z
        minus the mean terrain height under the four feet (from the last physics step),
        so that a gap's floor or the ground beyond a riser ahead does not count."""
        feet = self.data.xpos[self.foot_ids]  # [N, 4, 3] world
        ground = self.terrain.grid.sample(feet[..., 0], feet[..., 1])
        return (self.qpos[:, 2] - ground.mean(1)).astype(np.float32)

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != (self.num_envs, 12):
            raise ValueError(f"actions must have shape ({self.num_envs}, 12), got {a.shape}")
        bad = ~np.isfinite(a).all(1)
        if bad.any():
            raise ValueError(
                f"actions contain NaN or inf for env(s) {np.flatnonzero(bad).tolist()}"
            )
        return a

    def _simulate(self) -> None:
        m, d = self.model, self.data
        q, v = self.qpos, self.qvel
        ctrl = d.ctrl.reshape(self.num_envs, 12)
        for _ in range(self.cfg.sim.decimation):
            self.torques[:] = self.actuator.torques(q[:, 7:], v[:, 6:])
            self.torques[self._blown] = 0.0  # a NaN control would disable every motor
            ctrl[:] = self.torques
            mujoco.mj_step(m, d)
            if not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()):
                self._park(~(np.isfinite(q).all(1) & np.isfinite(v).all(1)))
        runaway = np.abs(v).max(1) > RUNAWAY_SPEED
        if runaway.any():
            self._park(runaway)
        mujoco.mj_rnePostConstraint(m, d)  # fills cfrc_ext (contact wrenches per body)

    def _park(self, mask: np.ndarray) -> None:
        """Mark robots whose physics blew up and hold them, at rest, 1 m above their spawn
        point until the end of the step resets them; their neighbours are untouched."""
        self._blown |= mask
        q, v = self.qpos, self.qvel
        q[mask, 0:2] = self.spawn_xy[mask]
        q[mask, 2] = self._spawn_z[mask] + 1.0
        q[mask, 3:7] = (1.0, 0.0, 0.0, 0.0)
        q[mask, 7:] = self.default_pose
        v[mask] = 0.0
        self._dof_rows(self.data.qacc_warmstart)[mask] = 0.0

    def _read_contacts(self) -> None:
        f = self.data.cfrc_ext
        self.foot_force[:] = f[self.foot_ids, 3:6]
        self.body_force[:] = np.linalg.norm(f[self.body_contact_ids, 3:6], axis=2)
        bad = ~np.isfinite(self.foot_force).all((1, 2)) | ~np.isfinite(self.body_force).all(1)
        bad |= self._blown
        self.foot_force[bad], self.body_force[bad] = 0.0, 0.0

    def _terminations(self, q: np.ndarray, gravity: np.ndarray) -> np.ndarray:
        """Failure ends [N] bool (``sim/terminations.py``); records each env's cause and
        whether a hip or thigh touched."""
        floor = self._floor_ref[self.task, self.level]
        cause, legs = failure_causes(
            self.cfg.termination, self._blown, self.body_force, gravity, q[:, 2], floor
        )
        self._leg_contact |= legs
        self._cause[:] = cause
        return self._cause < NO_FAILURE

    def _outcomes(
        self, done: np.ndarray, terminated: np.ndarray, timed_out: np.ndarray
    ) -> list[EpisodeOutcome]:
        if done.size == 0:
            return []
        q = self.qpos
        dist = np.linalg.norm(q[done, 0:2] - self.spawn_xy[done], axis=1)
        dist = np.where(self._blown[done], 0.0, dist)
        # the whole episode's commanded distance: what the commands asked for so far, and
        # for the steps an early end cut off, the last command's speed (legged_gym's
        # |c| * T_max); a robot that falls early has not covered half of it
        left_s = np.maximum(self.max_episode_steps - self.episode_step[done], 0) * self.policy_dt
        commanded = np.linalg.norm(self.commanded_disp[done], axis=1) + left_s * np.linalg.norm(
            self.commands[done, :2], axis=1
        )
        goal = self.waypoints.goal_reached[done] & is_point_task(self.task[done])
        success, failure = classify_episode(
            dist, commanded, goal, self._blown[done], self.terrain.tile_size
        )
        self.physics_blowups += int(self._blown[done].sum())
        names = self.rewards.term_names
        out = []
        for j, i in enumerate(done.tolist()):
            out.append(EpisodeOutcome(
                slot=i, task=int(self.task[i]), level=int(self.level[i]), group=int(self.group[i]),
                success=bool(success[j]), failure=bool(failure[j]),
                terminated=bool(terminated[i]), timed_out=bool(timed_out[i]),
                blew_up=bool(self._blown[i]), ended_by=END_CAUSES[self._cause[i]],
                leg_contact=bool(self._leg_contact[i]), distance=float(dist[j]),
                commanded_distance=float(commanded[j]),
                length=int(self.episode_step[i]), total_return=float(self.episode_reward[i]),
                returns={name: float(self.episode_returns[i, k]) for k, name in enumerate(names)},
            ))  # fmt: skip
        return out

    def _resample_commands(self) -> None:
        due = np.flatnonzero(
            (self.episode_step % self._resample_steps == 0) & (self.episode_step > 0) & ~self._held
        )
        if due.size:
            self.commands[due], self.heading[due] = sample_commands(
                self.task[due], self.cfg.commands, self.rng
            )

    def _follow_headings(self, yaw: np.ndarray) -> None:
        """Velocity tasks' yaw-rate commands from their heading error at yaw [N] (rad), for
        the coming step; episodes under fixed (evaluation) commands and point-tracking tasks
        keep theirs."""
        vel = ~is_point_task(self.task) & ~self._held
        self.commands[vel, 2] = heading_yaw_rate(self.heading[vel], yaw[vel], self.cfg.commands)

    def _push(self) -> None:
        due = np.flatnonzero((self.episode_step % self._push_steps == 0) & (self.episode_step > 0))
        if due.size:
            pv = self.cfg.domain_rand.push_velocity
            self.qvel[due, 0:2] += self.rng.uniform(-pv, pv, (due.size, 2))

    # ------------------------------------------------------------------ observations
    def _scan(self, q: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Terrain heights [K, 187] (m) under the heightmap points of robots with state q."""
        sx, sy = obs_terms.scan_points_world(q[:, 0:3].astype(np.float32), yaw.astype(np.float32))
        return self.terrain.grid.sample(sx, sy)

    def _observe(self, reset_ids: np.ndarray, terrain_h: np.ndarray) -> obs_terms.Observations:
        """Observations of every env; ``terrain_h`` [N, 187] are the current scan heights."""
        o = self.cfg.observations
        q, v = self.qpos, self.qvel
        rot = quat_to_rot(q[:, 3:7])
        gravity = -rot[:, 2, :]
        p = obs_terms.proprio(
            self.commands, v[:, 3:6], gravity, q[:, 7:] - self.default_pose, v[:, 6:],
            self.actions, o,
        )  # fmt: skip
        grp = self.group.astype(np.int64)
        if self._noise.any():
            p += self.rng.uniform(-1, 1, p.shape).astype(np.float32) * self._noise[grp]
        self.history[:, :-1] = self.history[:, 1:]
        self.history[:, -1] = p
        if reset_ids.size:
            self.history[reset_ids] = p[reset_ids, None, :]
        hm = obs_terms.heightmap(q[:, 2], terrain_h, o)
        if self._height_noise.any():
            hm += (self.rng.uniform(-1, 1, hm.shape) * self._height_noise[grp][:, None]
                   * o.heightmap_scale).astype(np.float32)  # fmt: skip
        self._update_depth(q, rot, reset_ids)
        lin_vel = to_body(rot, v[:, 0:3])
        e = obs_terms.privileged(
            lin_vel, self.foot_force, self.torques, self.dof_acc, self.robot_mass,
            self.actuator.kp, self.actuator.kd,
        )  # fmt: skip
        return obs_terms.Observations(
            proprio=p, proprio_history=self.history.copy(), depth=self.depth.copy(),
            heightmap=hm, task_id=self.task.copy(), privileged=e, group=self.group.copy(),
        )  # fmt: skip

    def _update_depth(self, q: np.ndarray, rot: np.ndarray, reset_ids: np.ndarray) -> None:
        interval = self.cfg.observations.depth.update_interval
        due = (self.group == STUDENT) & (self.episode_step % interval == 0)
        due[reset_ids] = self.group[reset_ids] == STUDENT
        ids = np.flatnonzero(due)
        self.depth[reset_ids] = 0.0
        if ids.size == 0:
            return
        origin, crot = self.camera.pose(q[ids, 0:3], rot[ids])
        depth = self.camera.render(self.terrain.grid, origin, crot)
        if self._depth_noise.enabled:
            depth = self.camera.add_noise(depth, self._depth_noise, self.rng)
        self.depth[ids] = self.camera.normalize(depth)
