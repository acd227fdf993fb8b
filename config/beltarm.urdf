<?xml version="1.0"?>
<!--
  beltarm: the belt-driven 4-DOF arm of Stoeffler et al., written from the paper's figures (§V).
  Frames: z up, gravity along -z; theta = 0 is the arm hanging straight down (links along -z).
  Joints 1-3 pitch about y (three parallel horizontal axes), joint 4 rolls about the wrist axis (-z at 0).

  INERTIA ASSUMPTIONS (masses and lengths are the paper's; the rest is ours):
  - link_1: 1.63 kg, 0.4 m. Carries the elbow wheels 7, 9, 10, so its COM sits at 0.25 m (not 0.2);
    inertia about the COM 0.0285 kg m^2 (a slender rod, m l^2/12 = 0.0217, plus the elbow wheels).
  - link_2: 0.78 kg, 0.4 m. Carries the bevel wheels 11, 12 near the wrist: COM at 0.30 m.
    With these, the arm's inertia about the base axis, stretched, without payload, is 0.65 kg m^2
    (the paper's figure): 0.130 (link 1) + 0.393 (link 2) + 0.124 (link 3) = 0.647.
  - link_3 (0.18 kg, 0.1 m to the tool) is split at the bevel differential: wrist_cage 0.05 kg at the
    wrist axis, wrist_roll 0.13 kg with its COM 0.04 m out on the roll axis. wrist_roll is
    axisymmetric about the roll axis (gripper), which decouples joint 4 in the mass matrix as the paper
    reports; its roll inertia 1.0e-3 kg m^2 is chosen so that the joint-4 mode is the paper's 73.4 Hz
    with K_theta[3,3] = 213 Nm/rad (the payload is a point mass on the roll axis).
  - The 1 kg payload is not in this file: the config adds it as a point mass at frame "tool".
-->
<robot name="beltarm">
  <link name="base">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="2.7"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>

  <joint name="joint_1" type="revolute">
    <parent link="base"/>
    <child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.3" upper="3.3" effort="36" velocity="8"/>
  </joint>
  <link name="link_1">
    <inertial>
      <origin xyz="0 0 -0.25"/>
      <mass value="1.63"/>
      <inertia ixx="0.0285" iyy="0.0285" izz="0.00147" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>

  <joint name="joint_2" type="revolute">
    <parent link="link_1"/>
    <child link="link_2"/>
    <origin xyz="0 0 -0.4" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.9" upper="2.9" effort="29" velocity="10"/>
  </joint>
  <link name="link_2">
    <inertial>
      <origin xyz="0 0 -0.30"/>
      <mass value="0.78"/>
      <inertia ixx="0.0105" iyy="0.0105" izz="0.0004" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>

  <joint name="joint_3" type="revolute">
    <parent link="link_2"/>
    <child link="wrist_cage"/>
    <origin xyz="0 0 -0.4" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.4" upper="2.4" effort="12" velocity="12"/>
  </joint>
  <link name="wrist_cage">
    <inertial>
      <origin xyz="0 0 0"/>
      <mass value="0.05"/>
      <inertia ixx="2.0e-5" iyy="2.0e-5" izz="2.0e-5" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>

  <joint name="joint_4" type="revolute">
    <parent link="wrist_cage"/>
    <child link="wrist_roll"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 -1"/>
    <limit lower="-3.2" upper="3.2" effort="12" velocity="12"/>
  </joint>
  <link name="wrist_roll">
    <inertial>
      <origin xyz="0 0 -0.04"/>
      <mass value="0.13"/>
      <inertia ixx="6.0e-4" iyy="6.0e-4" izz="1.0e-3" ixy="0" ixz="0" iyz="0"/>
    </inertial>
  </link>

  <joint name="tool_joint" type="fixed">
    <parent link="wrist_roll"/>
    <child link="tool"/>
    <origin xyz="0 0 -0.1" rpy="0 0 0"/>
  </joint>
  <link name="tool"/>
</robot>
