"""The simulated RGB-D rig: rendering with depth noise, the cameras on the real cameras' wire, the camera path on
it, and the simulator's map sources (sim-ortho, sim-rig)."""
