# the table turned 45 deg, every scene (issue 27's weak family)
scene:
  table_yaw_deg: [45.0, 45.0]
