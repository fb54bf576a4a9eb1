<?xml version="1.0"?>
<!--
  paper2dof: the paper's planar 2R arm moving in a vertical plane (ISMC.md, scenario paper2dof).

  Plane frame ("plane"): x horizontal, y up, z out of the plane; both joints turn about z,
  q1 measured from +x, q2 relative to link 1. Gravity must act along -y of the plane, and
  Pinocchio applies world gravity (0, 0, -9.81). The fixed joint world -> plane therefore
  rotates the plane by +pi/2 about world x (R_x(pi/2) maps plane +y onto world +z), so world
  -z gravity is exactly -y in the plane. This is the only place the gravity direction is set.

  Links: m = 2 kg, l = 0.3 m, COM at l/2 on the link's x axis, J = 0.02 kg m^2 about the COM
  (about z, the only component the planar motion sees; ixx/iyy chosen as a thin rod that
  still satisfies the triangle inequality).
  Limits: q_d = 10 [cos t, sin t] rad plus a 1 rad initial error -> position +-20 rad;
  |dq_d| <= 10 rad/s -> velocity 30 rad/s; effort 100 N m so the paper's fixed K = 50
  switching term plus gravity/inertia (< 20 N m) is never clipped by the limit itself.
-->
<robot name="paper2dof">
  <link name="world"/>
  <link name="plane"/>
  <joint name="world_to_plane" type="fixed">
    <parent link="world"/>
    <child link="plane"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>
    </inertial>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="plane"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-20" upper="20" effort="100" velocity="30"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.15 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>
    </inertial>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-20" upper="20" effort="100" velocity="30"/>
  </joint>

  <link name="tool"/>
  <joint name="tool_mount" type="fixed">
    <parent link="link2"/>
    <child link="tool"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/>
  </joint>
</robot>
