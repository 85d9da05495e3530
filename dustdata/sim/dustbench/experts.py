"""Scripted experts: one closed-loop plan per task, with noise, for both embodiments.

  expert = make_expert(env, noise=0.003, seed=0)
  action = expert.act(obs)

A plan is a generator over control steps. It moves a carrot (the commanded TCP) toward waypoints
it recomputes from the simulation every step (object poses are privileged knowledge), at a
speed drawn per episode; the action is the carrot plus Gaussian noise of std `noise` metres per
axis, turned into the embodiment's action (the arm's through its closed-form IK). Plans check
their own progress and retry a grasp, a hook or a push that went wrong. When a plan is done the
expert holds its last command.

With `disturb` > 0 (DART, Laskey et al. 2017: demonstrations that show recoveries) the robot executes
`expert.executed` instead of the action `act` returns: the TCP target pushed off by a disturbance
that, each control step with probability DISTURB_P, receives a kick of std `disturb` metres in x and
y (half that in z) and otherwise decays by DISTURB_DECAY. The TCP then wanders up to a few cm off the
expert's path, and the action recorded is still the expert's own, toward where the task is, from a
state it did not choose: what a policy that drifted must do. The expert, closed-loop, plans from
wherever the TCP is. The disturbances draw from their own stream: the plan's noise is the same with
or without them. With `calm_grip` no new kick lands while the gripper closes or opens (the plan's grip
waits; the kicks already given decay as before), so the grasps and releases are the expert's own while
the approach and the transport still show recoveries; the stream draws the same numbers either way.
"""
from __future__ import annotations

import math
import zlib

import numpy as np

from dustdata.sim.dustbench import scene
from dustdata.sim.dustbench.env import RATE_HZ
from dustdata.sim.dustbench.tasks import free_qpos, joint_q, yaw_of

SAFE_Z = 0.15       # TCP height for moves over the table
YAW_STEP = 0.3      # rad per control step the hand may turn
DISTURB_P = 0.15    # chance per control step of a new kick to the executed target (disturb > 0)
DISTURB_DECAY = 0.7 # what is left of the disturbance one control step later


