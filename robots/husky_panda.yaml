# Clearpath Husky base with a Franka Panda arm (both from pybullet_data): the shipped preset.
# Base frame: origin on the floor under the base centre, x forward, y left, z up; metres, radians.
# Rectangles are (cx, cy, hx, hy): centre and half sizes in the base frame.
name: husky_panda
base:
  urdf: pybullet_data:husky/husky.urdf
  footprint:                      # from the collision model: chassis 1.010 x 0.572 m plus the wheels (0.874 x 0.692)
    - [0.0, 0.0, 0.505, 0.286]    # chassis
    - [0.0, 0.0, 0.437, 0.346]    # wheel span
  inscribed_radius: 0.286         # half the chassis width
  # the robot as the ortho map shows it (base, wheels, arm at rest) with 5 cm margin: x in [-0.55, 0.76],
  # y in [-0.39, 0.39] (measured on rendered maps: x -0.504..0.71, y +-0.344)
  self_box: [0.105, 0.0, 0.655, 0.39]
  self_margin: 0.15
  check_pad: 0.015
  start_clearance: 0.05
arm:
  urdf: pybullet_data:franka_panda/panda.urdf
  mount: [0.25, 0.0, 0.405]       # on the top plate, 0.25 m ahead of the base centre
  base_link: panda_link0
  ee_link: panda_grasptarget
  joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  lower: [-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671]
  upper: [2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671]
  rest: [0.0, -0.5, 0.0, -2.2, 0.0, 1.9, 0.785]
  finger_joints: [panda_finger_joint1, panda_finger_joint2]
  finger_open: 0.04
  tcp_offset: 0.0                 # panda_grasptarget is the grasp point
  rest_part: [0.391, 0.0, 0.372, 0.134]
  max_reach: 1.05
grasp:
  approach: top_down
  ik_pos_tol: 0.01
  ik_orn_tol: 0.10
  ik_refine: 6
  ik_iterations: 60
irm:
  extent: [-0.9, 1.4, -1.2, 1.2]
  res: 0.01
  erode: 2
look:
  base_colour: [230, 180, 30]
  base_links: [base_footprint, base_link]
  wheel_colour: [40, 40, 40]
  wheel_links: [front_left_wheel_link, front_right_wheel_link, rear_left_wheel_link, rear_right_wheel_link]
  arm_colour: [235, 235, 235]
  top_view: robot_top.npz
