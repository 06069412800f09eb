"""ROS 2 robots running Nav2, behind zenoh-bridge-ros2dds: the adapter ``vbm-nav2`` and a stand-in server."""