class Expert:
    def __init__(self, env, noise: float = 0.003, seed: int = 0, disturb: float = 0.0, calm_grip: bool = False):
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}")
        if disturb < 0:
            raise ValueError(f"disturb must be >= 0, got {disturb}")
        self.env, self.noise, self.disturb, self.calm_grip = env, noise, disturb, calm_grip
        self.gripping = False      # in a grip wait: the gripper closing or opening
        self.rng = np.random.default_rng([seed, zlib.crc32(env.task.encode()), 1])
        self._kicks = np.random.default_rng([seed, zlib.crc32(env.task.encode()), 2])
        self.offset = np.zeros(3)  # the disturbance of the executed TCP target, m
        self.executed = None       # the action the robot should execute: act's, pushed by the disturbance
        self.speed = self.rng.uniform(0.2, 0.3) / RATE_HZ     # m per control step
        self.cmd = None            # the carrot starts where the TCP is at the first act (after reset)
        self.yaw, self.yaw_cmd, self.close = 0.0, 0.0, False
        self._plan = PLANS[env.task](self)

    def act(self, obs=None) -> np.ndarray:
        if self.cmd is None:
            self.cmd = self.tcp()
        next(self._plan, None)
        noisy = self.cmd + self.rng.normal(0.0, self.noise, 3)
        action = self.env.robot.action(noisy, self.yaw_cmd, self.close)
        self.executed = action
        if self.disturb > 0:
            self.offset *= DISTURB_DECAY
            if self._kicks.random() < DISTURB_P:
                kick = self._kicks.normal(0.0, self.disturb, 3) * [1.0, 1.0, 0.5]
                if not (self.calm_grip and self.gripping):
                    self.offset += kick
            self.executed = self.env.robot.action(noisy + self.offset, self.yaw_cmd, self.close)
        return action

    # ------------------------------------------------------------------------------- primitives

    def tcp(self) -> np.ndarray:
        return self.env.robot.tcp(self.env.data)

    def go(self, target, tol: float = 0.008, speed: float | None = None, max_steps: int = 40, until=None):
        """Move the carrot to `target` (xyz, or a callable giving it each step) until the TCP is within
        `tol` (plus the noise, which the TCP follows), `until()` holds, or max_steps have passed."""
        speed = speed or self.speed
        for _ in range(max_steps):
            goal = np.asarray(target() if callable(target) else target, np.float64)
            step = goal - self.cmd
            dist = np.linalg.norm(step)
            self.cmd = goal.copy() if dist <= speed else self.cmd + step * (speed / dist)
            self.yaw_cmd += float(np.clip(self.yaw - self.yaw_cmd, -YAW_STEP, YAW_STEP))
            yield
            if until is not None and until():
                return
            if until is None and dist <= speed and np.linalg.norm(self.tcp() - goal) < tol + self.noise:
                return

    def wait(self, steps: int):
        for _ in range(steps):
            yield

    def grip(self, close: bool, steps: int = 4):
        self.close, self.gripping = close, True
        yield from self.wait(steps)
        self.gripping = False

    def above(self, xy, z: float = SAFE_Z):
        return lambda: np.array([*np.asarray(xy() if callable(xy) else xy)[:2], z])

    # ----------------------------------------------------------------------------- shared moves

    def pick(self, body: str, attempts: int = 3):
        """Grasp free body `body` and lift it; True when it is held."""
        for _ in range(attempts):
            pose = free_qpos(self.env, body)
            self.yaw = (yaw_of(pose[3:]) + math.pi / 4) % (math.pi / 2) - math.pi / 4   # the nearest face pair
            self.close = False
            yield from self.go(self.above(lambda: free_qpos(self.env, body), 0.1), tol=0.015)
            grasp_z = scene.CUBE_HALF + self.rng.uniform(-0.003, 0.004)
            yield from self.go(lambda: np.array([*free_qpos(self.env, body)[:2], grasp_z]), tol=0.006)
            yield from self.grip(True)
            yield from self.go(self.above(self.tcp(), SAFE_Z), tol=0.02)
            if self.holding(body):
                return True
            yield from self.grip(False, 2)
        return False

    def holding(self, body: str) -> bool:
        return held(self.env, body)

    def place(self, body: str, target_xyz):
        """Carry a held `body` so that its centre lands at target_xyz() (corrected for where it sits in
        the grasp), let go and back off."""
        def tcp_for(z_above: float):
            offset = free_qpos(self.env, body)[:3] - self.tcp()
            goal = np.asarray(target_xyz(), np.float64) - offset
            return goal + [0.0, 0.0, z_above]
        yield from self.go(lambda: np.array([*tcp_for(0)[:2], SAFE_Z]), tol=0.01)
        yield from self.go(lambda: tcp_for(0.0), tol=0.006)
        yield from self.grip(False, 3)
        yield from self.go(self.above(self.tcp(), SAFE_Z), tol=0.02)


def held(env, body: str) -> bool:
    """Free body `body` is held: lifted above 6 cm, within 3 cm (xy) of the TCP."""
    pos = free_qpos(env, body)[:3]
    return bool(pos[2] > 0.06 and np.linalg.norm(pos[:2] - env.robot.tcp(env.data)[:2]) < 0.03)


# -------------------------------------------------------------------------------------- plans

def pick_place_bowl(e: Expert):
    env = e.env
    cube = f"cube{env.layout['target']}"
    bowl = np.asarray(env.layout["bowls"][env.layout["bowl"]])
    while not env.success():
        if (yield from e.pick(cube)):
            yield from e.place(cube, lambda: np.array([*bowl, scene.CUBE_HALF + 0.012]))


def stack_cube(e: Expert):
    env = e.env
    top, bottom = f"cube{env.layout['target']}", f"cube{env.layout['bottom']}"
    while not env.success():
        if (yield from e.pick(top)):
            yield from e.place(top, lambda: free_qpos(env, bottom)[:3] + [0.0, 0.0, 2 * scene.CUBE_HALF + 0.004])


def _front_x(env, i: int) -> float:
    """x of drawer i's front plane now."""
    return env.layout["cabinets"][i][0] - scene.DRAWER_HALF[0] - joint_q(env, f"drawer{i}")


