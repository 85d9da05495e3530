"""The DustBench tasks: what each scene holds, how a seed lays it out, the instruction, success.

A task's `sample(rng)` draws a layout (colours, positions, the target) as plain values;
`place(env, layout)` puts it into the compiled scene; `success(env)` reads the simulation.
Positions are in the world frame (m), the robot's base at the origin, the table top at z = 0.

  task             category    horizon  success
  pick_place_bowl  pick_place  80       the named cube rests inside the named bowl (of 2), gripper open
  stack_cube       pick_place  80       the named cube rests on the other named one (of 3), gripper open
  open_drawer      open_close  45       the named drawer (of 2, both shut) is out more than 10 cm
  close_drawer     open_close  45       the named drawer (of 2, both may be out) is within 1.5 cm of shut
  push_zone        other       75       the named block's centre is inside the named zone (of 2)
  press_button     other       40       the named button (of 3) was pressed, and no other
"""
from __future__ import annotations

import math

import numpy as np

from dustdata.sim.dustbench import scene

CATEGORIES = ("pick_place", "open_close", "other")
WORKSPACE = ((0.32, 0.60), (-0.22, 0.22))   # x and y range where objects are laid out
RELEASED = 0.3                              # gripper closure below which an object counts as let go


# --------------------------------------------------------------------------- simulation accessors

def free_qpos(env, name: str) -> np.ndarray:
    """[7] position xyz and quaternion wxyz of free body `name` (a view into qpos)."""
    adr = env.qpos_adr(name)
    return env.data.qpos[adr:adr + 7]


def yaw_of(quat_wxyz: np.ndarray) -> float:
    w, x, y, z = quat_wxyz
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def joint_q(env, name: str) -> float:
    return float(env.data.qpos[env.qpos_adr(name)])


def set_joint_q(env, name: str, q: float) -> None:
    env.data.qpos[env.qpos_adr(name)] = q


