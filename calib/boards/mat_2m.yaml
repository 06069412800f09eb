# The default board (calib.init.board): a 2 m mat of 5 x 5 squares of 400 mm with 300 mm markers, centred on the
# world origin. A print shop prints it on vinyl from `vbm-calibrate --board calib/boards/mat_2m.yaml --print-board
# mat.png --dpi 50`; a board this size is seen by every camera of a 4 x 4 m room from 2.5-3 m.
squares: [5, 5]
square: 0.4
marker: 0.3
dictionary: DICT_4X4_50
centre: [0.0, 0.0]
yaw: 0.0
