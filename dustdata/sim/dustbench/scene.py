"""The DustBench tabletop as MJCF, written here: table, lights, cameras, and the task objects.

A scene is compiled once per (task, embodiment); a reset moves and paints what it holds
(static bodies through model.body_pos, free ones through qpos, colours through geom_rgba), so
re-seeding needs no recompile. Geoms named "<object>:paint" take the object's colour.

Contacts are kept few with collision bits: the table and static walls (1) touch objects (2)
and the gripper (4); objects touch each other and the gripper; drawers and buttons touch the
gripper only; arm links and decorations touch nothing.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from dustdata.sim.dustbench.robots import Robot

TIMESTEP = 1 / 300        # s: 10 Hz control, 30 Hz cameras and 100 Hz joint states all land on physics steps
COLOURS = {"red": (0.85, 0.12, 0.12), "green": (0.12, 0.65, 0.2), "blue": (0.15, 0.3, 0.9),
           "yellow": (0.95, 0.8, 0.1), "purple": (0.55, 0.2, 0.75)}
CUBE_HALF = 0.02
BLOCK_HALF = 0.025
TRAY_INNER = 0.06         # half width inside the walls
ZONE_HALF = 0.06
DRAWER_TRAVEL = 0.16
BUTTON_TRAVEL = 0.012
CAMERAS = {  # fixed cameras: name -> (position, look-at point, vertical field of view in degrees)
    "side": ((0.24, -0.6, 0.5), (0.46, 0.03, 0.02), 45),
    "ego": ((0.0, 0.0, 0.55), (0.46, 0.0, 0.0), 55),   # a person's head behind the robot: the EgoDex view
}


def look_at(pos, target, up=(0.0, 0.0, 1.0)) -> str:
    """MJCF xyaxes of a camera at pos looking at target (cameras look along their -z)."""
    forward = np.subtract(target, pos) / np.linalg.norm(np.subtract(target, pos))
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return " ".join(f"{v:.6f}" for v in (*right, *np.cross(right, forward)))


_DEFAULTS = """
<default>
  <geom contype="0" conaffinity="0" rgba="0.6 0.6 0.6 1"/>
  <default class="static"><geom contype="1" conaffinity="0"/></default>
  <default class="object"><geom contype="2" conaffinity="7" condim="4" friction="1 0.02 0.001"/></default>
  <default class="finger"><geom contype="4" conaffinity="1" condim="4" friction="1.5 0.02 0.001" group="1"
                                rgba="0.3 0.3 0.33 1"/></default>
  <default class="palm"><geom contype="4" conaffinity="1" group="1"/></default>
  <default class="fixture"><geom contype="0" conaffinity="4"/></default>
  <default class="link"><geom rgba="0.85 0.85 0.88 1" group="1"/></default>
</default>
"""


def cube(name: str, half: float = CUBE_HALF, mass: float = 0.05) -> str:
    return f"""
<body name="{name}" pos="0 0 {half}">
  <freejoint name="{name}"/>
  <geom name="{name}:paint" class="object" type="box" size="{half} {half} {half}" mass="{mass}"/>
</body>"""


def tray(name: str) -> str:
    """A square bowl: a coloured floor and four low walls."""
    w, t, h = TRAY_INNER, 0.006, 0.02
    walls = [(w + t, 0, t, w + 2 * t), (-w - t, 0, t, w + 2 * t), (0, w + t, w, t), (0, -w - t, w, t)]
    geoms = "".join(f'<geom name="{name}:paint:{i}" class="static" type="box" size="{sx} {sy} {h}" '
                    f'pos="{x} {y} {h}"/>' for i, (x, y, sx, sy) in enumerate(walls))
    return f"""
<body name="{name}">
  <geom name="{name}:paint:floor" type="box" size="{w} {w} 0.002" pos="0 0 0.002"/>
  {geoms}
</body>"""


def zone(name: str) -> str:
    return f"""
<body name="{name}">
  <geom name="{name}:paint" type="box" size="{ZONE_HALF} {ZONE_HALF} 0.001" pos="0 0 0.001"/>
</body>"""


DRAWER_HALF = (0.09, 0.08, 0.06)   # the cabinet's half sizes
DRAWER_BAR = (-0.056, 0.07)         # the handle bar (x from the drawer's front plane, z), 4.2 cm clear of the front
DRAWER_GAP_X = -0.029               # x from the front plane: the middle of the gap behind the bar


def drawer(name: str) -> str:
    """A cabinet opening toward the robot (-x): a slide joint, a front and a bar handle."""
    hx, hy, hz = DRAWER_HALF
    bx, bz = DRAWER_BAR
    return f"""
