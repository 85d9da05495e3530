"""Expert demonstrations written as a real rig's files, for dustdata's own converters.

record_demo_mcap   a ROS 2 MCAP (mcap_ros2's CDR writer), converted by `dustdata convert mcap`
                   with configs/<embodiment>.yaml:
                     /cam_side/image_raw, /cam_wrist/image_raw  sensor_msgs/Image rgb8, 30 Hz
                     /joint_states       sensor_msgs/JointState, 100 Hz (the cartesian robot's
                                         joints gantry_x/y/z are the TCP's xyz)
                     /gripper/state      std_msgs/Float64 closure in [0, 1], 100 Hz
                     /command/joints     sensor_msgs/JointState, the commanded joint targets, 10 Hz
                     /gripper/command    std_msgs/Float64 1 close / 0 open, 10 Hz
                   and the metadata record "episode" {instruction, task, embodiment, seed, noise, disturb,
                   calm_grip, success}. With disturb > 0 the robot is pushed off the expert's path (DART)
                   and the command topics still log the expert's commands; with calm_grip no new push
                   lands while the gripper closes or opens.
record_video       the side camera as an MP4 at 30 Hz (cv2.VideoWriter), for `dustdata convert video`
                   with an instructions CSV (the CLI writes one).
record_hand_egodex an EgoDex-style HDF5 + MP4 pair (30 Hz, the "ego" camera) of the simulated hand
                   (hand.py) doing the task, for `dustdata convert egodex`.

Every message's header stamp and log time is the simulation time after START_NS. Control step t
is at t * 100 ms, where a camera frame, a joint state and the command all fall: the converter's
10 Hz clock then takes exactly what the environment observed at step t and the action it took.
The log ends with the last control step (its outcome is not logged), a few steps after success.
Each file is written under a temporary name and renamed when complete.
"""
from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import mujoco
import numpy as np

from dustdata.retarget import fourier
from dustdata.sim.dustbench import hand
from dustdata.sim.dustbench.env import DustBenchEnv, make_env
from dustdata.sim.dustbench.experts import make_expert

START_NS = 1_700_000_000_000_000_000
STATE_HZ, CAMERA_HZ = 100, 30
NOISE = 0.003     # m: the experts' default action noise for demonstrations
TAIL = 3          # control steps recorded after success
SIDE, WRIST = "/cam_side/image_raw", "/cam_wrist/image_raw"
JOINTS, GRIPPER = "/joint_states", "/gripper/state"
COMMAND, GRIPPER_COMMAND = "/command/joints", "/gripper/command"
TOPICS = {SIDE: "sensor_msgs/msg/Image", WRIST: "sensor_msgs/msg/Image", JOINTS: "sensor_msgs/msg/JointState",
          GRIPPER: "std_msgs/msg/Float64", COMMAND: "sensor_msgs/msg/JointState",
          GRIPPER_COMMAND: "std_msgs/msg/Float64"}


@dataclass
class Demo:
    """What a recording holds at the 10 Hz control steps, as the environment saw it."""
    task: str
    embodiment: str
    seed: int
    instruction: str
    success: bool
    states: np.ndarray     # float32 [T, d_s]: the state observed at step t
    actions: np.ndarray    # float32 [T, d_a]: the action taken at step t


def physics_ns(env: DustBenchEnv, k: int) -> int:
    """Log time of physics step k of an episode (integer ns, so control steps fall on whole 100 ms)."""
    per_s = round(1 / env.model.opt.timestep)
    return START_NS + (k * 10**9 + per_s // 2) // per_s


def rollout(env: DustBenchEnv, noise: float, tail: int, on_physics, disturb: float = 0.0,
            calm_grip: bool = False) -> Demo:
    """Run the expert from reset; on_physics(k, action) before every physics step k of the episode, with the
    expert's action (the one recorded); with `disturb` the robot executes the expert's disturbed one (DART)."""
    obs = env.reset(render=False)
    expert = make_expert(env, noise, env.seed, disturb, calm_grip)
    states, actions, stop = [], [], env.horizon
    while env.t < stop:
        action = expert.act(obs)
        states.append(obs["state"])
        actions.append(action)
        base = env.t * env.substeps
        obs, _, info = env.step(expert.executed, render=False,
                                before_physics=lambda i: on_physics(base + i, action))
        if info["success"] and stop == env.horizon:
            stop = min(env.horizon, env.t + tail)
    return Demo(env.task, env.embodiment, env.seed, env.instruction, env.success(),
                np.array(states, np.float32), np.array(actions, np.float32))


def every(env: DustBenchEnv, hz: int) -> int:
    """Physics steps between samples at hz."""
    return round(1 / (hz * env.model.opt.timestep))


def _temporary(path: Path, keep_suffix: bool = False) -> Path:
    """A hidden name beside `path`, which no converter picks up; keep_suffix for writers that choose
    the format by it (OpenCV), else it ends in .tmp (the MCAP converter takes hidden *.mcap too)."""
    return path.with_name(f".{path.stem}.tmp{path.suffix}" if keep_suffix else f".{path.name}.tmp")


# ----------------------------------------------------------------------------------------- MCAP

@functools.cache
def _msgdef(msgtype: str) -> str:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE).generate_msgdef(msgtype, ros_version=2)[0]


