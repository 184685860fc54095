from pathlib import Path

import pytest

from common.config import ConfigError
from common.tasks import TRAIN_TASKS
from cts.config import RunConfig, load_config, make_config
from sim.config import RewardConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_defaults_are_the_papers() -> None:
    c = RunConfig()
    assert c.env.sim.dt == 0.005 and c.env.sim.decimation == 4
    assert c.env.sim.policy_dt == pytest.approx(0.02)
    assert c.student_fraction == 0.15
    assert c.env.observations.history_length == 10
    d = c.env.terrain.difficulty
    assert d["ascend"] == d["descend"] == (0.02, 0.22)  # step height, m
    assert d["gap"] == (0.05, 0.50)  # gap width, m
    assert d["climb_up"] == d["climb_down"] == (0.05, 0.50)  # obstacle height, m
    assert d["slope_up"] == d["slope_down"] == (0.0, 30.0)  # deg
    assert "flat" not in d
    assert not c.env.domain_rand.enabled


def test_default_yaml_is_the_default_tree() -> None:
    assert load_config(CONFIGS / "default.yaml") == RunConfig()


def test_yaml_overrides_only_what_it_names(tmp_path: Path) -> None:
    p = tmp_path / "run.yaml"
    p.write_text("name: dr-phase\nenv:\n  num_envs: 8\n  domain_rand:\n    enabled: true\n")
    c = load_config(p)
    assert c.name == "dr-phase" and c.env.num_envs == 8 and c.env.domain_rand.enabled
    assert c.env.domain_rand.friction == RunConfig().env.domain_rand.friction
    assert c.env.sim == RunConfig().env.sim


@pytest.mark.parametrize(
    ("yaml_text", "field"),
    [
        ("env:\n  sim:\n    dt: -0.1\n", "env.sim.dt"),
        ("env:\n  sim:\n    dtt: 0.1\n", "env.sim.dtt"),
        ("env:\n  terrain:\n    difficulty: {gap: [0.5, 0.1]}\n", "env.terrain.difficulty"),
        ("env:\n  terrain:\n    difficulty: {flat: [0, 1]}\n", "env.terrain.difficulty"),
        ("env:\n  terrain:\n    gap_width: [0.5, 0.1]\n", "env.terrain.difficulty"),
        ("env:\n  robot:\n    default_pose: [0, 1]\n", "env.robot.default_pose"),
        (
            "env:\n  rewards:\n    terms:\n      bogus: {weights: {flat: 1}}\n",
            "env.rewards.terms",
        ),
        (
            "env:\n  rewards:\n    terms:\n      collision: {params: {thresh: 1.0}}\n",
            "env.rewards.terms",
        ),
        (
            "env:\n  rewards:\n    terms:\n      collision: {weights: [1, 1]}\n",
            "env.rewards.terms.collision.weights",
        ),
        (
            "env:\n  rewards:\n    terms:\n      collision: {weights: {stairs: -1}}\n",
            "env.rewards.terms.collision.weights",
        ),
        ("env:\n  observations:\n    depth:\n      near: 3.0\n", "env.observations.depth"),
        ("student_fraction: 1.5\n", "student_fraction"),
        ("env:\n  domain_rand:\n    latency_steps: [3, 1]\n", "env.domain_rand.latency_steps"),
        ("env:\n  domain_rand:\n    latency_steps: [-1, 2]\n", "env.domain_rand.latency_steps"),
    ],
)
def test_invalid_values_name_the_field(tmp_path: Path, yaml_text: str, field: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(yaml_text)
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert field in str(err.value) and str(p) in str(err.value)


def test_not_a_mapping_and_not_yaml(tmp_path: Path) -> None:
    p = tmp_path / "list.yaml"
    p.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(p)
    p.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(p)


def test_make_config_merges_nested_overrides() -> None:
    c = make_config({"env": {"rewards": {"shared_reward": True}}})
    assert c.env.rewards.shared_reward and c.env.rewards.terms == RewardConfig().terms


EXPERIMENTS = {
    "cts_moe": {},
    "cts_single": {("policy", "num_experts"): 1},
    "blind_cts_moe": {("policy", "blind"): True},
    "blind_cts_single": {("policy", "num_experts"): 1, ("policy", "blind"): True},
    "mc_mr": {},
    "sc_mr": {("policy", "shared_critic"): True},
    "mc_sr": {("env", "rewards", "shared_reward"): True},
    "sc_sr": {("policy", "shared_critic"): True, ("env", "rewards", "shared_reward"): True},
}
ABLATION_TASKS = {("trainer", "tasks"): ("flat", "climb_up")}


def _leaves(d: dict, prefix: tuple = ()) -> dict[tuple, object]:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, (*prefix, k)))
        else:
            out[(*prefix, k)] = v
    return out


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_experiment_configs_differ_from_the_default_only_in_their_switch(name: str) -> None:
    cfg = load_config(CONFIGS / "experiments" / f"{name}.yaml")
    base = _leaves(RunConfig().model_dump())
    got = _leaves(cfg.model_dump())
    diff = {k: v for k, v in got.items() if base[k] != v and k != ("name",)}
    want = dict(EXPERIMENTS[name])
    if name[:2] in ("mc", "sc"):
        want.update(ABLATION_TASKS)
    assert diff == want
    assert cfg.name == name.replace("_", "-")


