from pathlib import Path

import pytest

from common.config import PAPER_REWARD_WEIGHTS, ConfigError, RunConfig, load_config, make_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_defaults_are_the_papers() -> None:
    c = RunConfig()
    assert c.env.sim.dt == 0.005 and c.env.sim.decimation == 4
    assert c.env.sim.policy_dt == pytest.approx(0.02)
    assert c.student_fraction == 0.15
    assert c.env.observations.history_length == 10
    assert c.env.terrain.step_height == (0.02, 0.22)
    assert c.env.terrain.gap_width == (0.05, 0.50)
    assert c.env.terrain.obstacle_height == (0.05, 0.50)
    assert c.env.terrain.slope_deg == (0.0, 30.0)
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
        ("env:\n  terrain:\n    gap_width: [0.5, 0.1]\n", "env.terrain.gap_width"),
        ("env:\n  robot:\n    default_pose: [0, 1]\n", "env.robot.default_pose"),
        (
            "env:\n  rewards:\n    weights:\n      bogus: [1, 1, 1, 1, 1, 1]\n",
            "env.rewards.weights",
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
    assert c.env.rewards.shared_reward and c.env.rewards.weights == PAPER_REWARD_WEIGHTS
