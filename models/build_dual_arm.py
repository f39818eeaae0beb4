"""Generate ``dual_arm.xml``: the bundled 15-DoF dual-arm model (lift + two 7-DoF S-R-S arms).

Run ``python models/build_dual_arm.py`` to regenerate the MJCF. The inertial parameters are
computed here, so their provenance is reproducible (see ``models/README.md``):

* link masses follow the torque-controlled 7-DoF arm class (Franka Emika Panda, KUKA iiwa 7,
  KIST's dual arm): 16.2 kg per arm, 0.96 m reach from the shoulder roll axis to the tool point;
* each link is a two-part lumped body -- a uniform solid cylinder for the structure plus a
  uniform solid box for the motor/gear unit, offset from the link axis -- and its full inertia
  tensor (with products of inertia) is the exact composite inertia of those two solids about their
  common centre of mass (parallel-axis theorem).
"""

from __future__ import annotations

import pathlib

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent


def cylinder_inertia(m: float, r: float, length: float) -> np.ndarray:
    """Inertia (3, 3) [kg m^2] of a solid cylinder about its COM, axis along z."""
    ixx = m * (3 * r**2 + length**2) / 12.0
    return np.diag([ixx, ixx, 0.5 * m * r**2])


def box_inertia(m: float, size: tuple[float, float, float]) -> np.ndarray:
    """Inertia (3, 3) [kg m^2] of a solid box with full edge lengths ``size`` about its COM."""
    a, b, c = size
    return np.diag([b**2 + c**2, a**2 + c**2, a**2 + b**2]) * m / 12.0


def composite(parts: list[tuple[float, np.ndarray, np.ndarray]]) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, COM (3,) and inertia (3, 3) about that COM of rigid parts ``(m, com, I_com)``."""
    mass = sum(m for m, _, _ in parts)
    com = sum(m * c for m, c, _ in parts) / mass
    inertia = np.zeros((3, 3))
    for m, c, i_c in parts:
        d = c - com
        inertia += i_c + m * (d @ d * np.eye(3) - np.outer(d, d))
    return mass, com, inertia


# name, joint axis, body offset from parent (in the parent frame, left arm), range [rad],
# torque limit [N m], armature [kg m^2], structure length [m] (along -z), structure radius [m],
# structure mass [kg], motor mass [kg], motor offset (x, y) [m]
ARM = [
    ("shoulder_pitch", (0, 1, 0), (0.0, 0.0, 0.0), (-2.9, 2.9), 150.0, 0.30, 0.08, 0.07, 2.3, 1.2, (0.0, -0.04)),
    ("shoulder_roll", (1, 0, 0), (0.0, 0.08, 0.0), (-1.76, 1.76), 150.0, 0.30, 0.10, 0.06, 1.6, 0.9, (0.03, 0.0)),
    ("shoulder_yaw", (0, 0, 1), (0.0, 0.0, -0.10), (-2.9, 2.9), 80.0, 0.15, 0.30, 0.055, 2.2, 1.0, (0.0, 0.035)),
    ("elbow", (0, 1, 0), (0.0, 0.0, -0.30), (-3.0, 0.07), 80.0, 0.15, 0.20, 0.05, 1.8, 0.8, (0.03, 0.0)),
    ("wrist_yaw", (0, 0, 1), (0.0, 0.0, -0.20), (-2.9, 2.9), 24.0, 0.05, 0.18, 0.045, 1.3, 0.5, (0.0, 0.03)),
    ("wrist_pitch", (0, 1, 0), (0.0, 0.0, -0.18), (-2.0, 2.0), 24.0, 0.05, 0.06, 0.045, 0.8, 0.4, (0.025, 0.0)),
    ("wrist_roll", (0, 0, 1), (0.0, 0.0, -0.06), (-2.9, 2.9), 24.0, 0.05, 0.12, 0.04, 1.0, 0.4, (0.0, 0.02)),
]
EE_OFFSET = 0.12  # tool point below the wrist-roll body origin [m]
SHOULDER = (0.0, 0.22, 0.45)  # left shoulder in the torso frame [m]
DAMPING = {"shoulder": 0.5, "elbow": 0.3, "wrist": 0.1}
HOME = {  # the keyframe 'home' (left arm; right arm mirrored for roll / yaw signs)
    "shoulder_pitch": -0.5, "shoulder_roll": 0.25, "shoulder_yaw": 0.0, "elbow": -1.5,
    "wrist_yaw": 0.0, "wrist_pitch": -0.5, "wrist_roll": 0.0,
}
MIRRORED = ("shoulder_roll", "shoulder_yaw", "wrist_yaw", "wrist_roll")


def fmt(v) -> str:
    return " ".join(f"{x:.6g}" for x in np.atleast_1d(v))


def link_inertial(length, radius, m_struct, m_motor, motor_xy, side: float) -> str:
    cyl_com = np.array([0.0, 0.0, -length / 2])
    motor_com = np.array([motor_xy[0], side * motor_xy[1], -0.02])
    parts = [
        (m_struct, cyl_com, cylinder_inertia(m_struct, radius, length)),
        (m_motor, motor_com, box_inertia(m_motor, (0.06, 0.06, 0.08))),
    ]
    mass, com, i = composite(parts)
    full = [i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2]]
    return f'<inertial pos="{fmt(com)}" mass="{mass:.6g}" fullinertia="{fmt(full)}"/>'


def arm_xml(side_name: str, side: float, indent: str) -> tuple[str, list[str]]:
    lines, actuators = [], []
    shoulder = (SHOULDER[0], side * SHOULDER[1], SHOULDER[2])
    lines.append(f'{indent}<body name="{side_name}_shoulder_mount" pos="{fmt(shoulder)}">')
    depth = indent + "  "
    for k, (name, axis, off, rng, tmax, arm, length, rad, ms, mm, mxy) in enumerate(ARM):
        jname = f"{side_name}_{name}"
        pos = (off[0], side * off[1], off[2])
        lo, hi = rng
        group = "wrist" if name.startswith("wrist") else ("elbow" if name == "elbow" else "shoulder")
        lines.append(f'{depth}<body name="{jname}_link" pos="{fmt(pos)}">')
        d2 = depth + "  "
        lines.append(f"{d2}{link_inertial(length, rad, ms, mm, mxy, side)}")
        lines.append(
            f'{d2}<joint name="{jname}" axis="{fmt(axis)}" range="{lo:g} {hi:g}" '
            f'armature="{arm:g}" damping="{DAMPING[group]:g}"/>'
        )
        lines.append(
            f'{d2}<geom name="{jname}_geom" type="capsule" fromto="0 0 0 0 0 {-length:g}" '
            f'size="{rad:g}" material="{"link" if k % 2 == 0 else "joint"}"/>'
        )
        actuators.append(
            f'    <motor name="{jname}_motor" joint="{jname}" gear="1" '
            f'ctrlrange="{-tmax:g} {tmax:g}"/>'
        )
        if name == "wrist_roll":
            lines.append(f'{d2}<site name="{side_name}_ee" pos="0 0 {-EE_OFFSET:g}" size="0.015" rgba="1 0.3 0.3 1"/>')
            lines.append(f'{d2}<geom name="{side_name}_hand_geom" type="box" pos="0 0 {-EE_OFFSET + 0.02:g}" size="0.03 0.05 0.02" material="hand"/>')
        depth = d2
    for _ in ARM:
        depth = depth[:-2]
        lines.append(f"{depth}</body>")
    lines.append(f"{indent}</body>")
    return "\n".join(lines), actuators


def home_qpos() -> list[float]:
    q = [0.0]
    for side in (1.0, -1.0):
        for name, *_ in ARM:
            v = HOME[name]
            q.append(side * v if name in MIRRORED else v)
    return q


def build() -> str:
    torso_mass, torso_com, torso_i = composite([
        (16.0, np.array([0.0, 0.0, 0.25]), box_inertia(16.0, (0.25, 0.40, 0.50))),
        (4.0, np.array([-0.05, 0.0, 0.55]), box_inertia(4.0, (0.12, 0.12, 0.10))),
    ])
    torso_full = [torso_i[0, 0], torso_i[1, 1], torso_i[2, 2], torso_i[0, 1], torso_i[0, 2], torso_i[1, 2]]
    left, act_l = arm_xml("left", 1.0, "        ")
    right, act_r = arm_xml("right", -1.0, "        ")
    lift_act = '    <motor name="lift_motor" joint="lift" gear="1" ctrlrange="-1500 1500"/>'
    return f"""<!-- Generated by models/build_dual_arm.py; edit that file, not this one. -->
