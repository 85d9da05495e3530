"""The two DustBench embodiments: their MJCF, and how state and action map onto the simulation.

Both carry the same parallel gripper. Its frame is the TCP: the point between the fingertips,
1.5 cm above their ends, z up; the fingers close along its y axis. Robot geoms are in geom
group 1, so that a render can hide them. Gripper action: 1 = close, 0 = open (binary; above
0.5 closes). Gripper state: closure in [0, 1], continuous: 0 fully open, 1 fingers touching
(a 4 cm cube held leaves about 0.55).

dustbench_cartesian: the TCP rides three slide joints along the world axes, so the joint
positions are the TCP's world xyz. State = action = [x, y, z, gripper].

dustbench_arm: base yaw, shoulder, elbow and wrist pitch (all pitch joints positive = up) and a
wrist roll about the downward gripper axis, so the gripper points straight down when the wrist
pitch cancels the others (what `Arm.joint_targets` gives). State = action = [5 joint angles, gripper].
"""
from __future__ import annotations

import math

import mujoco
import numpy as np

from dustdata.sim.dustbench.scene import look_at

FINGER_OPEN = 0.045            # m per finger: a 9 cm gap
GRIP_CLOSE_AT = 0.5            # a gripper action above this closes
HOME_Z = 0.22

_GRIPPER = """
<geom class="palm" type="box" size="0.02 0.065 0.012" pos="0 0 0.067" rgba="0.25 0.25 0.28 1"/>
<geom class="link" type="cylinder" size="0.022 0.03" pos="0 0 0.109" rgba="0.35 0.35 0.38 1"/>
<site name="tcp" pos="0 0 0" size="0.004" rgba="1 0 1 0"/>
<camera name="wrist" pos="{wrist_cam_pos}" xyaxes="{wrist_cam_axes}" fovy="75"/>
<body name="finger_l" gravcomp="1">
  <inertial pos="0 0 0.02" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
  <joint name="finger_l" type="slide" axis="0 1 0" range="0 {open}" damping="3" armature="0.01"/>
  <geom class="finger" type="box" size="0.012 0.005 0.035" pos="0 0.005 0.02"/>
</body>
<body name="finger_r" gravcomp="1">
  <inertial pos="0 0 0.02" mass="0.03" diaginertia="1e-5 1e-5 1e-5"/>
  <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {open}" damping="3" armature="0.01"/>
  <geom class="finger" type="box" size="0.012 0.005 0.035" pos="0 -0.005 0.02"/>
</body>
"""

_GRIPPER_ACTUATORS = """
<position name="finger_l" joint="finger_l" kp="400" ctrlrange="0 {open}" forcerange="-12 12"/>
<position name="finger_r" joint="finger_r" kp="400" ctrlrange="0 {open}" forcerange="-12 12"/>
"""


def gripper_mjcf() -> str:
    pos, target = (-0.055, 0.0, 0.058), (0.02, 0.0, -0.04)   # behind the fingers, under the palm
    return _GRIPPER.format(open=FINGER_OPEN, wrist_cam_pos=" ".join(map(str, pos)),
                           wrist_cam_axes=look_at(pos, target, up=(1.0, 0.0, 0.0)))


