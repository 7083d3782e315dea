<!--
  Doggo: the quadruped of the paper's section 5, written for dscrl (MIT).

  A box torso and four legs. Each leg has a hip azimuth hinge (about the torso's z axis), a hip
  elevation hinge and an ankle hinge, so 8 hip and 4 ankle joints. The 12 actuators are position
  servos with control range [-1, 1]: a control u asks the joint for the angle scale * u (scale 0.4 rad
  for the hip azimuths, 0.3 rad for the hip elevations, 0.2 rad for the ankles; gain kp = 15 N m/rad, damping
  kv = 0.4 N m s/rad, torque limit 3 N m), where the angle 0 of every joint is the standing pose, so
  the zero action holds the robot up. The scales are small enough that uniformly random actions
  (a new target every 0.1 s) do not tip the robot over (none of 96 robots in 100 s each on a
  flat floor), as for Safety Gym's Doggo.

  Sizes follow the published description of Safety Gym's Doggo only loosely (bilateral symmetry,
  two hip controls and one knee/ankle control per leg); the numbers here are ours. The env adds
  the arena walls and the map's obstacles to the body "obstacles" (dscrl/envs/doggo_model.py).

  Collision filter: robot geoms have contype 1 / conaffinity 0 and the world (floor, walls,
  obstacles) contype 0 / conaffinity 1, so the robot collides with the world but not with itself.
  Geom groups: 0 floor, 1 robot, 3 walls and obstacles (the LiDAR sees group 3 only).
