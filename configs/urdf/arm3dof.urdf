<?xml version="1.0"?>
<!--
  arm3dof: 3-DOF arm (yaw + two pitch), gravity -z (Pinocchio's default world gravity).
  Geometry, masses, COMs and inertias exactly as the table in ISMC.md.
  Limits: reference q_d = [sin 0.5t, -0.4 + 0.4 sin t, 0.8 + 0.4 cos t] rad with initial errors
  (0.5, 1.0, 0.5) rad stays inside +-pi; velocity 10 rad/s covers the transient (|dq_d| <= 0.5);
  effort 80 N m so K_max = 50 plus gravity (< 13 N m with the load) is never clipped by the
  limit itself.
-->
<robot name="arm3dof">
  <link name="base_link"/>

  <link name="link1">
    <inertial>
      <origin xyz="0 0 0.1" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="5e-3" ixy="0" ixz="0" iyy="5e-3" iyz="0" izz="2e-3"/>
    </inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="80" velocity="10"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="5e-4" ixy="0" ixz="0" iyy="1.125e-2" iyz="0" izz="1.125e-2"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="80" velocity="10"/>
  </joint>

  <link name="link3">
    <inertial>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="3e-4" ixy="0" ixz="0" iyy="5.2e-3" iyz="0" izz="5.2e-3"/>
    </inertial>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="80" velocity="10"/>
  </joint>
</robot>