def put_free(env, name: str, xyz, yaw: float = 0.0) -> None:
    free_qpos(env, name)[:] = [*xyz, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def put_static(env, name: str, xyz) -> None:
    env.model.body_pos[env.model.body(name).id] = xyz


def paint(env, name: str, colour: str) -> None:
    for g in scene.paint_geoms(env.model, name):
        env.model.geom_rgba[g] = scene.rgba(colour)


# --------------------------------------------------------------------------------------- layouts

def spread(rng, n: int, min_dist: float, avoid=(), clear=(0.0, 0.0), box=WORKSPACE) -> np.ndarray:
    """n xy points in `box`, drawn one by one: pairwise >= min_dist apart, and each outside the
    rectangle of half sizes `clear` around every point of `avoid`."""
    (x0, x1), (y0, y1) = box
    avoid = np.asarray(avoid, np.float64).reshape(-1, 2)
    for _ in range(100):
        pts: list[np.ndarray] = []
        for _ in range(50 * n):
            p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if all(np.linalg.norm(p - q) >= min_dist for q in pts) and \
                    not np.any(np.all(np.abs(avoid - p) < clear, axis=1)):
                pts.append(p)
                if len(pts) == n:
                    return np.array(pts)
    raise RuntimeError(f"no layout of {n} points {min_dist} m apart found in {box}")


def colours(rng, n: int) -> list[str]:
    return [str(c) for c in rng.choice(list(scene.COLOURS), n, replace=False)]


class Task:
    """What every task gives: name, category, horizon (control steps at 10 Hz), template, and

    objects() -> the MJCF bodies of its scene; sample(rng) -> a layout (plain values, with the
    template's "words"); place(env, layout) puts the layout into the scene; success(env) -> bool.
    """
    name: str
    category: str
    horizon: int
    template: str

    def instruction(self, layout: dict) -> str:
        return self.template.format(**layout["words"])

    def watch(self, env) -> None:
        """Called after every physics step, to latch what only a moment shows (a press)."""


# ------------------------------------------------------------------------------------ pick_place

class PickPlaceBowl(Task):
    name, category, horizon = "pick_place_bowl", "pick_place", 80
    template = "pick the {cube} cube and place it in the {bowl} bowl"
    cubes, bowls = 3, 2

    def objects(self):
        return [scene.cube(f"cube{i}") for i in range(self.cubes)] + [scene.tray(f"bowl{i}") for i in range(self.bowls)]

    def sample(self, rng):
        bowls = spread(rng, self.bowls, 0.2, box=((0.36, 0.56), (-0.18, 0.18)))
        # the open fingers reach 5.5 cm to either side of a cube (y) and 1.2 cm along x: clear of the walls
        cubes = spread(rng, self.cubes, 0.09, avoid=bowls, clear=(0.11, 0.135))
        cc, bc = colours(rng, self.cubes), colours(rng, self.bowls)
        target, bowl = int(rng.integers(self.cubes)), int(rng.integers(self.bowls))
        return {"cubes": cubes.tolist(), "cube_yaw": rng.uniform(-0.4, 0.4, self.cubes).tolist(),
                "bowls": bowls.tolist(), "cube_colours": cc, "bowl_colours": bc,
                "target": target, "bowl": bowl, "words": {"cube": cc[target], "bowl": bc[bowl]}}

    def place(self, env, layout):
        for i, (xy, yaw, c) in enumerate(zip(layout["cubes"], layout["cube_yaw"], layout["cube_colours"])):
            put_free(env, f"cube{i}", (*xy, scene.CUBE_HALF), yaw)
            paint(env, f"cube{i}", c)
        for i, (xy, c) in enumerate(zip(layout["bowls"], layout["bowl_colours"])):
            put_static(env, f"bowl{i}", (*xy, 0.0))
            paint(env, f"bowl{i}", c)

    def success(self, env):
        cube = free_qpos(env, f"cube{env.layout['target']}")[:3]
        bowl = np.asarray(env.layout["bowls"][env.layout["bowl"]])
        inside = np.all(np.abs(cube[:2] - bowl) < scene.TRAY_INNER - 0.005)
        return bool(inside and cube[2] < scene.CUBE_HALF + 0.015 and env.robot.closure(env.data) < RELEASED)


class StackCube(Task):
    name, category, horizon = "stack_cube", "pick_place", 80
    template = "stack the {top} cube on the {bottom} cube"
    cubes = 3

    def objects(self):
        return [scene.cube(f"cube{i}") for i in range(self.cubes)]

    def sample(self, rng):
        cubes = spread(rng, self.cubes, 0.1)
        cc = colours(rng, self.cubes)
        top, bottom = (int(i) for i in rng.choice(self.cubes, 2, replace=False))
        return {"cubes": cubes.tolist(), "cube_yaw": rng.uniform(-0.4, 0.4, self.cubes).tolist(),
                "cube_colours": cc, "target": top, "bottom": bottom,
                "words": {"top": cc[top], "bottom": cc[bottom]}}

    def place(self, env, layout):
        for i, (xy, yaw, c) in enumerate(zip(layout["cubes"], layout["cube_yaw"], layout["cube_colours"])):
            put_free(env, f"cube{i}", (*xy, scene.CUBE_HALF), yaw)
            paint(env, f"cube{i}", c)

    def success(self, env):
        top = free_qpos(env, f"cube{env.layout['target']}")[:3]
        bottom = free_qpos(env, f"cube{env.layout['bottom']}")[:3]
        on = np.linalg.norm(top[:2] - bottom[:2]) < 0.02 and abs(top[2] - bottom[2] - 2 * scene.CUBE_HALF) < 0.008
        return bool(on and bottom[2] < scene.CUBE_HALF + 0.005 and env.robot.closure(env.data) < RELEASED)


# ------------------------------------------------------------------------------------ open_close

class Drawer(Task):
    """Two cabinets side by side; open (or close) the one of the named colour."""
    category, horizon = "open_close", 45
    OPEN, CLOSED = 0.10, 0.015   # success thresholds on the slide joint (m)

    def __init__(self, opening: bool):
        self.opening = opening
        self.name = "open_drawer" if opening else "close_drawer"
        self.template = ("open" if opening else "close") + " the {drawer} drawer"

    def objects(self):
        return [scene.drawer("drawer0"), scene.drawer("drawer1")]

    def sample(self, rng):
        x, y = rng.uniform(0.56, 0.62), rng.uniform(-0.06, 0.06)
        target = int(rng.integers(2))
        q = rng.uniform(0.0, 0.02, 2) if self.opening else rng.uniform(0.0, 0.14, 2)
        if not self.opening:
            q[target] = rng.uniform(0.10, 0.14)
        dc = colours(rng, 2)
        return {"cabinets": [[x, y - 0.1], [x, y + 0.1]], "q": q.tolist(), "colours": dc, "target": target,
                "words": {"drawer": dc[target]}}

    def place(self, env, layout):
        for i, (xy, q, c) in enumerate(zip(layout["cabinets"], layout["q"], layout["colours"])):
            put_static(env, f"drawer{i}", (*xy, 0.0))
            set_joint_q(env, f"drawer{i}", q)
            paint(env, f"drawer{i}", c)

    def success(self, env):
        q = joint_q(env, f"drawer{env.layout['target']}")
        return q > self.OPEN if self.opening else q < self.CLOSED


# ----------------------------------------------------------------------------------------- other

class PushZone(Task):
    name, category, horizon = "push_zone", "other", 75
    template = "push the {block} block into the {zone} zone"

    def objects(self):
        return [scene.cube(f"block{i}", scene.BLOCK_HALF, 0.1) for i in range(2)] + [scene.zone(f"zone{i}")
                                                                                      for i in range(2)]

    def sample(self, rng):
        (x0, x1), (y0, y1) = WORKSPACE
        for _ in range(1000):
            zones = spread(rng, 2, 0.2, box=((0.36, 0.58), (-0.2, 0.2)))
            angle, dist = rng.uniform(-math.pi, math.pi), rng.uniform(0.12, 0.18)
            block = zones[0] + dist * np.array([math.cos(angle), math.sin(angle)])
            behind = block + 0.08 * (block - zones[0]) / dist   # where the pusher starts
            if not (x0 - 0.04 <= block[0] <= x1 + 0.02 and y0 <= block[1] <= y1 and behind[0] > 0.22
                    and abs(behind[1]) < 0.3 and np.linalg.norm(block - zones[1]) > 0.13):
                continue
            other = spread(rng, 1, 0.0, avoid=[zones[0], zones[1], block, behind, _mid(block, zones[0])],
                           clear=(0.11, 0.11))[0]
            break
        else:
            raise RuntimeError("no push_zone layout found")
        bc, zc = colours(rng, 2), colours(rng, 2)
        return {"blocks": [block.tolist(), other.tolist()], "block_yaw": rng.uniform(-0.4, 0.4, 2).tolist(),
                "zones": zones.tolist(), "block_colours": bc, "zone_colours": zc, "target": 0, "zone": 0,
                "words": {"block": bc[0], "zone": zc[0]}}

    def place(self, env, layout):
        for i in range(2):
            put_free(env, f"block{i}", (*layout["blocks"][i], scene.BLOCK_HALF), layout["block_yaw"][i])
            paint(env, f"block{i}", layout["block_colours"][i])
            put_static(env, f"zone{i}", (*layout["zones"][i], 0.0))
            paint(env, f"zone{i}", layout["zone_colours"][i])

    def success(self, env):
        block = free_qpos(env, "block0")[:2]
        return bool(np.all(np.abs(block - np.asarray(env.layout["zones"][0])) < scene.ZONE_HALF))


def _mid(a, b):
    return (np.asarray(a) + np.asarray(b)) / 2


class PressButton(Task):
    name, category, horizon = "press_button", "other", 40
    template = "press the {button} button"
    buttons = 3
    PRESSED = -0.007   # the cap's slide joint below this counts as a press
    LAMP_ON = np.array([1.0, 1.0, 0.6, 1.0], np.float32)
    LAMP_OFF = np.array([0.2, 0.2, 0.2, 1.0], np.float32)

    def objects(self):
        return [scene.button(f"button{i}") for i in range(self.buttons)]

    def sample(self, rng):
        pts = spread(rng, self.buttons, 0.13)
        bc = colours(rng, self.buttons)
        target = int(rng.integers(self.buttons))
        return {"buttons": pts.tolist(), "colours": bc, "target": target, "words": {"button": bc[target]}}

    def place(self, env, layout):
        env.flags["pressed"] = [False] * self.buttons
        for i, (xy, c) in enumerate(zip(layout["buttons"], layout["colours"])):
            put_static(env, f"button{i}", (*xy, 0.0))
            paint(env, f"button{i}", c)
            env.model.geom_rgba[env.model.geom(f"button{i}:lamp").id] = self.LAMP_OFF

    def watch(self, env):
        for i in range(self.buttons):
            if not env.flags["pressed"][i] and joint_q(env, f"button{i}") < self.PRESSED:
                env.flags["pressed"][i] = True
                env.model.geom_rgba[env.model.geom(f"button{i}:lamp").id] = self.LAMP_ON

    def success(self, env):
        pressed = env.flags["pressed"]
        return bool(pressed[env.layout["target"]] and sum(pressed) == 1)


TASK_LIST = (PickPlaceBowl(), StackCube(), Drawer(opening=True), Drawer(opening=False), PushZone(), PressButton())
TASKS = {t.name: t.category for t in TASK_LIST}
BY_NAME = {t.name: t for t in TASK_LIST}


def get_task(name: str) -> Task:
    if name not in BY_NAME:
        raise ValueError(f"unknown DustBench task {name!r}; have {', '.join(BY_NAME)}")
    return BY_NAME[name]