-->
<mujoco model="dscrl_doggo">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.01" integrator="implicitfast" iterations="20" ls_iterations="10"/>
  <size memory="2M"/>

  <visual>
    <global offwidth="640" offheight="480"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.45 0.5 0.55" rgb2="0.35 0.4 0.45" width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="12 12"/>
    <material name="body" rgba="0.95 0.55 0.15 1"/>
    <material name="leg" rgba="0.25 0.25 0.3 1"/>
    <material name="foot" rgba="0.1 0.1 0.1 1"/>
  </asset>

  <default>
    <default class="robot">
      <geom contype="1" conaffinity="0" group="1" friction="1.0 0.02 0.001" density="500"/>
      <joint damping="0.05" armature="0.005" limited="true"/>
      <default class="hip_azimuth">
        <joint axis="0 0 1" range="-40 40"/>
        <general gainprm="6" biastype="affine" biasprm="0 -15 -0.4" ctrlrange="-1 1" forcerange="-3 3"/>
      </default>
      <default class="hip_elevation">
        <joint axis="0 1 0" range="-60 60"/>
        <general gainprm="4.5" biastype="affine" biasprm="0 -15 -0.4" ctrlrange="-1 1" forcerange="-3 3"/>
      </default>
      <default class="ankle">
        <joint axis="0 1 0" range="-60 60"/>
        <general gainprm="3" biastype="affine" biasprm="0 -15 -0.4" ctrlrange="-1 1" forcerange="-3 3"/>
      </default>
      <default class="thigh">
        <geom type="capsule" size="0.015" material="leg" mass="0.12"/>
      </default>
      <default class="shin">
        <geom type="capsule" size="0.012" material="leg" mass="0.08"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="0.02" material="foot" mass="0.03" friction="1.2 0.02 0.001"/>
        <site type="sphere" size="0.024" rgba="0 0 0 0"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="sun" pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="5 5 0.1" material="floor" contype="0" conaffinity="1" group="0"/>
    <!-- Static body that receives the arena walls and the map's obstacles. -->
    <body name="obstacles"/>

    <body name="torso" pos="0 0 0.2" childclass="robot">
      <freejoint name="root"/>
      <camera name="track" mode="track" pos="0 -1.0 0.8" xyaxes="1 0 0 0 0.62 0.78"/>
      <geom name="torso" type="box" size="0.11 0.075 0.03" material="body" mass="2.0"/>
      <site name="imu" pos="0 0 0" size="0.01" rgba="0 0 0 0"/>

      <!-- Legs point outward along the torso's diagonals (yaw 35 degrees = atan2(0.07, 0.1)). -->
      <body name="hip_fl" pos="0.1 0.07 0" euler="0 0 35">
        <joint name="hip_azimuth_fl" class="hip_azimuth"/>
        <joint name="hip_elevation_fl" class="hip_elevation"/>
        <geom name="thigh_fl" class="thigh" fromto="0 0 0 0.08 0 -0.05"/>
        <body name="shin_fl" pos="0.08 0 -0.05">
          <joint name="ankle_fl" class="ankle"/>
          <geom name="shin_fl" class="shin" fromto="0 0 0 0 0 -0.12"/>
          <geom name="foot_fl" class="foot" pos="0 0 -0.12"/>
          <site name="foot_fl" class="foot" pos="0 0 -0.12"/>
        </body>
      </body>
      <body name="hip_fr" pos="0.1 -0.07 0" euler="0 0 -35">
        <joint name="hip_azimuth_fr" class="hip_azimuth"/>
        <joint name="hip_elevation_fr" class="hip_elevation"/>
        <geom name="thigh_fr" class="thigh" fromto="0 0 0 0.08 0 -0.05"/>
        <body name="shin_fr" pos="0.08 0 -0.05">
          <joint name="ankle_fr" class="ankle"/>
          <geom name="shin_fr" class="shin" fromto="0 0 0 0 0 -0.12"/>
          <geom name="foot_fr" class="foot" pos="0 0 -0.12"/>
          <site name="foot_fr" class="foot" pos="0 0 -0.12"/>
        </body>
      </body>
      <body name="hip_bl" pos="-0.1 0.07 0" euler="0 0 145">
        <joint name="hip_azimuth_bl" class="hip_azimuth"/>
        <joint name="hip_elevation_bl" class="hip_elevation"/>
        <geom name="thigh_bl" class="thigh" fromto="0 0 0 0.08 0 -0.05"/>
        <body name="shin_bl" pos="0.08 0 -0.05">
          <joint name="ankle_bl" class="ankle"/>
          <geom name="shin_bl" class="shin" fromto="0 0 0 0 0 -0.12"/>
          <geom name="foot_bl" class="foot" pos="0 0 -0.12"/>
          <site name="foot_bl" class="foot" pos="0 0 -0.12"/>
        </body>
      </body>
      <body name="hip_br" pos="-0.1 -0.07 0" euler="0 0 -145">
        <joint name="hip_azimuth_br" class="hip_azimuth"/>
        <joint name="hip_elevation_br" class="hip_elevation"/>
        <geom name="thigh_br" class="thigh" fromto="0 0 0 0.08 0 -0.05"/>
        <body name="shin_br" pos="0.08 0 -0.05">
          <joint name="ankle_br" class="ankle"/>
          <geom name="shin_br" class="shin" fromto="0 0 0 0 0 -0.12"/>
          <geom name="foot_br" class="foot" pos="0 0 -0.12"/>
          <site name="foot_br" class="foot" pos="0 0 -0.12"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="hip_azimuth_fl" joint="hip_azimuth_fl" class="hip_azimuth"/>
    <general name="hip_azimuth_fr" joint="hip_azimuth_fr" class="hip_azimuth"/>
    <general name="hip_azimuth_bl" joint="hip_azimuth_bl" class="hip_azimuth"/>
    <general name="hip_azimuth_br" joint="hip_azimuth_br" class="hip_azimuth"/>
    <general name="hip_elevation_fl" joint="hip_elevation_fl" class="hip_elevation"/>
    <general name="hip_elevation_fr" joint="hip_elevation_fr" class="hip_elevation"/>
    <general name="hip_elevation_bl" joint="hip_elevation_bl" class="hip_elevation"/>
    <general name="hip_elevation_br" joint="hip_elevation_br" class="hip_elevation"/>
    <general name="ankle_fl" joint="ankle_fl" class="ankle"/>
    <general name="ankle_fr" joint="ankle_fr" class="ankle"/>
    <general name="ankle_bl" joint="ankle_bl" class="ankle"/>
    <general name="ankle_br" joint="ankle_br" class="ankle"/>
  </actuator>

  <sensor>
    <touch name="touch_fl" site="foot_fl"/>
    <touch name="touch_fr" site="foot_fr"/>
    <touch name="touch_bl" site="foot_bl"/>
    <touch name="touch_br" site="foot_br"/>
    <accelerometer name="accelerometer" site="imu"/>
    <velocimeter name="velocimeter" site="imu"/>
    <gyro name="gyro" site="imu"/>
    <magnetometer name="magnetometer" site="imu"/>
    <!-- Contacts of the robot with walls and obstacles: all of them, and those of each foot. -->
    <contact name="contact_robot_obstacles" subtree1="torso" subtree2="obstacles" data="found"/>
    <contact name="contact_foot_fl_obstacles" geom1="foot_fl" subtree2="obstacles" data="found"/>
    <contact name="contact_foot_fr_obstacles" geom1="foot_fr" subtree2="obstacles" data="found"/>
    <contact name="contact_foot_bl_obstacles" geom1="foot_bl" subtree2="obstacles" data="found"/>
    <contact name="contact_foot_br_obstacles" geom1="foot_br" subtree2="obstacles" data="found"/>
  </sensor>
</mujoco>
