<?xml version="1.0"?>
<!-- A small box base (0.64 x 0.46 m chassis, top plate at 0.30 m, four 0.16 m wheels) for the box_iiwa robot.
     Base frame: origin on the floor under the chassis centre, x forward, y left, z up; metres. -->
<robot name="box_base">
  <link name="base_footprint"/>
  <link name="chassis">
    <inertial><mass value="40"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
    <visual><geometry><box size="0.64 0.46 0.22"/></geometry></visual>
    <collision><geometry><box size="0.64 0.46 0.22"/></geometry></collision>
  </link>
  <joint name="chassis_joint" type="fixed">
    <parent link="base_footprint"/><child link="chassis"/><origin xyz="0 0 0.19" rpy="0 0 0"/>
  </joint>
  <link name="front_left_wheel">
    <inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><geometry><cylinder radius="0.08" length="0.05"/></geometry></visual>
    <collision><geometry><cylinder radius="0.08" length="0.05"/></geometry></collision>
  </link>
  <joint name="front_left_wheel_joint" type="fixed">
    <parent link="base_footprint"/><child link="front_left_wheel"/><origin xyz="0.2 0.255 0.08" rpy="1.5708 0 0"/>
  </joint>
  <link name="front_right_wheel">
    <inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><geometry><cylinder radius="0.08" length="0.05"/></geometry></visual>
    <collision><geometry><cylinder radius="0.08" length="0.05"/></geometry></collision>
  </link>
  <joint name="front_right_wheel_joint" type="fixed">
    <parent link="base_footprint"/><child link="front_right_wheel"/><origin xyz="0.2 -0.255 0.08" rpy="1.5708 0 0"/>
  </joint>
  <link name="rear_left_wheel">
    <inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><geometry><cylinder radius="0.08" length="0.05"/></geometry></visual>
    <collision><geometry><cylinder radius="0.08" length="0.05"/></geometry></collision>
  </link>
  <joint name="rear_left_wheel_joint" type="fixed">
    <parent link="base_footprint"/><child link="rear_left_wheel"/><origin xyz="-0.2 0.255 0.08" rpy="1.5708 0 0"/>
  </joint>
  <link name="rear_right_wheel">
    <inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
    <visual><geometry><cylinder radius="0.08" length="0.05"/></geometry></visual>
    <collision><geometry><cylinder radius="0.08" length="0.05"/></geometry></collision>
  </link>
  <joint name="rear_right_wheel_joint" type="fixed">
    <parent link="base_footprint"/><child link="rear_right_wheel"/><origin xyz="-0.2 -0.255 0.08" rpy="1.5708 0 0"/>
  </joint>
</robot>
