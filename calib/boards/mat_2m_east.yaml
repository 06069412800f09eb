# The 2 m mat (mat_2m.yaml) laid 1.3 m east of the world origin: in the simulated rig, beside the robot, where
# cam0-cam2 and cam5-cam7 see it. With mat_2m_west.yaml (the same mat moved 2.6 m west) every camera sees the mat
# once or twice: a board session of two placements (README, "A ChArUco board on live cameras").
squares: [5, 5]
square: 0.4
marker: 0.3
dictionary: DICT_4X4_50
centre: [1.3, 0.0]
yaw: 0.0
