# a small table, 1.2 x 0.6 m
scene:
  table_length: 1.2
  table_width: 0.6