def open_drawer(e: Expert):
    env = e.env
    i = env.layout["target"]
    y = env.layout["cabinets"][i][1]
    e.close = True

    def hook():   # behind the bar, wherever the drawer is now
        return np.array([_front_x(env, i) + scene.DRAWER_GAP_X, y, 0.06])

    while not env.success():
        yield from e.go(e.above(hook, 0.17), tol=0.01)
        yield from e.go(hook, tol=0.008, max_steps=15)
        if e.tcp()[2] > 0.08:   # came down on the bar: up and again
            continue
        pulled = env.layout["cabinets"][i][0] - scene.DRAWER_HALF[0] - 0.13 + scene.DRAWER_GAP_X
        yield from e.go([pulled, y, 0.06], speed=0.015, max_steps=30, until=env.success)
        yield from e.wait(2)
        yield from e.go(e.above(e.tcp(), 0.17), tol=0.02)


def close_drawer(e: Expert):
    env = e.env
    i = env.layout["target"]
    y = env.layout["cabinets"][i][1]
    bar_face = scene.DRAWER_BAR[0] - 0.006          # the bar's face toward the robot, from the front plane
    e.close = True

    def start():   # 3.5 cm in front of the bar
        return np.array([_front_x(env, i) + bar_face - 0.035, y, 0.06])

    while not env.success():
        yield from e.go(e.above(start, 0.17), tol=0.01)
        yield from e.go(start, tol=0.008, max_steps=15)
        shut = env.layout["cabinets"][i][0] - scene.DRAWER_HALF[0] + bar_face - 0.012 + 0.008
        yield from e.go([shut, y, 0.06], speed=0.02, max_steps=30, until=env.success)
        yield from e.go(e.tcp() - [0.03, 0.0, 0.0], tol=0.01, max_steps=5)
        yield from e.go(e.above(e.tcp(), 0.17), tol=0.02)


def push_zone(e: Expert):
    env = e.env
    goal = np.asarray(env.layout["zones"][0])
    reach = scene.BLOCK_HALF + 0.014    # block centre to the pusher's centre at contact
    e.close = True
    while not env.success():
        block = free_qpos(env, "block0")[:2].copy()
        u = (goal - block) / max(np.linalg.norm(goal - block), 1e-6)
        start = np.array([*(block - u * (reach + 0.03)), 0.025])
        yield from e.go(e.above(start, 0.1), tol=0.01)
        yield from e.go(start, tol=0.008, max_steps=15)
        for _ in range(40):
            block = free_qpos(env, "block0")[:2]
            to_goal = goal - block
            if np.linalg.norm(to_goal) < 0.012:
                break
            u = to_goal / np.linalg.norm(to_goal)
            tcp = e.tcp()[:2]
            side = (tcp - block) - np.dot(tcp - block, u) * u   # off the line through block and goal
            if np.linalg.norm(side) > 0.018 or np.dot(tcp - block, u) > 0:
                break                                          # lost it: come round again
            contact = block - u * reach
            yield from e.go(np.array([*(contact + u * 0.03), 0.025]), speed=0.012, max_steps=1)
        yield from e.go(e.above(e.tcp(), 0.1), tol=0.02)


def press_button(e: Expert):
    env = e.env
    xy = np.asarray(env.layout["buttons"][env.layout["target"]])
    e.close = True
    while not env.success():
        yield from e.go(e.above(xy, 0.1), tol=0.008)
        yield from e.go([*xy, scene.BUTTON_TOP + 0.015 - 0.011], tol=0.006, max_steps=10, until=env.success)
        yield from e.wait(1)
        yield from e.go(e.above(xy, 0.1), tol=0.02)


PLANS = {"pick_place_bowl": pick_place_bowl, "stack_cube": stack_cube, "open_drawer": open_drawer,
         "close_drawer": close_drawer, "push_zone": push_zone, "press_button": press_button}


def make_expert(env, noise: float = 0.003, seed: int = 0, disturb: float = 0.0, calm_grip: bool = False) -> Expert:
    return Expert(env, noise, seed, disturb, calm_grip)
