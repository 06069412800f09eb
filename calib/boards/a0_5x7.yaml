# A ChArUco board printed on A0 paper (841 x 1189 mm): 5 x 7 squares of 150 mm, 110 mm markers.
# Print it at 100 % (vbm-calibrate --board calib/boards/a0_5x7.yaml --print-board board.png --dpi 150), glue it
# flat, measure one square: write what you measured in `square` (and scale `marker` by the same factor).
squares: [5, 7]
square: 0.15
marker: 0.11
dictionary: DICT_4X4_50
centre: [0.0, 0.0]   # world x, y (m) of the board's centre on the floor: measure it in the rig's world frame
yaw: 0.0             # deg: the board's x axis (along its 5 squares) from world +x, counter-clockwise
