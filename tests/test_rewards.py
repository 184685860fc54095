"""Reward terms and the per-task reward manager."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.tasks import TERRAINS, TRAIN_TASKS
from sim import reward_terms as rw
from sim import rewards
from sim.config import RewardConfig
from sim.reward_terms import REWARD_TERMS, RewardState, RewardTerm
from sim.rewards import RewardManager

CFG = RewardConfig()
DT = 0.02
T = {name: i for i, name in enumerate(TERRAINS)}

# The paper's table, typed from its LaTeX source, columns
# Flat, Ascend, Descend, Cross Gap, Climb Up, Climb Down.
NA = None
PAPER_TABLE = {
    "lin_vel_xy": (2.0, 1.5, 1.5, NA, NA, NA),
    "ang_vel_z": (1.0, 0.75, 0.75, NA, NA, NA),
    "waypoint": (NA, NA, NA, 1.0, 1.0, 1.0),
    "lin_vel_z": (-1.5, -0.25, -1.5, -1.0, -0.25, -1.5),
    "ang_vel_xy": (-0.05,) * 6,
    "joint_limits": (-2.0,) * 6,
    "joint_acc": (-2.5e-7,) * 6,
    "torques": (-1.0e-4,) * 6,
    "power": (-2e-5,) * 6,
    "action_rate": (-0.01,) * 6,
    "action_smoothness": (-0.01,) * 6,
    "collision": (-0.5, -1.0, -1.0, -1.0, -1.0, -1.0),
    "hip_pos": (-0.05,) * 6,
    "feet_stumble": (-0.05, -0.2, -0.1, -0.05, -0.2, -0.1),
    "orientation": (-1.0, NA, NA, NA, NA, NA),
    "base_height": (-10.0,) * 6,
    "termination": (-5.0, -5.0, -5.0, -20.0, -20.0, -20.0),
}
PAPER_COLUMNS = ("flat", "ascend", "descend", "gap", "climb_up", "climb_down")


def call(name: str, s: RewardState) -> np.ndarray:
    """The term ``name`` at its registry parameters."""
    term = REWARD_TERMS[name]
    return term.func(s, **term.params)


def make_state(n: int = 1, **over: object) -> RewardState:
    """A neutral state: standing upright at the target height, everything else zero."""
    z3 = np.zeros((n, 3), np.float32)
    z12 = np.zeros((n, 12), np.float32)
    s = RewardState(
        commands=z3.copy(),
        lin_vel=z3.copy(),
        ang_vel=z3.copy(),
        lin_vel_world=z3.copy(),
        base_pos=z3.copy(),
        waypoint=np.tile(np.float32([5.0, 0.0, 0.0]), (n, 1)),
        projected_gravity=np.tile(np.float32([0.0, 0.0, -1.0]), (n, 1)),
        dof_pos=z12.copy(),
        dof_vel=z12.copy(),
        dof_acc=z12.copy(),
        torques=z12.copy(),
        actions=z12.copy(),
        last_actions=z12.copy(),
        last_last_actions=z12.copy(),
        episode_step=np.full(n, 10, np.int64),
        base_height=np.full(n, REWARD_TERMS["base_height"].params["target"], np.float32),
        body_contact_force=np.zeros((n, 9), np.float32),
        foot_force=np.zeros((n, 4, 3), np.float32),
        terminated=np.zeros(n, bool),
        default_pose=np.zeros(12, np.float32),
        joint_lower=np.full(12, -1.0, np.float32),
        joint_upper=np.full(12, 1.0, np.float32),
        hip_ids=np.array([0, 3, 6, 9]),
    )
    for k, v in over.items():
        setattr(s, k, np.asarray(v, dtype=getattr(s, k).dtype))
    return s


# --- weight table ---------------------------------------------------------------------------


def test_the_papers_tasks_come_first_in_its_columns_order() -> None:
    assert TRAIN_TASKS[: len(PAPER_COLUMNS)] == PAPER_COLUMNS


def test_weight_table_matches_paper() -> None:
    assert list(REWARD_TERMS)[: len(PAPER_TABLE)] == list(PAPER_TABLE)  # its rows, in order
    for name, row in PAPER_TABLE.items():
        got = REWARD_TERMS[name].per_task()
        assert list(got) == list(TRAIN_TASKS), name
        for task, want in zip(PAPER_COLUMNS, row, strict=True):  # the paper's tasks
            have = got[task]
            if want is None:
                assert have is None, (name, task)
            else:
                assert have == pytest.approx(want), (name, task)
    assert {n: t.weights for n, t in CFG.terms.items()} == {
        n: t.per_task() for n, t in REWARD_TERMS.items()
    }
    assert {n: t.params for n, t in CFG.terms.items()} == {
        n: dict(t.params) for n, t in REWARD_TERMS.items()
    }


def test_registry_names_and_order() -> None:
    for name, term in REWARD_TERMS.items():
        assert term.func is getattr(rw, name)


def test_every_term_shape_and_dtype() -> None:
    s = make_state(5)
    for name in REWARD_TERMS:
        out = call(name, s)
        assert out.shape == (5,), name
        assert out.dtype == np.float32, name


# --- terms ----------------------------------------------------------------------------------


def test_lin_vel_xy() -> None:
    s = make_state(2, commands=[[1.0, 0.5, 0.0]] * 2, lin_vel=[[1.0, 0.5, 0.3], [0.5, 0.5, 0.0]])
    out = call("lin_vel_xy", s)
    assert out[0] == pytest.approx(1.0)
    assert out[1] == pytest.approx(math.exp(-0.25 / 0.25))


def test_ang_vel_z() -> None:
    s = make_state(2, commands=[[0.0, 0.0, 0.8]] * 2, ang_vel=[[0.3, 0.2, 0.8], [0.0, 0.0, 0.2]])
    out = call("ang_vel_z", s)
    assert out[0] == pytest.approx(1.0)
    assert out[1] == pytest.approx(math.exp(-(0.6**2) / 0.25), rel=1e-5)


def test_waypoint() -> None:
    s = make_state(
        4,
        commands=[[0.8, 0, 0]] * 4,
        base_pos=[[1.0, 1.0, 0.3]] * 4,
        waypoint=[[4.0, 5.0, 0.0]] * 4,  # direction (0.6, 0.8)
        lin_vel_world=[
            [0.48, 0.64, 0.0],  # straight at it at c_x
            [0.96, 1.28, 0.0],  # faster than c_x: capped at 1
            [-0.48, -0.64, 0.0],  # straight away at c_x
            [0.8, -0.6, 0.0],  # perpendicular
        ],
    )
    out = call("waypoint", s)
    assert out[0] == pytest.approx(1.0, abs=1e-4)
    assert out[1] == pytest.approx(1.0, abs=1e-4)
    assert out[2] == pytest.approx(-1.0, abs=1e-4)
    assert out[2] < 0
    assert out[3] == pytest.approx(0.0, abs=1e-5)


def test_lin_vel_z_and_ang_vel_xy() -> None:
    s = make_state(1, lin_vel=[[1.0, 2.0, 0.5]], ang_vel=[[0.3, -0.4, 2.0]])
    assert call("lin_vel_z", s)[0] == pytest.approx(0.25)
    assert call("ang_vel_xy", s)[0] == pytest.approx(0.25)


def test_joint_limits_soft_violation() -> None:
    lower = np.full(12, -1.0, np.float32)
    upper = np.full(12, 1.0, np.float32)
    lower[1], upper[1] = 0.0, 2.0  # middle 1.0, soft range [0.1, 1.9]
    q = np.zeros((1, 12), np.float32)
    q[0, 0] = 0.95  # soft upper 0.9 -> 0.05
    q[0, 1] = 0.0  # soft lower 0.1 -> 0.1
    q[0, 2] = -0.85  # inside the soft range -> 0
    s = make_state(1, dof_pos=q, joint_lower=lower, joint_upper=upper)
    assert call("joint_limits", s)[0] == pytest.approx(0.15, abs=1e-6)
    inside = make_state(1, dof_pos=np.full((1, 12), 0.89))
    assert call("joint_limits", inside)[0] == 0.0


def test_joint_acc_torques_power() -> None:
    acc = np.zeros((1, 12), np.float32)
    acc[0, :2] = [100.0, -200.0]
    tau = np.zeros((1, 12), np.float32)
    tau[0, :3] = [3.0, -4.0, 1.0]
    vel = np.zeros((1, 12), np.float32)
    vel[0, :3] = [2.0, 1.0, -5.0]
    s = make_state(1, dof_acc=acc, torques=tau, dof_vel=vel)
    assert call("joint_acc", s)[0] == pytest.approx(50000.0)
    assert call("torques", s)[0] == pytest.approx(26.0)
    assert call("power", s)[0] == pytest.approx(6.0 + 4.0 + 5.0)


def test_action_rate_and_smoothness_masked_after_reset() -> None:
    a = np.full((3, 12), 1.0, np.float32)
    a1 = np.full((3, 12), 0.5, np.float32)
    a2 = np.full((3, 12), 0.5, np.float32)
    s = make_state(3, actions=a, last_actions=a1, last_last_actions=a2, episode_step=[0, 1, 2])
    rate = call("action_rate", s)
    smooth = call("action_smoothness", s)
    np.testing.assert_allclose(rate, [0.0, 12 * 0.25, 12 * 0.25])
    # a - 2 a1 + a2 = 0.5 per joint
    np.testing.assert_allclose(smooth, [0.0, 0.0, 12 * 0.25])


def test_collision_counts_above_threshold_only() -> None:
    f = np.zeros((2, 9), np.float32)
    f[0] = [0.0, 0.05, 0.1, 0.11, 5.0, 0.0, 0.0, 30.0, 0.0]  # 0.1 is not above 0.1
    f[1] = 1.0
    s = make_state(2, body_contact_force=f)
    np.testing.assert_allclose(call("collision", s), [3.0, 9.0])


def test_hip_pos() -> None:
    default = np.linspace(-0.5, 0.5, 12).astype(np.float32)
    q = np.tile(default, (1, 1))
    q[0, 0] += 0.1
    q[0, 9] -= 0.2
    q[0, 1] += 1.0  # thigh: ignored
    s = make_state(1, dof_pos=q, default_pose=default)
    assert call("hip_pos", s)[0] == pytest.approx(0.05, abs=1e-6)


def test_feet_stumble() -> None:
    f = np.zeros((1, 4, 3), np.float32)
    f[0, 0] = [30.0, 0.0, 5.0]  # horizontal into a face: 30 > 20
    f[0, 1] = [0.0, 10.0, 0.0]  # purely horizontal
    f[0, 2] = [3.0, 4.0, 20.0]  # normal stance: 5 < 80
    f[0, 3] = [0.0, 0.0, 0.0]  # in the air
    s = make_state(1, foot_force=f)
    assert call("feet_stumble", s)[0] == 2.0


def test_orientation_base_height_termination() -> None:
    g = np.array([[0.0, 0.0, -1.0], [0.6, 0.0, -0.8]], np.float32)
    s = make_state(2, projected_gravity=g, base_height=[0.30, 0.20], terminated=[False, True])
    np.testing.assert_allclose(call("orientation", s), [0.0, 0.36], atol=1e-6)
    np.testing.assert_allclose(call("base_height", s), [0.0, 0.01], atol=1e-6)
    np.testing.assert_array_equal(call("termination", s), [0.0, 1.0])


# --- manager --------------------------------------------------------------------------------


def _col(mgr: RewardManager, name: str) -> np.ndarray:
    return mgr.weights[:, mgr.term_names.index(name)]


def test_manager_weight_matrix() -> None:
    mgr = RewardManager(CFG, DT)
    assert mgr.term_names == tuple(PAPER_TABLE)  # every term is used by some task
    assert mgr.weights.shape == (len(TRAIN_TASKS), len(PAPER_TABLE))
    paper = [TRAIN_TASKS.index(t) for t in PAPER_COLUMNS]  # the paper's tasks' rows
    for j, name in enumerate(mgr.term_names):
        want = [0.0 if w is None else w * DT for w in PAPER_TABLE[name]]
        np.testing.assert_allclose(mgr.weights[paper, j], want, rtol=1e-6)
    w = mgr.weights
    w[:] = 0.0  # a copy
    assert np.any(mgr.weights != 0)


def test_scale_by_dt_off() -> None:
    mgr = RewardManager(RewardConfig(scale_by_dt=False), DT)
    paper = [TRAIN_TASKS.index(t) for t in PAPER_COLUMNS]
    np.testing.assert_allclose(_col(mgr, "termination")[paper], PAPER_TABLE["termination"])
    scaled = RewardManager(CFG, DT)
    np.testing.assert_allclose(scaled.weights, mgr.weights * DT, rtol=1e-6)


def test_per_task_weighting() -> None:
    mgr = RewardManager(CFG, DT)
    ids = np.array([T["flat"], T["ascend"], T["gap"]])
    s = make_state(
        3,
        commands=[[0.5, 0.0, 0.0]] * 3,
        lin_vel_world=[[0.5, 0.0, 0.0]] * 3,
        lin_vel=[[0.5, 0.0, 0.0]] * 3,
        projected_gravity=[[0.6, 0.0, -0.8]] * 3,
    )
    _, parts = mgr.compute(s, ids)
    # gap: waypoint, no velocity tracking; flat/ascend: the reverse
    assert parts["waypoint"][2] == pytest.approx(1.0 * DT, rel=1e-3)
    assert parts["lin_vel_xy"][2] == 0.0
    assert parts["ang_vel_z"][2] == 0.0
    assert parts["lin_vel_xy"][0] == pytest.approx(2.0 * DT)
    assert parts["lin_vel_xy"][1] == pytest.approx(1.5 * DT)
    assert parts["waypoint"][0] == 0.0
    # orientation only on flat
    assert parts["orientation"][0] == pytest.approx(-1.0 * DT * 0.36)
    assert parts["orientation"][1] == 0.0
    assert parts["orientation"][2] == 0.0


def test_termination_weight_per_task() -> None:
    mgr = RewardManager(RewardConfig(scale_by_dt=False), DT)
    s = make_state(2, terminated=[True, True])
    _, parts = mgr.compute(s, np.array([T["descend"], T["climb_down"]]))
    np.testing.assert_allclose(parts["termination"], [-5.0, -20.0])


def test_shared_reward_uses_flat_column() -> None:
    mgr = RewardManager(RewardConfig(shared_reward=True), DT)
    w = mgr.weights
    for row in w:
        np.testing.assert_array_equal(row, w[0])
    assert "waypoint" not in mgr.term_names  # zero for every task under the Flat column
    s = make_state(2, projected_gravity=[[0.6, 0.0, -0.8]] * 2)
    _, parts = mgr.compute(s, np.array([T["flat"], T["gap"]]))
    assert parts["orientation"][1] == parts["orientation"][0] != 0.0


def test_contributions_sum_to_total() -> None:
    rng = np.random.default_rng(0)
    n = 64
    s = make_state(n)
    for f in (
        "commands",
        "lin_vel",
        "ang_vel",
        "lin_vel_world",
        "base_pos",
        "waypoint",
        "projected_gravity",
        "dof_pos",
        "dof_vel",
        "torques",
        "actions",
        "last_actions",
        "last_last_actions",
        "base_height",
        "body_contact_force",
        "foot_force",
    ):
        shape = getattr(s, f).shape
        setattr(s, f, rng.normal(size=shape).astype(np.float32))
    s.dof_acc = rng.normal(scale=100.0, size=(n, 12)).astype(np.float32)
    s.episode_step = rng.integers(0, 5, n)
    s.terminated = rng.random(n) < 0.2
    ids = rng.integers(0, len(TERRAINS), n)
    mgr = RewardManager(RewardConfig(only_positive_rewards=False), DT)
    total, parts = mgr.compute(s, ids)
    assert total.shape == (n,) and total.dtype == np.float32
    assert set(parts) == set(mgr.term_names)
    np.testing.assert_allclose(sum(parts.values()), total, rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(total))
    # clipped: the sum without termination floored at 0, then the termination penalty
    clipped, clipped_parts = RewardManager(CFG, DT).compute(s, ids)
    for name in parts:
        np.testing.assert_array_equal(clipped_parts[name], parts[name])
    living = total - parts["termination"]
    want = np.maximum(living, 0.0) + parts["termination"]
    np.testing.assert_allclose(clipped, want, rtol=1e-5, atol=1e-6)
    assert (living < 0).any() and (parts["termination"] < 0).any()  # both cases exercised


def test_only_positive_rewards_makes_ending_dearer_than_living() -> None:
    """On a hard tile where every step's sum is negative, an early termination beats
    living to the timeout without the clip, and never with it."""
    s = make_state(1, projected_gravity=[[0.0, 0.0, -1.0]], base_height=[0.15])
    s.commands[:] = [1.0, 0.0, 0.0]  # waypoint straight ahead, robot standing still
    ended = make_state(1, projected_gravity=[[0.0, 0.0, -1.0]], base_height=[0.15],
                       terminated=[True])  # fmt: skip
    ended.commands[:] = s.commands
    ids = np.array([T["climb_up"]])
    steps = 1000  # 20 s at 50 Hz
    for clip, ending_pays in ((False, True), (True, False)):
        mgr = RewardManager(RewardConfig(only_positive_rewards=clip), DT)
        living = float(mgr.compute(s, ids)[0][0]) * steps
        ending = float(mgr.compute(ended, ids)[0][0])
        assert (ending > living) is ending_pays, (clip, ending, living)


def test_eval_terrains_use_flat_weights() -> None:
    mgr = RewardManager(CFG, DT)
    n = len(TERRAINS)
    s = make_state(n, projected_gravity=[[0.6, 0.0, -0.8]] * n, terminated=[True] * n)
    total, parts = mgr.compute(s, np.arange(n))
    for tid in range(len(TRAIN_TASKS), n):
        assert total[tid] == pytest.approx(total[T["flat"]])
        for name in mgr.term_names:
            assert parts[name][tid] == parts[name][T["flat"]], (TERRAINS[tid], name)


@pytest.mark.parametrize("bad", [[-1], [len(TERRAINS)], [0, 99]])
def test_bad_task_ids_raise(bad: list[int]) -> None:
    mgr = RewardManager(CFG, DT)
    s = make_state(len(bad))
    with pytest.raises(ValueError, match="task ids"):
        mgr.compute(s, np.array(bad))


def test_non_integer_task_ids_raise() -> None:
    mgr = RewardManager(CFG, DT)
    with pytest.raises(ValueError, match="integer"):
        mgr.compute(make_state(1), np.array([0.0]))


def test_all_zero_terms_skipped(monkeypatch: pytest.MonkeyPatch) -> None:
    terms = dict(CFG.terms)
    terms["joint_acc"] = terms["joint_acc"].model_copy(
        update={"weights": dict.fromkeys(TRAIN_TASKS, 0.0)}
    )
    terms["power"] = terms["power"].model_copy(update={"weights": dict.fromkeys(TRAIN_TASKS)})
    del terms["hip_pos"]

    def boom(s: RewardState) -> np.ndarray:
        raise AssertionError("skipped term was computed")

    registry = dict(REWARD_TERMS)
    for name in ("joint_acc", "power", "hip_pos"):
        registry[name] = RewardTerm(boom, REWARD_TERMS[name].weight, REWARD_TERMS[name].tasks)
    monkeypatch.setattr(rewards, "REWARD_TERMS", registry)
    mgr = RewardManager(RewardConfig(terms=terms), DT)
    assert not {"joint_acc", "power", "hip_pos"} & set(mgr.term_names)
    _, parts = mgr.compute(make_state(3), np.array([0, 1, 2]))
    assert "power" not in parts


def test_tracking_fraction_reads_the_velocity_term_or_the_waypoint_term_by_task() -> None:
    mgr = RewardManager(CFG, DT)
    flat, gap = TRAIN_TASKS.index("flat"), TRAIN_TASKS.index("gap")
    w_vel = REWARD_TERMS["lin_vel_xy"].per_task()["flat"] * DT
    w_wp = REWARD_TERMS["waypoint"].per_task()["gap"] * DT
    half = {"lin_vel_xy": 0.5 * w_vel * 100, "waypoint": 0.25 * w_wp * 100}
    assert mgr.tracking_fraction(flat, half, 100) == pytest.approx(0.5)
    assert mgr.tracking_fraction(gap, half, 100) == pytest.approx(0.25)
    assert math.isnan(mgr.tracking_fraction(flat, half, 0))


def test_a_registry_row_must_name_training_tasks_and_its_functions_parameters() -> None:
    good = dict(REWARD_TERMS)
    rw._check_registry(good)
    unknown = {**good, "torques": RewardTerm(rw.torques, -1.0, {"stairs": -2.0})}
    with pytest.raises(ValueError, match=r"'stairs'.* not training tasks"):
        rw._check_registry(unknown)
    unnamed = {**good, "collision": RewardTerm(rw.collision, -1.0)}
    with pytest.raises(ValueError, match="threshold"):
        rw._check_registry(unnamed)


def test_a_task_the_registry_does_not_name_takes_the_terms_weight() -> None:
    term = REWARD_TERMS["termination"]
    assert term.weight == -5.0 and "flat" not in term.tasks
    assert term.per_task()["flat"] == -5.0 and term.per_task()["gap"] == -20.0
    assert REWARD_TERMS["orientation"].per_task() == {t: (-1.0 if t == "flat" else None)
                                                      for t in TRAIN_TASKS}  # fmt: skip


def test_the_printed_table_reads_back_as_the_default_reward_config() -> None:
    """``python -m sim.reward_terms`` prints the table a run's YAML can hold: read back, it is
    every default term with every weight and parameter."""
    import yaml

    terms = yaml.safe_load("terms:\n" + rw.table_yaml(indent=2))["terms"]
    assert list(terms) == list(REWARD_TERMS)
    assert RewardConfig(terms=terms) == CFG
    assert "-2.0e-05" in rw.table_yaml()  # not 2e-05, which YAML 1.1 reads as a string


def test_a_parameter_outside_its_functions_range_is_a_config_error() -> None:
    from common.config import ConfigError
    from cts.config import make_config

    for term, param, bad in (("lin_vel_xy", "sigma", 0.0), ("joint_limits", "soft_fraction", 1.5),
                             ("collision", "threshold", -1.0)):  # fmt: skip
        with pytest.raises(ConfigError, match=f"{term}.*{param}"):
            make_config({"env": {"rewards": {"terms": {term: {"params": {param: bad}}}}}})


def test_a_term_given_without_its_parameters_keeps_the_registrys() -> None:
    from sim.config import RewardTermConfig

    cfg = RewardConfig(terms={"base_height": RewardTermConfig(weights={"gap": -1.0})})
    assert cfg.terms["base_height"].params == dict(REWARD_TERMS["base_height"].params)
    assert cfg.terms["base_height"].weights == {**REWARD_TERMS["base_height"].per_task(),
                                                "gap": -1.0}  # fmt: skip
