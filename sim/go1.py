"""Unitree Go1 model written from the published kinematic and inertial figures.

Primitive collision geoms only (no meshes). One MJCF holds the terrain and N robot copies
(``r{i}_`` name prefix); robot geoms collide with the terrain only (contype 1/conaffinity 0
for robots, 0/1 for terrain), never with each other or themselves, so one ``mj_step``
advances N independent robots. Robot geoms have the higher contact priority, so a contact's
friction is the robot geom's (the foot's 0.8, or a randomised value). Feet are separate
welded bodies so that their contact force can be read from ``cfrc_ext``.
"""

from __future__ import annotations

import numpy as np

from sim.config import RobotConfig

LEGS = ("FR", "FL", "RR", "RL")  # Unitree SDK order
JOINTS_PER_LEG = ("hip", "thigh", "calf")
JOINT_NAMES = tuple(f"{leg}_{j}_joint" for leg in LEGS for j in JOINTS_PER_LEG)
NUM_JOINTS = 12
NQ, NV = 19, 18  # per robot: free joint (7 / 6) + 12 hinges
NBODY = 17  # per robot: trunk + 4 x (hip, thigh, calf, foot), consecutive ids

JOINT_LOWER = np.array([-0.863, -0.686, -2.818] * 4, dtype=np.float32)
JOINT_UPPER = np.array([0.863, 4.501, -0.888] * 4, dtype=np.float32)
TORQUE_LIMIT = np.array([23.7, 23.7, 35.55] * 4, dtype=np.float32)  # N*m
HIP_JOINT_IDS = np.array([0, 3, 6, 9])

_HIP_POS = {"FR": (0.1881, -0.04675), "FL": (0.1881, 0.04675),
            "RR": (-0.1881, -0.04675), "RL": (-0.1881, 0.04675)}  # fmt: skip
_HIP_QUAT = {
    "FR": "0.507341 0.514169 0.495027 0.482891",
    "FL": "0.482891 0.495027 0.514169 0.507341",
    "RR": "0.495027 0.482891 0.507341 0.514169",
    "RL": "0.514169 0.507341 0.482891 0.495027",
}
_THIGH_QUAT_R = "0.65243 -0.0272313 0.0775126 0.753383"
_THIGH_QUAT_L = "0.753383 0.0775126 -0.0272313 0.65243"

TRUNK_MASS = 5.204
HIP_MASS, THIGH_MASS, CALF_MASS = 0.68, 1.009, 0.195862
TOTAL_MASS = TRUNK_MASS + 4 * (HIP_MASS + THIGH_MASS + CALF_MASS)  # 12.74 kg
FOOT_RADIUS = 0.023
CALF_LENGTH = 0.213


def _leg_xml(p: str, leg: str) -> str:
    x, y = _HIP_POS[leg]
    right = leg[1] == "R"
    sy = -1.0 if right else 1.0
    front = leg[0] == "F"
    sx = 1.0 if front else -1.0
    thigh_quat = _THIGH_QUAT_R if right else _THIGH_QUAT_L
    return f"""
      <body name="{p}{leg}_hip" pos="{x} {y} 0">
        <inertial pos="{-0.0049166 * sx} {0.00762615 * -sy} -8.865e-05" mass="{HIP_MASS}"
                  quat="{_HIP_QUAT[leg]}" diaginertia="0.000734064 0.000468438 0.000398719"/>
        <joint name="{p}{leg}_hip_joint" class="abduction"/>
        <geom class="col" type="cylinder" size="0.046 0.02" pos="0 {0.045 * sy} 0" zaxis="0 1 0"/>
        <body name="{p}{leg}_thigh" pos="0 {0.08 * sy} 0">
          <inertial pos="-0.00304722 {0.019315 * -sy} -0.0305004" mass="{THIGH_MASS}"
                    quat="{thigh_quat}" diaginertia="0.00478717 0.00460903 0.000709268"/>
          <joint name="{p}{leg}_thigh_joint" class="hip"/>
          <geom class="col" type="capsule" size="0.015" fromto="-0.02 0 0 -0.02 0 -0.16"/>
          <geom class="col" type="capsule" size="0.015" fromto="-0.02 0 -0.16 0 0 -0.2"/>
          <body name="{p}{leg}_calf" pos="0 0 -0.213">
            <inertial pos="0.00429862 0.000976676 -0.146197" mass="{CALF_MASS}"
                      quat="0.691246 0.00357467 0.00511118 0.722592"
                      diaginertia="0.00149767 0.00148468 3.58427e-05"/>
            <joint name="{p}{leg}_calf_joint" class="knee"/>
            <geom class="col" type="capsule" size="0.01" fromto="0 0 0 0.02 0 -0.13"/>
            <geom class="col" type="capsule" size="0.01" fromto="0.02 0 -0.13 0 0 -0.2"/>
            <body name="{p}{leg}_foot" pos="0 0 -{CALF_LENGTH}">
              <geom name="{p}{leg}_foot" class="col" type="sphere" size="{FOOT_RADIUS}"
                    friction="0.8 0.02 0.01"/>
            </body>
          </body>
        </body>
      </body>"""


