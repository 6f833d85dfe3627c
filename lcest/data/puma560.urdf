<?xml version="1.0"?>
<!--
  PUMA 560, standard Denavit-Hartenberg model as in Corke's Robotics Toolbox (mdl_puma560):
    d     = [0, 0, 0.15005, 0.4318, 0, 0] m
    a     = [0, 0.4318, 0.0203, 0, 0, 0] m
    alpha = [pi/2, 0, -pi/2, pi/2, -pi/2, 0] rad
  Kinematics only (no inertia, no meshes): lcest needs frame poses, nothing else.

  Frames:
    world   root, on the floor at the robot base, z up
    base    the robot's mounting point (coincides with world)
    link0   DH base frame, 0.672 m above the floor
    linkI   DH frame I (I = 1..6), EXACTLY: link3 has z along the forearm, y along the joint 2/3 axis
    flange  same as link6 (the tool flange)
    rotorI  intermediate body turned by jointI about z of link(I-1), before the DH constant part

  Each DH step T_I = Rz(theta_I) Tz(d_I) Tx(a_I) Rx(alpha_I) is a revolute joint jointI about z
  (origin identity) followed by a fixed joint with origin Tz(d_I) Tx(a_I) Rx(alpha_I), i.e.
  xyz = (a_I, 0, d_I), rpy = (alpha_I, 0, 0).

  Joint limits follow Corke's qlim in degrees: [-160 160], [-45 225], [-225 45], [-110 170],
  [-100 100], [-266 266], except that the joint 3 upper limit is raised to 180 deg so that Corke's
  nominal pose qn = [0, pi/4, pi, 0, pi/4, 0] lies inside the limits.
-->
<robot name="puma560">
  <link name="world"/>
  <link name="base"/>
  <link name="link0"/>
  <link name="rotor1"/>
  <link name="link1"/>
  <link name="rotor2"/>
  <link name="link2"/>
  <link name="rotor3"/>
  <link name="link3"/>
  <link name="rotor4"/>
  <link name="link4"/>
  <link name="rotor5"/>
  <link name="link5"/>
  <link name="rotor6"/>
  <link name="link6"/>
  <link name="flange"/>
  <joint name="world_to_base" type="fixed">
    <parent link="world"/>
    <child link="base"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="base_to_link0" type="fixed">
    <parent link="base"/>
    <child link="link0"/>
    <origin xyz="0 0 0.672" rpy="0 0 0"/>
  </joint>
  <joint name="joint1" type="revolute">
    <parent link="link0"/>
    <child link="rotor1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.792526803190927" upper="2.792526803190927" effort="100" velocity="3"/>
  </joint>
  <joint name="rotor1_to_link1" type="fixed">
    <parent link="rotor1"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="rotor2"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.7853981633974483" upper="3.9269908169872414" effort="100" velocity="3"/>
  </joint>
  <joint name="rotor2_to_link2" type="fixed">
    <parent link="rotor2"/>
    <child link="link2"/>
    <origin xyz="0.4318 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="rotor3"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.9269908169872414" upper="3.141592653589793" effort="100" velocity="3"/>
  </joint>
  <joint name="rotor3_to_link3" type="fixed">
    <parent link="rotor3"/>
    <child link="link3"/>
    <origin xyz="0.0203 0 0.15005" rpy="-1.5707963267948966 0 0"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="link3"/>
    <child link="rotor4"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.9198621771937625" upper="2.9670597283903604" effort="100" velocity="3"/>
  </joint>
  <joint name="rotor4_to_link4" type="fixed">
    <parent link="rotor4"/>
    <child link="link4"/>
    <origin xyz="0 0 0.4318" rpy="1.5707963267948966 0 0"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="link4"/>
    <child link="rotor5"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.7453292519943295" upper="1.7453292519943295" effort="100" velocity="3"/>
  </joint>
  <joint name="rotor5_to_link5" type="fixed">
    <parent link="rotor5"/>
    <child link="link5"/>
    <origin xyz="0 0 0" rpy="-1.5707963267948966 0 0"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="link5"/>
    <child link="rotor6"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.642575810304916" upper="4.642575810304916" effort="100" velocity="3"/>
  </joint>
  <joint name="rotor6_to_link6" type="fixed">
    <parent link="rotor6"/>
    <child link="link6"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="link6_to_flange" type="fixed">
    <parent link="link6"/>
    <child link="flange"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
</robot>
