<?xml version="1.0"?>
<!-- A cylinder of 5 cm diameter, 8 cm tall (primitive geometry, no mesh). -->
<robot name="cylinder">
  <link name="base">
    <contact><lateral_friction value="1.0"/></contact>
    <inertial>
      <mass value="0.1"/>
      <inertia ixx="6e-5" ixy="0" ixz="0" iyy="6e-5" iyz="0" izz="3e-5"/>
    </inertial>
    <visual>
      <geometry><cylinder radius="0.025" length="0.08"/></geometry>
      <material name="blue"><color rgba="0.2 0.3 0.8 1"/></material>
    </visual>
    <collision>
      <geometry><cylinder radius="0.025" length="0.08"/></geometry>
    </collision>
  </link>
</robot>
