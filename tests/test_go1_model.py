"""The Go1 model against the published figures (shared facts)."""

import mujoco
import numpy as np
import pytest

from sim import go1
from sim.config import RobotConfig

FLOOR = '<geom type="box" size="20 20 0.5" pos="0 0 -0.5"/>'


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(go1.scene_xml(FLOOR, 1))


def _body(m: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)


def test_total_mass_within_one_percent(model: mujoco.MjModel) -> None:
    total = model.body_subtreemass[_body(model, "r0_trunk")]
    assert total == pytest.approx(12.74, rel=0.01)


@pytest.mark.parametrize(
    ("suffix", "mass"),
    [("trunk", 5.204), ("FR_hip", 0.68), ("RL_thigh", 1.009), ("FL_calf", 0.195862)],
)
def test_body_masses(model: mujoco.MjModel, suffix: str, mass: float) -> None:
    assert model.body_mass[_body(model, f"r0_{suffix}")] == pytest.approx(mass)


def test_joint_limits_axes_and_motor_limits(model: mujoco.MjModel) -> None:
    expect = {"hip": (-0.863, 0.863, 23.7, [1, 0, 0]),
              "thigh": (-0.686, 4.501, 23.7, [0, 1, 0]),
              "calf": (-2.818, -0.888, 35.55, [0, 1, 0])}  # fmt: skip
    for leg in go1.LEGS:
        for part, (lo, hi, tau, axis) in expect.items():
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"r0_{leg}_{part}_joint")
            np.testing.assert_allclose(model.jnt_range[j], [lo, hi])
            np.testing.assert_allclose(model.jnt_axis[j], axis)
            a = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, f"r0_{leg}_{part}_joint")
            np.testing.assert_allclose(model.actuator_ctrlrange[a], [-tau, tau])


@pytest.mark.parametrize(
    ("damping", "friction", "armature"),
    [((0.0, 0.0, 0.0), 0.0, 0.01),  # the default: the PD law alone, with the rotor inertia
     ((1.0, 2.0, 2.0), 0.2, 0.01)],  # MuJoCo Menagerie's terms
)  # fmt: skip
def test_joints_carry_the_configs_passive_terms(damping, friction, armature) -> None:
    robot = RobotConfig(joint_damping=damping, joint_friction=friction, joint_armature=armature)
    default = RobotConfig()
    if (damping, friction, armature) == (
        default.joint_damping,
        default.joint_friction,
        default.joint_armature,
    ):
        robot = None  # scene_xml's default is the config's
    m = mujoco.MjModel.from_xml_string(go1.scene_xml(FLOOR, 2, robot=robot))
    for r in range(2):
        for leg in go1.LEGS:
            for part, d in zip(("hip", "thigh", "calf"), damping, strict=True):
                name = f"r{r}_{leg}_{part}_joint"
                dof = m.jnt_dofadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]
                assert m.dof_damping[dof] == pytest.approx(d), name
                assert m.dof_frictionloss[dof] == pytest.approx(friction), name
                assert m.dof_armature[dof] == pytest.approx(armature), name
    np.testing.assert_allclose(go1.JOINT_LOWER[:3], [-0.863, -0.686, -2.818])
    np.testing.assert_allclose(go1.TORQUE_LIMIT[:3], [23.7, 23.7, 35.55])


def test_primitive_geoms_and_feet(model: mujoco.MjModel) -> None:
    assert model.nmesh == 0
    for leg in go1.LEGS:
        g = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"r0_{leg}_foot")
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
        assert model.geom_size[g][0] == pytest.approx(0.023)
        assert model.geom_friction[g][0] == pytest.approx(0.8)
        calf = _body(model, f"r0_{leg}_calf")
        foot = model.geom_bodyid[g]
        assert model.body_parentid[foot] == calf
        np.testing.assert_allclose(model.body_pos[foot], [0, 0, -0.213])


def test_robots_collide_with_terrain_only() -> None:
    # two robots at the same place: they overlap but must produce terrain contacts only
    m = mujoco.MjModel.from_xml_string(go1.scene_xml(FLOOR, 2))
    d = mujoco.MjData(m)
    q = d.qpos.reshape(2, go1.NQ)
    q[:, 0:3] = (0.0, 0.0, 0.30)
    q[:, 3] = 1.0
    q[:, 7:] = [-0.1, 0.8, -1.5, 0.1, 0.8, -1.5, -0.1, 1.0, -1.5, 0.1, 1.0, -1.5]
    mujoco.mj_forward(m, d)
    assert d.ncon > 0
    for c in d.contact[: d.ncon]:
        bodies = {m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]}
        assert 0 in bodies, "a contact between two robot bodies"
