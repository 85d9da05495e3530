# Topic map of DustBench's recorded demonstrations (dustdata.sim.dustbench.record), dustbench_cartesian:
#   dustdata convert mcap DEMOS/ --config dustdata/sim/dustbench/configs/dustbench_cartesian.yaml -o OUT
# The state comes from the measured joints and gripper, the action from the commands.
embodiment: dustbench_cartesian
rate_hz: 10
time: header
instruction: {metadata: episode.instruction}
cameras:
  side: {topic: /cam_side/image_raw}
  wrist: {topic: /cam_wrist/image_raw}
state:
  - {topic: /joint_states, joints: [gantry_x, gantry_y, gantry_z]}
  - {topic: /gripper/state}
action:
  - {topic: /command/joints, joints: [gantry_x, gantry_y, gantry_z], interpolate: hold}
  - {topic: /gripper/command, interpolate: hold}
split: {gap_s: 0.5}
metadata: {source: dustbench, embodiment: dustbench_cartesian}