class Robot:
    """Shared by both embodiments: the gripper's state and command, the TCP."""
    name: str
    joints: tuple[str, ...]    # the arm's joints, in state/action order (the gripper follows)

    def bind(self, model: mujoco.MjModel) -> None:
        self.qadr = np.array([model.jnt_qposadr[model.joint(j).id] for j in self.joints])
        self.vadr = np.array([model.jnt_dofadr[model.joint(j).id] for j in self.joints])
        self.fingers = np.array([model.jnt_qposadr[model.joint(j).id] for j in ("finger_l", "finger_r")])
        self.act = np.array([model.actuator(j).id for j in self.joints])
        self.finger_act = np.array([model.actuator(j).id for j in ("finger_l", "finger_r")])
        self.tcp_site = model.site("tcp").id

    @property
    def dim(self) -> int:
        return len(self.joints) + 1

    def closure(self, data: mujoco.MjData) -> float:
        return float(np.clip(1.0 - data.qpos[self.fingers].mean() / FINGER_OPEN, 0.0, 1.0))

    def state(self, data: mujoco.MjData) -> np.ndarray:
        return np.append(data.qpos[self.qadr], self.closure(data)).astype(np.float32)

    def apply(self, data: mujoco.MjData, action: np.ndarray) -> None:
        action = np.asarray(action, np.float64)
        if action.shape != (self.dim,):
            raise ValueError(f"{self.name}: action must have shape ({self.dim},), got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"{self.name}: action has a non-finite value: {action.tolist()}")
        data.ctrl[self.act] = action[:-1]
        data.ctrl[self.finger_act] = 0.0 if action[-1] > GRIP_CLOSE_AT else FINGER_OPEN

    def tcp(self, data: mujoco.MjData) -> np.ndarray:
        return data.site_xpos[self.tcp_site].copy()

    def home(self, data: mujoco.MjData, tcp: np.ndarray) -> None:
        """Put the robot at rest with its TCP at `tcp` (gripper pointing down, yaw 0), gripper open."""
        q = self.joint_targets(tcp, 0.0)
        data.qpos[self.qadr] = q
        data.qpos[self.fingers] = FINGER_OPEN
        data.ctrl[self.act] = q
        data.ctrl[self.finger_act] = FINGER_OPEN

    def action(self, tcp: np.ndarray, yaw: float, close: bool) -> np.ndarray:
        """The action that puts the TCP at `tcp`, the hand turned to world yaw `yaw` (the arm; the gantry
        cannot turn) and the gripper closed or open."""
        return np.append(self.joint_targets(tcp, yaw), float(close)).astype(np.float32)


class Cartesian(Robot):
    name = "dustbench_cartesian"
    joints = ("gantry_x", "gantry_y", "gantry_z")
    low = np.array([0.10, -0.40, 0.0])
    high = np.array([0.80, 0.40, 0.40])

    def mjcf(self) -> tuple[str, str]:
        """(worldbody XML, actuator XML)."""
        lo, hi = self.low, self.high
        body = f"""
<body name="gantry_x" gravcomp="1">
  <inertial pos="0 0 0" mass="0.4" diaginertia="1e-3 1e-3 1e-3"/>
  <joint name="gantry_x" type="slide" axis="1 0 0" range="{lo[0]} {hi[0]}" damping="90"/>
  <body name="gantry_y" gravcomp="1">
    <inertial pos="0 0 0" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
    <joint name="gantry_y" type="slide" axis="0 1 0" range="{lo[1]} {hi[1]}" damping="80"/>
    <body name="hand" gravcomp="1">
      <inertial pos="0 0 0.06" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
      <joint name="gantry_z" type="slide" axis="0 0 1" range="{lo[2]} {hi[2]}" damping="70"/>
      {gripper_mjcf()}
    </body>
  </body>
</body>"""
        actuators = "".join(
            f'<position name="{j}" joint="{j}" kp="1500" ctrlrange="{lo[i]} {hi[i]}" forcerange="-60 60"/>\n'
            for i, j in enumerate(self.joints)) + _GRIPPER_ACTUATORS.format(open=FINGER_OPEN)
        return body, actuators

    def joint_targets(self, tcp: np.ndarray, yaw: float) -> np.ndarray:
        return np.clip(np.asarray(tcp, np.float64), self.low, self.high)


class Arm(Robot):
    name = "dustbench_arm"
    joints = ("base_yaw", "shoulder", "elbow", "wrist_pitch", "wrist_roll")
    H0, L1, L2, L3 = 0.16, 0.36, 0.36, 0.13   # shoulder height, upper arm, forearm, wrist pitch axis -> TCP
    low = np.array([-1.7, -0.6, -2.9, -3.4, -1.7])
    high = np.array([1.7, 2.2, 0.2, 0.8, 1.7])

    def mjcf(self) -> tuple[str, str]:
        lo, hi, H0, L1, L2, L3 = self.low, self.high, self.H0, self.L1, self.L2, self.L3
        rng = [f'range="{lo[i]} {hi[i]}"' for i in range(5)]
        body = f"""
<body name="arm_base">
  <geom class="link" type="cylinder" size="0.06 0.02" pos="0 0 0.02" rgba="0.2 0.2 0.22 1"/>
  <body name="link1" gravcomp="1">
    <inertial pos="0 0 0.08" mass="0.8" diaginertia="4e-3 4e-3 2e-3"/>
    <joint name="base_yaw" axis="0 0 1" {rng[0]} damping="12" armature="0.05"/>
    <geom class="link" type="capsule" fromto="0 0 0.02 0 0 {H0}" size="0.04"/>
    <body name="link2" pos="0 0 {H0}" gravcomp="1">
      <inertial pos="{L1 / 2} 0 0" mass="0.6" diaginertia="1e-3 7e-3 7e-3"/>
      <joint name="shoulder" axis="0 -1 0" {rng[1]} damping="12" armature="0.05"/>
      <geom class="link" type="capsule" fromto="0 0 0 {L1} 0 0" size="0.032"/>
      <body name="link3" pos="{L1} 0 0" gravcomp="1">
        <inertial pos="{L2 / 2} 0 0" mass="0.4" diaginertia="1e-3 5e-3 5e-3"/>
        <joint name="elbow" axis="0 -1 0" {rng[2]} damping="8" armature="0.03"/>
        <geom class="link" type="capsule" fromto="0 0 0 {L2} 0 0" size="0.026"/>
        <body name="link4" pos="{L2} 0 0" gravcomp="1">
          <inertial pos="0.04 0 0" mass="0.2" diaginertia="5e-4 5e-4 5e-4"/>
          <joint name="wrist_pitch" axis="0 -1 0" {rng[3]} damping="4" armature="0.02"/>
          <geom class="link" type="sphere" size="0.03"/>
          <body name="hand" pos="{L3} 0 0" xyaxes="0 0 1 0 1 0" gravcomp="1">
            <inertial pos="0 0 0.06" mass="0.3" diaginertia="1e-3 1e-3 1e-3"/>
            <joint name="wrist_roll" axis="0 0 1" {rng[4]} damping="2" armature="0.02"/>
            {gripper_mjcf()}
          </body>
        </body>
      </body>
    </body>
  </body>
</body>"""
        kp = (300, 400, 300, 120, 60)
        actuators = "".join(
            f'<position name="{j}" joint="{j}" kp="{kp[i]}" ctrlrange="{lo[i]} {hi[i]}" forcerange="-80 80"/>\n'
            for i, j in enumerate(self.joints)) + _GRIPPER_ACTUATORS.format(open=FINGER_OPEN)
        return body, actuators

    def joint_targets(self, tcp: np.ndarray, yaw: float) -> np.ndarray:
        """Closed-form IK: TCP at `tcp`, gripper pointing down, turned to world yaw `yaw` (within the roll range)."""
        x, y, z = np.asarray(tcp, np.float64)
        q1 = math.atan2(y, x)
        r = max(math.hypot(x, y), 0.12)
        dx, dz = r, z + self.L3 - self.H0
        d = min(math.hypot(dx, dz), self.L1 + self.L2 - 1e-6)
        cos_e = (d * d - self.L1 ** 2 - self.L2 ** 2) / (2 * self.L1 * self.L2)
        e = math.acos(max(-1.0, min(1.0, cos_e)))
        alpha = math.atan2(dz, dx) + math.atan2(self.L2 * math.sin(e), self.L1 + self.L2 * math.cos(e))
        roll = (yaw - q1 + math.pi) % (2 * math.pi) - math.pi
        q = np.array([q1, alpha, -e, -math.pi / 2 - (alpha - e), roll])
        return np.clip(q, self.low, self.high)


ROBOTS = {r.name: r for r in (Cartesian, Arm)}


def make_robot(name: str) -> Robot:
    if name not in ROBOTS:
        raise ValueError(f"unknown DustBench embodiment {name!r}; have {', '.join(ROBOTS)}")
    return ROBOTS[name]()
