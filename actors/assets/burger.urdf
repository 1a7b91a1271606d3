<?xml version="1.0"?>
<!-- A TurtleBot3-Burger-like robot for zenav (dimensions after the ROBOTIS Burger URDF).
     Frame: origin on the floor midway between the wheels (ROS base_footprint),
     x forward, y left, z up. Body 0.138 x 0.178 m including the wheels, 0.192 m tall
     with the LDS-01 on top. Two driven wheels (radius 0.033 m, separation 0.160 m)
     under velocity control, one frictionless ball caster at the back.
     Collision model: the body box is the bumper (it spans the wheels too); wheel and
     caster collision spheres touch the floor only (collision masks set in robot.py). -->
<robot name="zenav_burger">
  <material name="dark"><color rgba="0.20 0.20 0.22 1"/></material>
  <material name="plate"><color rgba="0.55 0.55 0.58 1"/></material>
  <material name="lds"><color rgba="0.10 0.10 0.10 1"/></material>

  <link name="base_link">
    <inertial>
      <origin xyz="-0.032 0 0.080"/>
      <mass value="0.825"/>
      <!-- solid box 0.14 x 0.14 x 0.143 m -->
      <inertia ixx="0.00275" ixy="0" ixz="0" iyy="0.00275" iyz="0" izz="0.00270"/>
    </inertial>
    <visual>
      <origin xyz="-0.032 0 0.0815"/>
      <geometry><box size="0.138 0.140 0.143"/></geometry>
      <material name="plate"/>
    </visual>
    <visual>
      <origin xyz="-0.032 0 0.168"/>
      <geometry><cylinder radius="0.035" length="0.030"/></geometry>
      <material name="lds"/>
    </visual>
    <!-- the bumper: covers the whole 0.138 x 0.178 m footprint, wheels included -->
    <collision>
      <origin xyz="-0.032 0 0.0815"/>
      <geometry><box size="0.138 0.178 0.143"/></geometry>
    </collision>
    <collision>
      <origin xyz="-0.032 0 0.168"/>
      <geometry><cylinder radius="0.035" length="0.030"/></geometry>
    </collision>
  </link>

  <link name="wheel_left_link">
    <inertial>
      <mass value="0.03"/>
      <inertia ixx="9.0e-6" ixy="0" ixz="0" iyy="1.63e-5" iyz="0" izz="9.0e-6"/>
    </inertial>
    <visual>
      <origin rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.033" length="0.018"/></geometry>
      <material name="dark"/>
    </visual>
    <!-- a sphere rolls like the wheel with one contact point: fast and stable at 50 Hz -->
    <collision><geometry><sphere radius="0.033"/></geometry></collision>
  </link>
  <joint name="wheel_left_joint" type="continuous">
    <parent link="base_link"/>
    <child link="wheel_left_link"/>
    <origin xyz="0 0.080 0.033"/>
    <axis xyz="0 1 0"/>
  </joint>

  <link name="wheel_right_link">
    <inertial>
      <mass value="0.03"/>
      <inertia ixx="9.0e-6" ixy="0" ixz="0" iyy="1.63e-5" iyz="0" izz="9.0e-6"/>
    </inertial>
    <visual>
      <origin rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.033" length="0.018"/></geometry>
      <material name="dark"/>
    </visual>
    <!-- a sphere rolls like the wheel with one contact point: fast and stable at 50 Hz -->
    <collision><geometry><sphere radius="0.033"/></geometry></collision>
  </link>
  <joint name="wheel_right_joint" type="continuous">
    <parent link="base_link"/>
    <child link="wheel_right_link"/>
    <origin xyz="0 -0.080 0.033"/>
    <axis xyz="0 1 0"/>
  </joint>

  <!-- ball caster: a frictionless sphere fixed to the body -->
  <link name="caster_link">
    <contact>
      <lateral_friction value="0.0"/>
      <rolling_friction value="0.0"/>
      <spinning_friction value="0.0"/>
    </contact>
    <inertial>
      <mass value="0.01"/>
      <inertia ixx="1e-6" ixy="0" ixz="0" iyy="1e-6" iyz="0" izz="1e-6"/>
    </inertial>
    <visual>
      <geometry><sphere radius="0.012"/></geometry>
      <material name="dark"/>
    </visual>
    <collision>
      <geometry><sphere radius="0.012"/></geometry>
    </collision>
  </link>
  <joint name="caster_joint" type="fixed">
    <parent link="base_link"/>
    <child link="caster_link"/>
    <origin xyz="-0.081 0 0.012"/>
  </joint>
</robot>
