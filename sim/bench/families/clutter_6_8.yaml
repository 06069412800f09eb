# 6-8 obstacles of the default sizes
scene:
  n_obstacles: [6, 8]
