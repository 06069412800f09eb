"""Training data from the simulator: datagen scenes, stage-2 episodes, and ``vbm-train``."""