def test_compact_preset_shrinks_networks_and_envs_only() -> None:
    cfg = load_config(CONFIGS / "compact_cpu.yaml")
    base = RunConfig()
    assert cfg.env.num_envs < base.env.num_envs
    assert cfg.policy.expert_hidden[0] < base.policy.expert_hidden[0]
    assert cfg.algorithm == base.algorithm
    assert cfg.env.model_dump(exclude={"num_envs"}) == base.env.model_dump(exclude={"num_envs"})


def test_local_paper_config_differs_from_the_default_only_in_the_hand_off() -> None:
    cfg = load_config(CONFIGS / "paper_local.yaml")
    base = _leaves(RunConfig().model_dump())
    diff = {k: v for k, v in _leaves(cfg.model_dump()).items() if base[k] != v}
    assert diff == {("cluster", "max_policy_lag"): 0}


def test_a_file_that_sets_one_reward_term_keeps_every_other_term(tmp_path: Path) -> None:
    p = tmp_path / "one_term.yaml"
    p.write_text("env:\n  rewards:\n    terms:\n      collision: {weights: {gap: -2}}")
    terms = load_config(p).env.rewards.terms
    paper = RewardConfig().terms
    assert terms["collision"].weights == {**paper["collision"].weights, "gap": -2.0}
    assert terms["collision"].weights["flat"] == -0.5
    assert terms["collision"].params == paper["collision"].params == {"threshold": 0.1}
    assert {k: v for k, v in terms.items() if k != "collision"} == {
        k: v for k, v in paper.items() if k != "collision"
    }


def test_a_file_that_sets_one_parameter_keeps_the_terms_weights(tmp_path: Path) -> None:
    p = tmp_path / "one_param.yaml"
    p.write_text("env:\n  rewards:\n    terms:\n      base_height: {params: {target: 0.28}}\n")
    term = load_config(p).env.rewards.terms["base_height"]
    assert term.params == {"target": 0.28}
    assert term.weights == RewardConfig().terms["base_height"].weights


def test_a_config_in_the_layout_before_the_term_registry_reads_as_the_same_terms() -> None:
    paper = RewardConfig().terms
    earlier = {
        "weights": {name: list(t.weights.values()) for name, t in paper.items()},
        "tracking_sigma": 0.3, "base_height_target": 0.3, "soft_joint_limit": 0.9,
        "contact_force_threshold": 0.1, "shared_reward": False,
    }  # fmt: skip
    got = RewardConfig.model_validate(earlier).terms
    assert got["lin_vel_xy"].params == got["ang_vel_z"].params == {"sigma": 0.3}
    assert {k: v for k, v in got.items() if k not in ("lin_vel_xy", "ang_vel_z")} == {
        k: v for k, v in paper.items() if k not in ("lin_vel_xy", "ang_vel_z")
    }
    # a file of the earlier layout that set one term's weights keeps the rest
    one = make_config({"env": {"rewards": {"weights": {"collision": [-2.0] * len(TRAIN_TASKS)}}}})
    assert one.env.rewards.terms["collision"].weights == dict.fromkeys(TRAIN_TASKS, -2.0)
    assert one.env.rewards.terms["torques"] == paper["torques"]


def test_a_config_with_a_weight_list_per_term_reads_as_the_same_table() -> None:
    """The layout before the weights were keyed by task: a list per term, in task order."""
    saved = RunConfig().model_dump(mode="json")
    for term in saved["env"]["rewards"]["terms"].values():
        term["weights"] = [term["weights"][t] for t in TRAIN_TASKS]
    assert RunConfig.model_validate(saved) == RunConfig()
    assert make_config(saved) == RunConfig()


def test_a_config_with_a_range_per_quantity_reads_as_the_same_terrain_ranges() -> None:
    """The layout before the ranges moved onto the terrain specs: step_height, gap_width,
    obstacle_height, rough_height and slope_deg, each for the terrains it spans."""
    earlier = {"step_height": [0.02, 0.15], "gap_width": [0.05, 0.3], "slope_deg": [0, 20]}
    got = make_config({"env": {"terrain": earlier}}).env.terrain.difficulty
    assert got["ascend"] == got["descend"] == (0.02, 0.15)
    assert got["gap"] == (0.05, 0.3) and got["slope_up"] == got["slope_down"] == (0.0, 20.0)
    assert got["climb_up"] == RunConfig().env.terrain.difficulty["climb_up"]


def test_a_checkpoint_whose_config_does_not_validate_is_refused_not_skipped() -> None:
    from cts.storage.checkpoint import (
        CheckpointError,
        IncompatibleCheckpointError,
        check_compatible,
    )

    saved = RunConfig().model_dump(mode="json")
    saved["env"]["rewards"]["terms"]["collision"]["weights"] = [1.0]
    with pytest.raises(IncompatibleCheckpointError, match="collision") as err:
        check_compatible(RunConfig(), saved)
    assert not isinstance(err.value, CheckpointError)  # restore_newest skips only those
