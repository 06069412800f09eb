"""Cameras on the network: the device drivers (RealSense, Orbbec) next to their command ``vbm-camera``
(:mod:`.cli`), the zenoh camera link (:mod:`.link`: streams in the official drivers' ROS 2 layout plus the
averaged-view queryable), and the ``cameras`` map source that fuses their views (:mod:`.source`)."""
