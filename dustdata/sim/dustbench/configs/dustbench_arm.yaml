# Topic map of DustBench's recorded demonstrations (dustdata.sim.dustbench.record), dustbench_arm:
#   dustdata convert mcap DEMOS/ --config dustdata/sim/dustbench/configs/dustbench_arm.yaml -o OUT
# The state comes from the measured joints and gripper, the action from the commands.
embodiment: dustbench_arm
rate_hz: 10
time: header
instruction: {metadata: episode.instruction}
cameras:
  side: {topic: /cam_side/image_raw}
  wrist: {topic: /cam_wrist/image_raw}
state:
  - {topic: /joint_states, joints: [base_yaw, shoulder, elbow, wrist_pitch, wrist_roll]}
  - {topic: /gripper/state}
action:
  - {topic: /command/joints, joints: [base_yaw, shoulder, elbow, wrist_pitch, wrist_roll], interpolate: hold}
  - {topic: /gripper/command, interpolate: hold}
split: {gap_s: 0.5}
metadata: {source: dustbench, embodiment: dustbench_arm}
