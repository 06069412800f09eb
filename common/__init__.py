"""The bottom layer: generic pieces every package may import.

The workspace grid (:mod:`.workspace`), 2-D geometry (:mod:`.geometry`), the config tree (:mod:`.config`), the
registry of pluggable stages (:mod:`.registry`), the zenoh key layout (:mod:`.keys`), ROS 2 wire formats in
CDR (:mod:`.rosmsg`), the camera contract (:mod:`.camera`), timing statistics (:mod:`.stats`) and the
command-line helpers (:mod:`.cli`). It imports no other package of the project.
"""
