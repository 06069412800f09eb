"""The simulated world: scenes, the pybullet world and robot model, the ortho renderer, IRM computation, the
A_valid oracle, navigation on the true state, the baselines, the true-state planner and the episodes driver."""