<mujoco model="dual_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast"/>
  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <joint limited="true"/>
  </default>
  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.27 0.3" rgb2="0.3 0.32 0.35" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="6 6"/>
    <material name="base" rgba="0.25 0.25 0.28 1"/>
    <material name="torso" rgba="0.75 0.75 0.78 1"/>
    <material name="link" rgba="0.9 0.9 0.92 1"/>
    <material name="joint" rgba="0.2 0.45 0.8 1"/>
    <material name="hand" rgba="0.3 0.3 0.3 1"/>
  </asset>
  <worldbody>
    <light pos="0 -1 3" dir="0 0.3 -1"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="floor"/>
    <body name="base" pos="0 0 0">
      <geom name="pedestal" type="cylinder" pos="0 0 0.4" size="0.12 0.4" material="base"/>
      <body name="torso" pos="0 0 0.8">
        <inertial pos="{fmt(torso_com)}" mass="{torso_mass:.6g}" fullinertia="{fmt(torso_full)}"/>
        <joint name="lift" type="slide" axis="0 0 1" range="-0.2 0.2" armature="2" damping="20"/>
        <geom name="torso_geom" type="box" pos="0 0 0.25" size="0.125 0.2 0.25" material="torso"/>
        <geom name="head_geom" type="sphere" pos="0 0 0.62" size="0.09" material="torso"/>
{left}
{right}
      </body>
    </body>
  </worldbody>
  <actuator>
{lift_act}
{chr(10).join(act_l)}
{chr(10).join(act_r)}
  </actuator>
  <keyframe>
    <key name="home" qpos="{fmt(home_qpos())}"/>
  </keyframe>
</mujoco>
"""


if __name__ == "__main__":
    (HERE / "dual_arm.xml").write_text(build())
    print("wrote", HERE / "dual_arm.xml")
