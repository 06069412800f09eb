"""Training: stage-1 data, augmentation, the equivariant (e2cnn) training model, stage-1 and stage-2 training,
metrics, shipping and unshipping of checkpoints, and Table I's success rule.

Builds on the core (it never imports the simulator); the core never imports it: a planning process loads
only :mod:`vbm.policy`'s plain-torch inference (``tests/test_architecture.py`` checks both).
"""