def _header(ns: int, frame_id: str) -> dict:
    return {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": frame_id}


def _image(ns: int, frame_id: str, rgb: np.ndarray) -> dict:
    h, w = rgb.shape[:2]
    return {"header": _header(ns, frame_id), "height": h, "width": w, "encoding": "rgb8", "is_bigendian": 0,
            "step": 3 * w, "data": rgb.tobytes()}


def record_demo_mcap(path, task: str, embodiment: str, seed: int, noise: float = NOISE, image_size: int = 96,
                     tail: int = TAIL, disturb: float = 0.0, calm_grip: bool = False) -> Demo:
    """Run the expert and write its demonstration to `path` as a ROS 2 MCAP (see the module docstring). With
    `disturb` (m) the robot is pushed off the expert's path as it acts (experts.py, DART) while /command/joints
    and /gripper/command log what the expert commanded: a teleop rig logging its operator under disturbances;
    `calm_grip` keeps new pushes off the gripper's closing and opening."""
    from mcap_ros2.writer import Writer

    path = Path(path)
    env = make_env(task, embodiment, seed, image_size)
    names = list(env.robot.joints)
    cam_every, state_every = every(env, CAMERA_HZ), every(env, STATE_HZ)
    tmp = _temporary(path)
    try:
        with open(tmp, "wb") as f:
            w = Writer(f)
            schemas = {t: w.register_msgdef(m, _msgdef(m)) for t, m in TOPICS.items()}
            seq = dict.fromkeys(TOPICS, 0)

            def put(topic: str, ns: int, msg: dict) -> None:
                w.write_message(topic, schemas[topic], msg, log_time=ns, publish_time=ns, sequence=seq[topic])
                seq[topic] += 1

            def on_physics(k: int, action: np.ndarray) -> None:
                ns = physics_ns(env, k)
                if k % env.substeps == 0:
                    put(COMMAND, ns, {"header": _header(ns, ""), "name": names, "velocity": [], "effort": [],
                                      "position": action[:-1].astype(np.float64).tolist()})
                    put(GRIPPER_COMMAND, ns, {"data": float(action[-1])})
                if k % state_every == 0:
                    d = env.data
                    put(JOINTS, ns, {"header": _header(ns, ""), "name": names,
                                     "position": d.qpos[env.robot.qadr].tolist(),
                                     "velocity": d.qvel[env.robot.vadr].tolist(),
                                     "effort": d.actuator_force[env.robot.act].tolist()})
                    put(GRIPPER, ns, {"data": env.robot.closure(d)})
                if k % cam_every == 0:
                    mujoco.mj_kinematics(env.model, env.data)
                    put(SIDE, ns, _image(ns, "cam_side_optical_frame", env.render("side")))
                    put(WRIST, ns, _image(ns, "cam_wrist_optical_frame", env.render("wrist")))

            demo = rollout(env, noise, tail, on_physics, disturb, calm_grip)
            w.add_metadata("episode", {"instruction": demo.instruction, "task": task, "embodiment": embodiment,
                                       "seed": str(seed), "noise": str(noise), "disturb": str(disturb),
                                       "calm_grip": str(calm_grip).lower(), "success": str(demo.success).lower()})
            w.finish()
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        env.close()
    return demo


# ---------------------------------------------------------------------------------------- video

def _video_writer(path: Path, size: int):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), CAMERA_HZ, (size, size))
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot write an mp4v video here")
    return writer


