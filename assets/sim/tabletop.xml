<!-- GUARD tabletop suite: one scene shared by all ten tasks, built only from
     primitives (no meshes, no textures). Frame: x to the right of the front
     camera, y away from it, z up; the table surface is z = 0.
     Objects that a task does not use are parked behind the front camera
     (y < -2) by the environment at reset, without contacts and hidden from
     rendering (geom group 5). Collision bits: static geoms
     contype 2 / conaffinity 1, moving geoms contype 1 / conaffinity 3, visual
     geoms 0 / 0, so static-static pairs are never tested. -->
<mujoco model="guard_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="Euler" cone="pyramidal" impratio="1"/>
  <size nconmax="300" njmax="1200"/>
  <statistic extent="0.8" center="0 0.02 0.1"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numquads="1"/>
    <global offwidth="128" offheight="128"/>
    <!-- clip planes scale with the statistic extent: pin it so the wrist camera sees its fingers -->
    <map znear="0.01" zfar="20"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  </visual>

  <default>
    <geom contype="1" conaffinity="3" friction="1 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <default class="static">
      <geom contype="2" conaffinity="1"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0"/>
    </default>
    <default class="cube">
      <geom type="box" size="0.02 0.02 0.02" mass="0.05" friction="1.2 0.005 0.0001"/>
    </default>
    <default class="finger">
      <geom type="box" size="0.006 0.012 0.035" friction="1.5 0.005 0.0001" rgba="0.15 0.15 0.17 1"/>
      <joint type="slide" range="0 0.05" damping="2" armature="0.001"/>
    </default>
  </default>

  <worldbody>
    <light name="sun" directional="true" pos="0.3 -0.6 1.5" dir="-0.2 0.35 -1" diffuse="0.55 0.55 0.55" specular="0.1 0.1 0.1" castshadow="false"/>
    <!-- floor: visual only (a box draws as 6 quads; a plane is subdivided, 3x slower on llvmpipe) -->
    <geom name="floor" class="visual" type="box" pos="0 0 -0.76" size="4 4 0.01" rgba="0.42 0.44 0.47 1"/>
    <!-- The table top collides as a plane (MuJoCo 2.2's box-box test gives spurious deep
         contacts between a small cube and a large box); the slab below is visual only. -->
    <geom name="table" class="static" type="plane" pos="0 0.02 0" size="0.40 0.32 0.02" rgba="0.72 0.58 0.42 1"/>
    <geom name="table_body" class="visual" type="box" pos="0 0.02 -0.0255" size="0.40 0.32 0.025" rgba="0.72 0.58 0.42 1"/>
    <geom name="leg1" class="visual" type="box" pos="-0.37 -0.27 -0.39" size="0.02 0.02 0.34" rgba="0.35 0.27 0.2 1"/>
    <geom name="leg2" class="visual" type="box" pos="0.37 -0.27 -0.39" size="0.02 0.02 0.34" rgba="0.35 0.27 0.2 1"/>
    <geom name="leg3" class="visual" type="box" pos="-0.37 0.31 -0.39" size="0.02 0.02 0.34" rgba="0.35 0.27 0.2 1"/>
    <geom name="leg4" class="visual" type="box" pos="0.37 0.31 -0.39" size="0.02 0.02 0.34" rgba="0.35 0.27 0.2 1"/>

    <camera name="agentview" pos="0 -0.5 0.5" xyaxes="1 0 0 0 0.686 0.727" fovy="50"/>

    <!-- Cartesian end effector: the mocap body is the commanded pose, the ee
         body (three slide joints) follows it through a connect constraint. -->
    <body name="mocap" mocap="true" pos="0 -0.12 0.265"/>
    <body name="ee" pos="0 -0.12 0.265">
      <joint name="ee_x" type="slide" axis="1 0 0" damping="5"/>
      <joint name="ee_y" type="slide" axis="0 1 0" damping="5"/>
      <joint name="ee_z" type="slide" axis="0 0 1" damping="5"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.001 0.001 0.001"/>
      <geom name="palm" type="box" size="0.05 0.018 0.012" rgba="0.3 0.3 0.33 1"/>
      <geom name="wrist" class="visual" type="cylinder" pos="0 0 0.045" size="0.02 0.035" rgba="0.5 0.5 0.55 1"/>
      <site name="tcp" pos="0 0 -0.065" size="0.004" rgba="1 0 0 1" group="4"/>
      <camera name="eye_in_hand" pos="0 -0.012 -0.013" xyaxes="1 0 0 0 1 0" fovy="75"/>
      <body name="finger_l">
        <joint name="finger_l" class="finger" axis="-1 0 0"/>
        <geom name="finger_l" class="finger" pos="-0.006 0 -0.045"/>
      </body>
      <body name="finger_r">
        <joint name="finger_r" class="finger" axis="1 0 0"/>
        <geom name="finger_r" class="finger" pos="0.006 0 -0.045"/>
      </body>
    </body>

    <!-- movable objects -->
    <body name="red_cube" pos="0 -2.5 -0.73"><freejoint name="red_cube"/><geom name="red_cube" class="cube" rgba="0.85 0.12 0.1 1"/></body>
    <body name="green_cube" pos="0.2 -2.5 -0.73"><freejoint name="green_cube"/><geom name="green_cube" class="cube" rgba="0.15 0.7 0.2 1"/></body>
    <body name="blue_cube" pos="0.4 -2.5 -0.73"><freejoint name="blue_cube"/><geom name="blue_cube" class="cube" rgba="0.12 0.3 0.85 1"/></body>
    <body name="yellow_cube" pos="0.6 -2.5 -0.73"><freejoint name="yellow_cube"/><geom name="yellow_cube" class="cube" rgba="0.92 0.82 0.1 1"/></body>
    <!-- distractors (never named in an instruction) -->
    <body name="purple_cylinder" pos="0.8 -2.5 -0.73"><freejoint name="purple_cylinder"/><geom name="purple_cylinder" type="cylinder" size="0.022 0.025" mass="0.05" rgba="0.55 0.2 0.7 1"/></body>
    <body name="orange_box" pos="1.0 -2.5 -0.73"><freejoint name="orange_box"/><geom name="orange_box" type="box" size="0.03 0.015 0.015" mass="0.05" rgba="1 0.5 0.05 1"/></body>
    <body name="white_block" pos="1.2 -2.5 -0.73"><freejoint name="white_block"/><geom name="white_block" type="box" size="0.015 0.015 0.03" mass="0.05" rgba="0.92 0.92 0.9 1"/></body>

    <!-- fixtures: static (mocap) bodies placed by the environment at reset -->
    <body name="plate_left" mocap="true" pos="-1 -3 -0.75">
      <geom name="plate_left" class="static" type="cylinder" pos="0 0 0.004" size="0.065 0.004" rgba="0.93 0.93 0.95 1"/>
      <geom class="visual" type="cylinder" pos="0 0 0.0085" size="0.05 0.0005" rgba="0.82 0.82 0.86 1"/>
    </body>
    <body name="plate_right" mocap="true" pos="-1.2 -3 -0.75">
      <geom name="plate_right" class="static" type="cylinder" pos="0 0 0.004" size="0.065 0.004" rgba="0.93 0.93 0.95 1"/>
      <geom class="visual" type="cylinder" pos="0 0 0.0085" size="0.05 0.0005" rgba="0.82 0.82 0.86 1"/>
    </body>
    <body name="bowl" mocap="true" pos="-1.4 -3 -0.75">
      <geom name="bowl_base" class="static" type="cylinder" pos="0 0 0.004" size="0.068 0.004" rgba="0.5 0.55 0.62 1"/>
      <geom class="static" type="box" pos="0.072 0 0.024" euler="0 0 0" size="0.005 0.024 0.024" rgba="0.5 0.55 0.62 1"/>
      <geom class="static" type="box" pos="0.0509 0.0509 0.024" euler="0 0 0.7854" size="0.005 0.024 0.024" rgba="0.5 0.55 0.62 1"/>
      <geom class="static" type="box" pos="0 0.072 0.024" euler="0 0 1.5708" size="0.005 0.024 0.024" rgba="0.5 0.55 0.62 1"/>
      <geom class="static" type="box" pos="-0.0509 0.0509 0.024" euler="0 0 2.3562" size="0.005 0.024 0.024" rgba="0.5 0.55 0.62 1"/>
      <geom class="static" type="box" pos="-0.072 0 0.024" euler="0 0 3.1416" size="0.005 0.024 0.024" rgba="0.5 0.55 0.62 1"/>
      <geom class="static" type="box" pos="-0.0509 -0.0509 0.024" euler="0 0 3.927" size="0.005 0.024 0.024" rgba="0.5 0.55 0.62 1"/>
      <geom class="static" type="box" pos="0 -0.072 0.024" euler="0 0 4.7124" size="0.005 0.024 0.024" rgba="0.5 0.55 0.62 1"/>
      <geom class="static" type="box" pos="0.0509 -0.0509 0.024" euler="0 0 5.4978" size="0.005 0.024 0.024" rgba="0.5 0.55 0.62 1"/>
    </body>
    <body name="basket" mocap="true" pos="-1.6 -3 -0.75">
      <geom name="basket_base" class="static" type="box" pos="0 0 0.003" size="0.09 0.09 0.003" rgba="0.42 0.27 0.13 1"/>
      <geom class="static" type="box" pos="0.087 0 0.03" size="0.004 0.09 0.03" rgba="0.42 0.27 0.13 1"/>
      <geom class="static" type="box" pos="-0.087 0 0.03" size="0.004 0.09 0.03" rgba="0.42 0.27 0.13 1"/>
      <geom class="static" type="box" pos="0 0.087 0.03" size="0.09 0.004 0.03" rgba="0.42 0.27 0.13 1"/>
      <geom class="static" type="box" pos="0 -0.087 0.03" size="0.09 0.004 0.03" rgba="0.42 0.27 0.13 1"/>
    </body>
    <body name="target" mocap="true" pos="-1.8 -3 -0.75">
      <geom name="target" class="visual" type="cylinder" pos="0 0 0.0008" size="0.035 0.0008" rgba="0.3 0.9 0.4 1"/>
    </body>
    <!-- cabinet with a drawer sliding out towards -y (towards the camera) -->
    <body name="cabinet" mocap="true" pos="-2.0 -3 -0.75">
      <geom class="static" type="box" pos="0 0 0.005" size="0.1 0.08 0.005" rgba="0.45 0.33 0.24 1"/>
      <geom class="static" type="box" pos="0 0 0.115" size="0.1 0.08 0.005" rgba="0.45 0.33 0.24 1"/>
      <geom class="static" type="box" pos="-0.095 0 0.06" size="0.005 0.08 0.05" rgba="0.45 0.33 0.24 1"/>
      <geom class="static" type="box" pos="0.095 0 0.06" size="0.005 0.08 0.05" rgba="0.45 0.33 0.24 1"/>
      <geom class="static" type="box" pos="0 0.075 0.06" size="0.09 0.005 0.05" rgba="0.45 0.33 0.24 1"/>
      <body name="drawer">
        <joint name="drawer" type="slide" axis="0 -1 0" range="0 0.13" damping="4" frictionloss="0.05" armature="0.01"/>
        <geom name="drawer_bottom" type="box" pos="0 0 0.015" size="0.085 0.07 0.005" density="300" rgba="0.8 0.7 0.55 1"/>
        <geom type="box" pos="-0.08 0 0.04" size="0.005 0.07 0.025" density="300" rgba="0.8 0.7 0.55 1"/>
        <geom type="box" pos="0.08 0 0.04" size="0.005 0.07 0.025" density="300" rgba="0.8 0.7 0.55 1"/>
        <geom type="box" pos="0 0.065 0.04" size="0.085 0.005 0.025" density="300" rgba="0.8 0.7 0.55 1"/>
        <geom name="drawer_front" type="box" pos="0 -0.075 0.055" size="0.092 0.005 0.045" density="300" rgba="0.62 0.48 0.34 1"/>
        <geom name="drawer_handle" type="box" pos="0 -0.1 0.06" size="0.012 0.02 0.012" density="300" rgba="0.85 0.85 0.88 1"/>
      </body>
    </body>
    <!-- spring-loaded button -->
    <body name="button_base" mocap="true" pos="-2.2 -3 -0.75">
      <geom class="static" type="box" pos="0 0 0.015" size="0.04 0.04 0.015" rgba="0.3 0.3 0.32 1"/>
      <body name="button" pos="0 0 0.03">
        <joint name="button" type="slide" axis="0 0 1" range="-0.015 0" stiffness="300" springref="0.003" damping="1"/>
        <geom name="button_cap" type="cylinder" pos="0 0 0.01" size="0.022 0.01" mass="0.01" rgba="0.9 0.15 0.2 1"/>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="finger_l" body2="finger_r"/>
    <!-- mocap parents count as the world for MuJoCo's parent filter: exclude explicitly -->
    <exclude body1="cabinet" body2="drawer"/>
    <exclude body1="button_base" body2="button"/>
  </contact>

  <equality>
    <connect name="ee_mocap" body1="ee" body2="mocap" anchor="0 0 0" solref="0.01 1"/>
  </equality>

  <actuator>
    <position name="finger_l" joint="finger_l" kp="200" ctrlrange="0 0.05" forcerange="-15 15"/>
    <position name="finger_r" joint="finger_r" kp="200" ctrlrange="0 0.05" forcerange="-15 15"/>
  </actuator>
</mujoco>
