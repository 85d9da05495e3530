"""DustBench: a small MuJoCo tabletop benchmark (six tasks, two embodiments) for closed-loop evaluation.

  from dustdata.sim.dustbench import TASKS, CATEGORIES, make_env, make_expert
  env = make_env("open_drawer", "dustbench_arm", seed=3)
  obs = env.reset()
  expert = make_expert(env, noise=0.003, seed=3)
  while True:
      obs, done, info = env.step(expert.act(obs))
      if done:
          break

Recording demonstrations as ROS 2 MCAP, action-free MP4 and EgoDex-style hand recordings:
`python -m dustdata.sim.dustbench record --help`.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")   # before mujoco is first imported: render without a display

from dustdata.sim.dustbench.env import CAMERAS, RATE_HZ, DustBenchEnv, make_env
from dustdata.sim.dustbench.experts import make_expert
from dustdata.sim.dustbench.robots import ROBOTS
from dustdata.sim.dustbench.tasks import CATEGORIES, TASKS

EMBODIMENTS = tuple(ROBOTS)

__all__ = ["CAMERAS", "CATEGORIES", "EMBODIMENTS", "RATE_HZ", "TASKS", "DustBenchEnv", "make_env", "make_expert"]
