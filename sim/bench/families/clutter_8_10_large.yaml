# 8-10 obstacles of 0.4-0.6 m
scene:
  n_obstacles: [8, 10]
  obstacle_size: [0.4, 0.6]