def record_video(path, task: str, embodiment: str, seed: int, noise: float = NOISE, image_size: int = 96,
                 tail: int = TAIL) -> Demo:
    """Run the expert and write the side camera at 30 Hz to `path` (.mp4); no state, no action in it."""
    path = Path(path)
    env = make_env(task, embodiment, seed, image_size)
    tmp = _temporary(path, keep_suffix=True)
    writer = _video_writer(tmp, image_size)
    cam_every = every(env, CAMERA_HZ)

    def on_physics(k: int, action) -> None:
        if k % cam_every == 0:
            mujoco.mj_kinematics(env.model, env.data)
            writer.write(np.ascontiguousarray(env.render("side")[..., ::-1]))

    try:
        demo = rollout(env, noise, tail, on_physics)
        writer.release()
        os.replace(tmp, path)
    finally:
        writer.release()
        tmp.unlink(missing_ok=True)
        env.close()
    return demo


# --------------------------------------------------------------------------------------- EgoDex

def record_hand_egodex(path, task: str, seed: int, noise: float = NOISE, image_size: int = 96,
                       tail: int = TAIL) -> Demo:
    """The simulated hand doing `task` (the cartesian expert under it): `path` (.hdf5) and the .mp4
    beside it, one HDF5 row per video frame at 30 Hz, as EgoDex lays them out.

    transforms/camera and transforms/{left,right}<joint> are 4x4 poses in the simulation's world
    frame (z up; EgoDex's ARKit world is y up, which the converter never sees: it reads poses in
    the camera frame, whose axes are ARKit's: x right, y up, looking along -z). Every joint's
    rotation is its hand's. Confidences are 1. The instruction is llm_description (llm_type basic).
    """
    import h5py

    path = Path(path)
    env = make_env(task, "dustbench_cartesian", seed, image_size)
    tmp_video = _temporary(path.with_suffix(".mp4"), keep_suffix=True)
    tmp_h5 = _temporary(path)
    writer = _video_writer(tmp_video, image_size)
    cam_every = every(env, CAMERA_HZ)
    hide_robot = mujoco.MjvOption()
    hide_robot.geomgroup[1] = 0
    cam = env.model.camera("ego").id
    poses = {name: [] for name in ["camera", *(s + p for s in fourier.SIDES for p in fourier.POINTS)]}

    def on_physics(k: int, action) -> None:
        if k % cam_every:
            return
        mujoco.mj_kinematics(env.model, env.data)
        bodies = hand.skeletons(env.robot.tcp(env.data), env.robot.closure(env.data))
        camera = np.eye(4)
        camera[:3, :3], camera[:3, 3] = env.data.cam_xmat[cam].reshape(3, 3), env.data.cam_xpos[cam]
        poses["camera"].append(camera)
        for side, (wrist, points) in bodies.items():
            for j, name in enumerate(fourier.POINTS):
                T = wrist.copy()
                T[:3, 3] = points[j]
                poses[side + name].append(T)

        def draw(scene):
            for _, points in bodies.values():
                hand.draw(scene, points)

        writer.write(np.ascontiguousarray(env.render("ego", hide_robot, draw)[..., ::-1]))

    try:
        demo = rollout(env, noise, tail, on_physics)
        writer.release()
        fovy = np.radians(env.model.cam_fovy[cam])
        focal = image_size / 2 / np.tan(fovy / 2)
        with h5py.File(tmp_h5, "w") as f:
            for name, T in poses.items():
                f.create_dataset(f"transforms/{name}", data=np.array(T, np.float32))
                if name != "camera":
                    f.create_dataset(f"confidences/{name}", data=np.ones(len(T), np.float32))
            f.create_dataset("camera/intrinsic", data=np.array(
                [[focal, 0, image_size / 2], [0, focal, image_size / 2], [0, 0, 1]], np.float32))
            f.attrs["llm_description"] = demo.instruction
            f.attrs["llm_type"] = "basic"
            f.attrs["task"] = task
            f.attrs["seed"] = seed
        os.replace(tmp_video, path.with_suffix(".mp4"))
        os.replace(tmp_h5, path)
    finally:
        writer.release()
        tmp_video.unlink(missing_ok=True)
        tmp_h5.unlink(missing_ok=True)
        env.close()
    return demo
