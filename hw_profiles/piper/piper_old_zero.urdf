<?xml version="1.0"?>
<!-- AgileX PiPER, zero convention "old": firmware before S-V1.6-3 (piper-sdk dh_is_offset=0).
     Written for cueflow_rt from the firmware's modified (Craig) DH table:
     joint i origin = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(offset_i) TransZ(d_i), axis +z,
     so every link frame is the DH frame and link6 is the flange pose the arm reports (0x2A2-0x2A4).
     DH offsets (deg): joint2 -174.22, joint3 -100.78. Lengths a2 285.03, a3 -21.98, d1 123, d4 250.75, d6 91 (mm).
     Limits: the vendor SDK joint table (rad). Velocity: the firmware maximum (0x474). Effort: not published;
     the value is a placeholder that cueflow_rt never reads. No inertials or meshes: kinematics only.
     Fingers: two prismatic jaws sliding along the flange y axis, each 0..35 mm, 135.8 mm out along z. -->
<robot name="piper_old_zero">
  <link name="base_link"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="link3"/>
  <link name="link4"/>
  <link name="link5"/>
  <link name="link6"/>
  <link name="gripper_base"/>
  <link name="link7"/>
  <link name="link8"/>
  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0.0 0.0 0.123" rpy="0.0 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6179938" upper="2.6179938" velocity="3.0" effort="100"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.0 0.0 0.0" rpy="1.570796326795 -0.100880030765 -3.14159265359"/>
    <axis xyz="0 0 1"/>
    <limit lower="0.0" upper="3.14" velocity="3.0" effort="100"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.28503 0.0 0.0" rpy="0.0 0.0 -1.75894282016"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597" upper="0.0" velocity="3.0" effort="100"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="link4"/>
    <origin xyz="-0.02198 -0.25075 0.0" rpy="1.570796326795 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7453292" upper="1.7453292" velocity="3.0" effort="100"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="link5"/>
    <origin xyz="0.0 0.0 0.0" rpy="-1.570796326795 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.2217304" upper="1.2217304" velocity="3.0" effort="100"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="link6"/>
    <origin xyz="0.0 -0.091 0.0" rpy="1.570796326795 0.0 0.0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0943951" upper="2.0943951" velocity="3.0" effort="100"/>
  </joint>
  <joint name="gripper_mount" type="fixed">
    <parent link="link6"/>
    <child link="gripper_base"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="joint7" type="prismatic">
    <parent link="gripper_base"/>
    <child link="link7"/>
    <origin xyz="0 0 0.1358" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0.0" upper="0.035" velocity="0.1" effort="100"/>
  </joint>
  <joint name="joint8" type="prismatic">
    <parent link="gripper_base"/>
    <child link="link8"/>
    <origin xyz="0 0 0.1358" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0.0" upper="0.035" velocity="0.1" effort="100"/>
  </joint>
</robot>
