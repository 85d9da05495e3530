"""The DustBench environment: one task, one embodiment, 10 Hz control, absolute-target actions.

  env = make_env("pick_place_bowl", "dustbench_cartesian", seed=0)
  obs = env.reset()                       # {"images": {"side", "wrist"}, "state", "instruction"}
  obs, done, info = env.step(action)      # one control step: 30 physics steps of 1/300 s
  env.success(), env.horizon, env.task, env.category

A seed fixes the layout, the colours, the target and the robot's start; the same seed gives the
same layout for both embodiments. `reset(seed=...)` re-seeds without recompiling the scene.
`step(action, render=False)` skips the cameras (obs["images"] is then empty); rendering never
changes the physics, so a rollout is the same with and without it.
"""
from __future__ import annotations

import zlib

import mujoco
import numpy as np

from dustdata.sim.dustbench import scene
from dustdata.sim.dustbench.robots import HOME_Z, make_robot
from dustdata.sim.dustbench.tasks import get_task

RATE_HZ = 10
CAMERAS = ("side", "wrist")


class DustBenchEnv:
    def __init__(self, task: str, embodiment: str, seed: int, image_size: int = 96):
        if image_size < 16:
            raise ValueError(f"image_size must be >= 16, got {image_size}")
        self.spec = get_task(task)
        self.robot = make_robot(embodiment)
        self.task, self.category, self.horizon = self.spec.name, self.spec.category, self.spec.horizon
        self.embodiment, self.image_size, self.seed = embodiment, image_size, seed
        self.model = mujoco.MjModel.from_xml_string(scene.build(self.robot, self.spec.objects(), image_size))
        self.data = mujoco.MjData(self.model)
        self.robot.bind(self.model)
        self.substeps = round(1 / (RATE_HZ * self.model.opt.timestep))
        self._adr: dict[str, int] = {}
        self._renderer = None
        self.layout, self.flags, self.instruction, self.t = {}, {}, "", 0

    def qpos_adr(self, joint: str) -> int:
        if joint not in self._adr:
            self._adr[joint] = int(self.model.jnt_qposadr[self.model.joint(joint).id])
        return self._adr[joint]

    def reset(self, seed: int | None = None, render: bool = True) -> dict:
        if seed is not None:
            self.seed = seed
        rng = np.random.default_rng([self.seed, zlib.crc32(self.task.encode())])
        mujoco.mj_resetData(self.model, self.data)
        self.flags = {}
        self.layout = self.spec.sample(rng)
        self.spec.place(self, self.layout)
        home = np.array([0.3, 0.0, HOME_Z]) + rng.uniform(-1, 1, 3) * [0.03, 0.05, 0.03]
        self.robot.home(self.data, home)
        mujoco.mj_forward(self.model, self.data)
        self.instruction = self.spec.instruction(self.layout)
        self.t = 0
        return self.observe(render)

    def apply(self, action) -> None:
        """Set the command held until the next control step."""
        self.robot.apply(self.data, action)

    def advance(self) -> None:
        """One physics step."""
        mujoco.mj_step(self.model, self.data)
        self.spec.watch(self)

    def step(self, action, render: bool = True, before_physics=None) -> tuple[dict, bool, dict]:
        """One control step; before_physics(i) runs before physics step i of it (a recorder's hook)."""
        self.apply(action)
        for i in range(self.substeps):
            if before_physics is not None:
                before_physics(i)
            self.advance()
        self.t += 1
        success = self.success()
        return self.observe(render), success or self.t >= self.horizon, {"success": success, "t": self.t}

    def state(self) -> np.ndarray:
        return self.robot.state(self.data)

    def observe(self, render: bool = True) -> dict:
        images = {}
        if render:
            mujoco.mj_kinematics(self.model, self.data)
            images = {cam: self.render(cam) for cam in CAMERAS}
        return {"images": images, "state": self.state(), "instruction": self.instruction}

    def render(self, camera: str, scene_option: mujoco.MjvOption | None = None, draw=None) -> np.ndarray:
        """uint8 [H, W, 3] from `camera` at the current kinematics; draw(scene) may add geoms."""
        if self._renderer is None:
            try:
                self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
            except mujoco.FatalError as exc:
                raise RuntimeError(f"DustBench cannot make an off-screen GL context ({exc}); set MUJOCO_GL=egl "
                                   "before mujoco is first imported") from None
        self._renderer.update_scene(self.data, camera, scene_option)
        if draw is not None:
            draw(self._renderer.scene)
        return self._renderer.render()

    def success(self) -> bool:
        return bool(self.spec.success(self))

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def make_env(task: str, embodiment: str, seed: int, image_size: int = 96) -> DustBenchEnv:
    return DustBenchEnv(task, embodiment, seed, image_size)
