# the table square to the room, every scene
scene:
  table_yaw_deg: [0.0, 0.0]
