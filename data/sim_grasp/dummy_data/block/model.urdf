<?xml version="1.0"?>
<!-- A 4 x 6 x 5 cm block of primitive geometry (no mesh): a stand-in manual dir object. -->
<robot name="block">
  <link name="base">
    <contact><lateral_friction value="1.0"/></contact>
    <inertial>
      <mass value="0.1"/>
      <inertia ixx="5e-5" ixy="0" ixz="0" iyy="4e-5" iyz="0" izz="4e-5"/>
    </inertial>
    <visual>
      <geometry><box size="0.04 0.06 0.05"/></geometry>
      <material name="red"><color rgba="0.8 0.2 0.2 1"/></material>
    </visual>
    <collision>
      <geometry><box size="0.04 0.06 0.05"/></geometry>
    </collision>
  </link>
</robot>
