# The 2 m mat (mat_2m.yaml) laid 1.3 m west of the world origin: the second placement after mat_2m_east.yaml
# (in the simulated rig cam1-cam6 see it here, cam3 and cam4 only here).
squares: [5, 5]
square: 0.4
marker: 0.3
dictionary: DICT_4X4_50
centre: [-1.3, 0.0]
yaw: 0.0
