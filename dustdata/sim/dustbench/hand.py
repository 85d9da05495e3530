"""A simulated human hand for EgoDex-style recordings: the ARKit skeleton, posed on the gripper.

The gripper does the physics (hidden in the render); a right hand is drawn over it: palm down,
fingers forward and 30 deg down, its fingertips' pinch point on the TCP, the fingers curling
with the gripper's closure. The skeleton is the hand model of dustdata.retarget.fourier (the
one its retargeting inverts), so a recording retargets to known Fourier joint values. The left
hand rests flat on the table at the robot's left.
"""
from __future__ import annotations

import mujoco
import numpy as np

from dustdata.retarget import fourier

SKIN = np.array([0.93, 0.75, 0.62, 1.0], np.float32)
_TILT = np.radians(30)
# Hand frames in the world, columns (r, y, a) as fourier.skeleton lays them out: a along the
# fingers, r toward the thumb, the palm normal n = -y (right hand) / +y (left) pointing down.
RIGHT_R = np.array([[0.0, np.sin(_TILT), np.cos(_TILT)],
                    [1.0, 0.0, 0.0],
                    [0.0, np.cos(_TILT), -np.sin(_TILT)]])
LEFT_R = np.array([[0.0, 0.0, 1.0],       # fingers along +x, thumb toward -y, palm normal (+y local) down
                   [-1.0, 0.0, 0.0],
                   [0.0, -1.0, 0.0]])
LEFT_WRIST = np.array([0.12, 0.32, 0.035])


def _bones() -> list[tuple[str, str]]:
    """The point pairs drawn as capsules: thumb and finger chains from the wrist, rows across the palm."""
    chains = [["Hand", *(f"Thumb{p}" for p in fourier.THUMB_PARTS)]]
    chains += [["Hand", *(f"{f}Finger{p}" for p in fourier.FINGER_PARTS)] for f in fourier.FINGERS]
    chains += [[f"{f}Finger{part}" for f in fourier.FINGERS] for part in ("Metacarpal", "Knuckle")]
    return [(a, b) for chain in chains for a, b in zip(chain[:-1], chain[1:])]


BONES = _bones()
_AT = {n: i for i, n in enumerate(fourier.POINTS)}


def pose_of(c: float) -> tuple[np.ndarray, np.ndarray]:
    """(finger flexion [1, 4, 3], thumb (yaw, pitch) [1, 2]) of a hand closed by c in [0, 1]."""
    mcp = 0.15 + 1.0 * c
    flexion = np.tile([mcp, fourier.MIMIC * mcp, 0.5 * mcp], (1, 4, 1))
    thumb = np.array([[-0.9 - 0.6 * c, 0.3 + 0.5 * c]])   # opposed to the fingers, more so when closed
    return flexion, thumb


def skeletons(tcp: np.ndarray, closure: float) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """side -> (wrist pose [4, 4], 25 joint positions [25, 3]) in the world frame."""
    out = {}
    local = fourier.skeleton(*pose_of(closure), "right")[0]
    pinch = (local[_AT["ThumbTip"]] + local[_AT["IndexFingerTip"]]) / 2
    wrist = tcp - RIGHT_R @ pinch
    out["right"] = (_pose(RIGHT_R, wrist), wrist + local @ RIGHT_R.T)
    local = fourier.skeleton(*pose_of(0.25), "left")[0]   # relaxed
    out["left"] = (_pose(LEFT_R, LEFT_WRIST), LEFT_WRIST + local @ LEFT_R.T)
    return out


def _pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def draw(scene, points: np.ndarray, width: float = 0.009) -> None:
    """Add one hand to an MjvScene: a capsule per bone."""
    for a, b in BONES:
        if scene.ngeom >= scene.maxgeom:
            return
        g = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).ravel(), SKIN)
        mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, width, points[_AT[a]], points[_AT[b]])
        scene.ngeom += 1
