<!--
  MuJoCo re-creation of OffWorld Gym's Monolith sim arena.

  Frame: x forward/right on the top-down view, y left, z up, metres.
  The arena bounds that end an episode live in monolith.py
  (x in [-1.60, 1.80], y in [-1.45, 1.00]); the physical walls stand 0.25 m
  outside them, which is more than the largest single-action excursion
  (~0.08 m chord of a turn) plus the chassis half-diagonal (~0.16 m), so the
  robot's centre always crosses a bound before the chassis can touch a wall.
-->
<mujoco model="uges_monolith">
  <compiler angle="radian"/>

  <!-- implicitfast integrates the velocity actuators' damping implicitly, so
       large gains stay stable at a coarse 0.05 s step (12-24 substeps per
       action keep stepping cheap). -->
  <option timestep="0.05" integrator="implicitfast"/>

  <visual>
    <!-- Shadows off (shadowsize=0) and no multisampling: headless Mesa
         llvmpipe renders a small frame in a few ms instead of ~35 ms.
         The floor has no reflectance, so no reflection pass either. -->
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.05 0.05 0.05"/>
    <!-- znear, zfar are fractions of the model extent (~7 m): near plane ~3.5 cm. -->
    <map znear="0.005" zfar="50"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.9 0.93 0.97"
             width="64" height="64"/>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1="0.42 0.42 0.42" rgb2="0.52 0.52 0.52"
             width="64" height="64"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="8 8" texuniform="true" reflectance="0"/>
    <material name="wall_mat" rgba="0.86 0.85 0.80 1" reflectance="0"/>
    <material name="monolith_mat" rgba="0.06 0.06 0.08 1" specular="0.3" reflectance="0"/>
    <material name="chassis_mat" rgba="0.95 0.45 0.10 1" reflectance="0"/>
    <material name="wheel_mat" rgba="0.12 0.12 0.12 1" reflectance="0"/>
    <material name="lens_mat" rgba="0.1 0.3 0.9 1" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="sun" directional="true" pos="0 0 5" dir="0.2 0.3 -1" diffuse="0.55 0.55 0.55"
           specular="0.1 0.1 0.1" castshadow="false"/>
    <light name="fill" directional="true" pos="0 0 5" dir="-0.4 -0.2 -1" diffuse="0.25 0.25 0.25"
           specular="0 0 0" castshadow="false"/>

    <geom name="floor" type="plane" size="3 3 0.1" material="floor_mat"/>

    <!-- Walls: inner faces at x = -1.85 / 2.05 and y = -1.70 / 1.25. -->
    <geom name="wall_west"  type="box" pos="-1.875 -0.225 0.3" size="0.025 1.525 0.3" material="wall_mat"/>
    <geom name="wall_east"  type="box" pos=" 2.075 -0.225 0.3" size="0.025 1.525 0.3" material="wall_mat"/>
    <geom name="wall_south" type="box" pos=" 0.1   -1.725 0.3" size="2.0 0.025 0.3" material="wall_mat"/>
    <geom name="wall_north" type="box" pos=" 0.1    1.275 0.3" size="2.0 0.025 0.3" material="wall_mat"/>

    <!-- The monolith: a tall dark box at the origin (0.15 x 0.15 x 0.7 m). -->
    <geom name="monolith" type="box" pos="0 0 0.35" size="0.075 0.075 0.35" material="monolith_mat"/>

    <!-- Fixed top-down camera over the whole arena, for render(). Orthographic
         (fovy is then the visible height in metres), so walls show as thin
         lines instead of perspective-skewed slabs. -->
    <camera name="top" pos="0.1 -0.225 3" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="4.2"/>

    <!-- The robot: planar base (slide x, slide y, hinge yaw). No z freedom, so
         it rides at a fixed height and the wheels are visual only. -->
    <body name="robot" pos="0 0 0.075">
      <joint name="robot_x" type="slide" axis="1 0 0" damping="0"/>
      <joint name="robot_y" type="slide" axis="0 1 0" damping="0"/>
      <joint name="robot_yaw" type="hinge" axis="0 0 1" damping="0"/>
      <!-- Explicit inertia: 3 kg box of 0.25 x 0.18 x 0.1 m. -->
      <inertial pos="0 0 0" mass="3" diaginertia="0.0106 0.0181 0.0237"/>
      <geom name="chassis" type="box" size="0.125 0.09 0.05" material="chassis_mat"/>
      <geom name="wheel_fl" type="cylinder" size="0.045 0.015" pos=" 0.075  0.105 -0.03" zaxis="0 1 0"
            material="wheel_mat" contype="0" conaffinity="0"/>
      <geom name="wheel_fr" type="cylinder" size="0.045 0.015" pos=" 0.075 -0.105 -0.03" zaxis="0 1 0"
            material="wheel_mat" contype="0" conaffinity="0"/>
      <geom name="wheel_rl" type="cylinder" size="0.045 0.015" pos="-0.075  0.105 -0.03" zaxis="0 1 0"
            material="wheel_mat" contype="0" conaffinity="0"/>
      <geom name="wheel_rr" type="cylinder" size="0.045 0.015" pos="-0.075 -0.105 -0.03" zaxis="0 1 0"
            material="wheel_mat" contype="0" conaffinity="0"/>
      <geom name="camera_housing" type="box" size="0.01 0.03 0.015" pos="0.125 0 0.06"
            material="lens_mat" contype="0" conaffinity="0"/>
      <!-- Egocentric camera on the front, looking along the robot's +x
           (MuJoCo cameras look along their -z; xyaxes puts image-right on
           the robot's -y and image-up on +z). -->
      <camera name="ego" pos="0.14 0 0.06" xyaxes="0 -1 0 0 0 1" fovy="60"/>
    </body>
  </worldbody>

  <actuator>
    <!-- Velocity servos on the planar joints. The env converts the body-frame
         command (v, w) to world-frame x/y velocities every substep. Gains are
         high relative to mass*dt so tracking lag is ~1% of one substep. -->
    <velocity name="drive_x" joint="robot_x" kv="6000"/>
    <velocity name="drive_y" joint="robot_y" kv="6000"/>
    <velocity name="drive_yaw" joint="robot_yaw" kv="50"/>
  </actuator>
</mujoco>
