# A small box base (robots/box_iiwa/base.urdf) with a KUKA LBR iiwa 7 arm (pybullet_data's kuka_iiwa/model.urdf).
# Base frame: origin on the floor under the base centre, x forward, y left, z up; metres, radians.
# Rectangles are (cx, cy, hx, hy): centre and half sizes in the base frame.
name: box_iiwa
base:
  urdf: base.urdf
  footprint:
    - [0.0, 0.0, 0.32, 0.23]      # chassis 0.64 x 0.46 m
    - [0.0, 0.0, 0.28, 0.28]      # wheel span (wheels 0.16 m, 0.05 wide, at x +-0.2, y +-0.255)
  inscribed_radius: 0.23          # half the chassis width
  self_box: [0.125, 0.0, 0.495, 0.335]   # base and arm at rest, 5 cm margin: x -0.37..0.62, y +-0.335
  self_margin: 0.15
  check_pad: 0.015
  start_clearance: 0.05
arm:
  urdf: pybullet_data:kuka_iiwa/model.urdf
  mount: [0.06, 0.0, 0.30]        # on the top plate, 0.06 m ahead of the base centre (link 0 stays over the chassis)
  base_link: lbr_iiwa_link_0
  ee_link: lbr_iiwa_link_7
  joints: [lbr_iiwa_joint_1, lbr_iiwa_joint_2, lbr_iiwa_joint_3, lbr_iiwa_joint_4, lbr_iiwa_joint_5,
           lbr_iiwa_joint_6, lbr_iiwa_joint_7]
  lower: [-2.96705972839, -2.09439510239, -2.96705972839, -2.09439510239, -2.96705972839, -2.09439510239, -3.05432619099]
  upper: [2.96705972839, 2.09439510239, 2.96705972839, 2.09439510239, 2.96705972839, 2.09439510239, 3.05432619099]
  rest: [0.0, -0.2, 0.0, -2.0, 0.0, 1.2, 0.0]   # folded over the base
  finger_joints: []
  finger_open: 0.0
  tcp_offset: 0.12                # a gripper's length past link 7's frame (the model has no gripper)
  rest_part: [0.27, 0.0, 0.28, 0.14]   # the arm at rest from above (x -0.01..0.55, y +-0.14)
  max_reach: 1.0
grasp:
  approach: top_down
  ik_pos_tol: 0.01
  ik_orn_tol: 0.10
  ik_refine: 6
  ik_iterations: 60
irm:
  extent: [-0.9, 1.2, -1.05, 1.05]
  res: 0.01
  erode: 2
look:
  base_colour: [210, 70, 70]
  base_links: [base_footprint, chassis]
  wheel_colour: [40, 40, 40]
  wheel_links: [front_left_wheel, front_right_wheel, rear_left_wheel, rear_right_wheel]
  arm_colour: [250, 140, 20]
  top_view: robot_top.npz
models:                           # its own models (robots/box_iiwa/; not part of the robot's hash)
  stage1: stage1_equivariant.pt
  stage2: stage2_gnn.pt
