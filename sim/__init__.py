"""The pybullet world: scenes, robot, ortho renderer, IRM + oracle, navigation cost, baselines, datagen."""