<body name="{name}" pos="0 0 0">
  <geom name="{name}:paint:top" type="box" size="{hx} {hy} 0.008" pos="0 0 {2 * hz}"/>
  <geom name="{name}:paint:left" type="box" size="{hx} 0.008 {hz}" pos="0 {hy} {hz}"/>
  <geom name="{name}:paint:right" type="box" size="{hx} 0.008 {hz}" pos="0 {-hy} {hz}"/>
  <geom type="box" size="0.008 {hy} {hz}" pos="{hx} 0 {hz}" rgba="0.3 0.3 0.3 1"/>
  <body name="{name}:slide" pos="{-hx} 0 0">
    <inertial pos="0.08 0 0.06" mass="0.4" diaginertia="2e-3 2e-3 2e-3"/>
    <joint name="{name}" type="slide" axis="-1 0 0" range="0 {DRAWER_TRAVEL}" damping="6" frictionloss="0.3"/>
    <geom class="fixture" type="box" size="0.008 {hy - 0.01} {hz - 0.012}" pos="0 0 {hz + 0.004}"
          rgba="0.92 0.92 0.9 1"/>
    <geom type="box" size="{hx - 0.01} {hy - 0.012} 0.004" pos="{hx - 0.01} 0 0.02" rgba="0.85 0.85 0.8 1"/>
    <geom class="fixture" type="box" size="0.006 0.05 0.006" pos="{bx} 0 {bz}" rgba="0.15 0.15 0.15 1"/>
    <geom class="fixture" type="box" size="{-bx / 2 - 0.008} 0.005 0.005" pos="{bx / 2} 0.045 {bz}"
          rgba="0.15 0.15 0.15 1"/>
    <geom class="fixture" type="box" size="{-bx / 2 - 0.008} 0.005 0.005" pos="{bx / 2} -0.045 {bz}"
          rgba="0.15 0.15 0.15 1"/>
  </body>
</body>"""


def button(name: str) -> str:
    """A cap on a sprung slide joint over a grey base, and a lamp that lights once it is pressed."""
    return f"""
<body name="{name}">
  <geom type="cylinder" size="0.035 0.01" pos="0 0 0.01" rgba="0.25 0.25 0.25 1"/>
  <geom name="{name}:lamp" type="sphere" size="0.01" pos="0 0.05 0.01" rgba="0.2 0.2 0.2 1"/>
  <body name="{name}:cap" pos="0 0 0.02">
    <inertial pos="0 0 0.008" mass="0.02" diaginertia="1e-5 1e-5 1e-5"/>
    <joint name="{name}" type="slide" axis="0 0 1" range="{-BUTTON_TRAVEL} 0" stiffness="60" damping="1"
           springref="0.004"/>
    <geom name="{name}:paint" class="fixture" type="cylinder" size="0.026 0.008" pos="0 0 0.008"/>
  </body>
</body>"""


BUTTON_TOP = 0.036   # the cap's top, released (z)


def build(robot: Robot, objects: list[str], image_size: int) -> str:
    """The MJCF of one scene: `objects` are bodies made by the functions above."""
    body, actuators = robot.mjcf()
    cameras = "".join(f'<camera name="{n}" pos="{" ".join(map(str, p))}" xyaxes="{look_at(p, t)}" fovy="{fovy}"/>'
                      for n, (p, t, fovy) in CAMERAS.items())
    return f"""
<mujoco model="dustbench">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual>
    <!-- software GL on CPUs: no shadows, no multisampling, coarse round shapes: ~1 ms a 96x96 frame, not ~5 -->
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6" numquads="1"/>
    <global offwidth="{image_size}" offheight="{image_size}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  {_DEFAULTS}
  <worldbody>
    <light directional="true" pos="0.3 -0.3 1.5" dir="-0.2 0.2 -1" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <geom name="table" class="static" type="plane" size="1.2 1.0 0.02" pos="0.35 0 0" rgba="0.62 0.52 0.42 1"/>
    <geom type="box" size="1.2 0.02 0.5" pos="0.35 1.0 0.5" rgba="0.75 0.78 0.8 1"/>
    <geom type="box" size="0.02 1.0 0.5" pos="1.55 0 0.5" rgba="0.7 0.74 0.78 1"/>
    {cameras}
    {body}
    {"".join(objects)}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
</mujoco>"""


def paint_geoms(model, name: str) -> list[int]:
    """Ids of the geoms of object `name` that take its colour."""
    prefix = f"{name}:paint"
    return [g for g in range(model.ngeom) if (model.geom(g).name or "").startswith(prefix)]


def rgba(colour: str) -> np.ndarray:
    return np.array([*COLOURS[colour], 1.0], np.float32)
