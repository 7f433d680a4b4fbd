<?xml version="1.0"?>
<!-- deflect's sample robot: a 4-DOF arm like the paper's (base yaw, two pitch joints carrying
     IMUs, a pitch wrist, a grasp point). Upright at zero; masses chosen so that the paper's
     simulated deflection theta_ref + 0.033 g(theta_ref) bends link2 by about 5 degrees when the
     arm is horizontal. -->
<robot name="arm4">
  <link name="base_link">
    <inertial><origin xyz="0 0 0.05"/><mass value="2.0"/>
      <inertia ixx="0.005" iyy="0.005" izz="0.005" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="link1">
    <inertial><origin xyz="0 0 0.05"/><mass value="0.5"/>
      <inertia ixx="0.0005" iyy="0.0005" izz="0.0005" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="link2">
    <inertial><origin xyz="0 0 0.2"/><mass value="0.3"/>
      <inertia ixx="0.004" iyy="0.004" izz="0.0002" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="link3">
    <inertial><origin xyz="0 0 0.175"/><mass value="0.2"/>
      <inertia ixx="0.002" iyy="0.002" izz="0.0001" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="link4">
    <inertial><origin xyz="0 0 0.05"/><mass value="0.15"/>
      <inertia ixx="0.0002" iyy="0.0002" izz="0.0001" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="link2_imu"/>
  <link name="link3_imu"/>
  <link name="grasp_point"/>

  <joint name="link1_yaw_joint" type="continuous">
    <parent link="base_link"/><child link="link1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
  </joint>
  <joint name="link2_pitch_joint" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" effort="50" velocity="2"/>
  </joint>
  <joint name="link3_pitch_joint" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0 0 0.4" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" effort="30" velocity="2"/>
  </joint>
  <joint name="link4_pitch_joint" type="revolute">
    <parent link="link3"/><child link="link4"/>
    <origin xyz="0 0 0.35" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.6" upper="2.6" effort="10" velocity="2"/>
  </joint>
  <joint name="link2_imu_joint" type="fixed">
    <parent link="link2"/><child link="link2_imu"/>
    <origin xyz="0.03 0 0.25" rpy="0 0 0"/>
  </joint>
  <joint name="link3_imu_joint" type="fixed">
    <parent link="link3"/><child link="link3_imu"/>
    <origin xyz="0.03 0 0.2" rpy="0 0 0"/>
  </joint>
  <joint name="grasp_point_joint" type="fixed">
    <parent link="link4"/><child link="grasp_point"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
  </joint>
</robot>