def robot_xml(prefix: str, pos: tuple[float, float, float] = (0.0, 0.0, 0.32)) -> str:
    """One Go1 body tree; ``prefix`` is prepended to every name."""
    p = prefix
    legs = "".join(_leg_xml(p, leg) for leg in LEGS)
    return f"""
    <body name="{p}trunk" pos="{pos[0]} {pos[1]} {pos[2]}">
      <freejoint name="{p}root"/>
      <inertial pos="0.0223 0.002 -0.0005" mass="{TRUNK_MASS}"
                quat="-0.00342088 0.705204 0.000106698 0.708996"
                diaginertia="0.0716565 0.0630105 0.0168101"/>
      <geom class="col" type="box" size="0.125 0.04 0.057"/>
      <geom class="col" type="cylinder" size="0.058 0.125" pos="0 0.04 0" zaxis="1 0 0"/>
      <geom class="col" type="cylinder" size="0.058 0.125" pos="0 -0.04 0" zaxis="1 0 0"/>
      <geom class="col" type="box" size="0.03 0.05 0.04" pos="0.25 0 0.01"/>
      {legs}
    </body>"""


def scene_xml(
    terrain_xml: str,
    num_robots: int,
    dt: float = 0.005,
    iterations: int = 10,
    ls_iterations: int = 20,
    extra_assets: str = "",
    robot: RobotConfig | None = None,
) -> str:
    """Full MJCF: terrain geoms (already XML, contype 0 / conaffinity 1) plus robots, whose
    joints carry the passive terms of ``robot`` (default: ``RobotConfig()``).

    The sparse Jacobian is forced (MuJoCo picks dense below 60 dofs): with it, constraint
    islands keep robots independent, so a non-finite state stays in its own robot.
    """
    rob = robot or RobotConfig()
    passive = f'armature="{rob.joint_armature}" frictionloss="{rob.joint_friction}"'
    d_abd, d_hip, d_knee = rob.joint_damping
    robots = "".join(robot_xml(f"r{i}_", (0.0, 2.0 * i, 0.32)) for i in range(num_robots))
    actuators = "".join(
        f'<motor name="r{i}_{j}" joint="r{i}_{j}" ctrlrange="{-lim} {lim}" ctrllimited="true"/>'
        for i in range(num_robots)
        for j, lim in zip(JOINT_NAMES, TORQUE_LIMIT.tolist(), strict=True)
    )
    return f"""<mujoco model="go1_scene">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt}" iterations="{iterations}" ls_iterations="{ls_iterations}"
          integrator="implicitfast" cone="pyramidal" jacobian="sparse">
    <flag warmstart="enable"/>
  </option>
  <size memory="{max(64, 4 * num_robots)}M"/>
  <default>
    <geom contype="0" conaffinity="1" condim="3" friction="1.0 0.005 0.0001"/>
    <default class="col">
      <geom contype="1" conaffinity="0" condim="3" density="0" group="1" priority="1"/>
    </default>
    <default class="abduction">
      <joint axis="1 0 0" range="-0.863 0.863" damping="{d_abd}" {passive}/>
    </default>
    <default class="hip">
      <joint axis="0 1 0" range="-0.686 4.501" damping="{d_hip}" {passive}/>
    </default>
    <default class="knee">
      <joint axis="0 1 0" range="-2.818 -0.888" damping="{d_knee}" {passive}/>
    </default>
  </default>
  <asset>{extra_assets}</asset>
  <worldbody>
    <light pos="0 0 10" dir="0 0 -1" directional="true"/>
    {terrain_xml}
    {robots}
  </worldbody>
  <actuator>{actuators}</actuator>
</mujoco>"""
