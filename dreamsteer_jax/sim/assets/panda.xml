<!--
  Franka Emika Panda on a table, built from primitive geoms for MJX.

  Kinematics follow Franka's modified DH parameters (Craig convention):
    joint  a_{i-1}   d_i     alpha_{i-1}
    1      0         0.333   0
    2      0         0       -pi/2
    3      0         0.316   pi/2
    4      0.0825    0       pi/2
    5     -0.0825    0.384   -pi/2
    6      0         0       pi/2
    7      0.088     0       pi/2
    flange 0         0.107   0
  Each link body sits at RotX(alpha) @ (a, 0, d) with orientation RotX(alpha) in its parent and
  rotates about its local z. At q = 0 the flange is at (0.088, 0, 0.926).
  The hand is rotated -pi/4 about the flange z (as on the real robot); the site `ee` lies between
  the finger pads, 0.1034 m below the flange along the hand z.

  Contacts: every geom here has contype = conaffinity = 0; scene.py adds explicit <pair>s
  (pads vs objects, pads vs table, objects vs table/receptacles/each other). Arm geoms are
  visual only. The renderer draws geom groups 0-2.
-->
<mujoco model="panda_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="6" ls_iterations="8" integrator="implicitfast" cone="pyramidal"/>

  <default>
    <geom contype="0" conaffinity="0"/>
    <default class="arm">
      <joint armature="0.1" damping="1.0"/>
      <geom type="capsule" group="1" rgba="0.92 0.92 0.94 1"/>
      <default class="arm_dark">
        <geom rgba="0.25 0.25 0.28 1"/>
      </default>
    </default>
    <default class="finger">
      <joint type="slide" range="0 0.04" armature="0.05" damping="2.0"/>
      <geom type="box" group="1" rgba="0.2 0.2 0.22 1"/>
    </default>
    <default class="pad">
      <geom type="box" group="0" rgba="0.08 0.08 0.08 1"/>
    </default>
  </default>

  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.42 0.3" rgb2="0.5 0.38 0.27" width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="8 8" rgba="0.6 0.46 0.33 1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0.4 0 1.6" dir="0 0 -1" directional="false"/>
    <geom name="table" type="plane" size="1.5 1.5 0.05" pos="0 0 0" material="table" rgba="0.62 0.48 0.34 1" group="0"/>

    <body name="link0">
      <geom class="arm" type="cylinder" size="0.07 0.05" pos="0 0 0.05"/>
      <geom class="arm_dark" type="box" size="0.09 0.09 0.005" pos="-0.02 0 0.005"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial pos="0.003875 0.002081 -0.04762" mass="4.970684" diaginertia="0.70337 0.70661 0.0091170"/>
        <joint name="joint1" class="arm" axis="0 0 1" range="-2.8973 2.8973"/>
        <geom class="arm" size="0.065" fromto="0 0 -0.23 0 0 -0.05"/>
        <geom class="arm" size="0.06" fromto="0 0 -0.03 0 0 0.03"/>
        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <inertial pos="-0.003141 -0.02872 0.003495" mass="0.646926" diaginertia="0.0079620 0.028110 0.025995"/>
          <joint name="joint2" class="arm" axis="0 0 1" range="-1.7628 1.7628"/>
          <geom class="arm" size="0.06" fromto="0 0 -0.05 0 0 0.05"/>
          <geom class="arm" size="0.055" fromto="0 0 0 0 -0.2 0"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
            <inertial pos="0.027518 0.039252 -0.066502" mass="3.228604" diaginertia="0.037242 0.036155 0.010830"/>
            <joint name="joint3" class="arm" axis="0 0 1" range="-2.8973 2.8973"/>
            <geom class="arm" size="0.055" fromto="0 0 -0.12 0 0 -0.03"/>
            <geom class="arm" size="0.05" fromto="0 0 0 0.0825 0 0"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial pos="-0.05317 0.104419 0.027454" mass="3.587895" diaginertia="0.025853 0.019552 0.028323"/>
              <joint name="joint4" class="arm" axis="0 0 1" range="-3.0718 -0.0698"/>
              <geom class="arm_dark" size="0.055" fromto="0 0 -0.05 0 0 0.05"/>
              <geom class="arm" size="0.05" fromto="0 0 0 -0.0825 0.08 0"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
                <inertial pos="-0.011953 0.041065 -0.038437" mass="1.225946" diaginertia="0.035549 0.029474 0.008627"/>
                <joint name="joint5" class="arm" axis="0 0 1" range="-2.8973 2.8973"/>
                <geom class="arm" size="0.05" fromto="0 0 -0.3 0 0 -0.02"/>
                <geom class="arm" size="0.04" fromto="0 0.06 -0.2 0 0.06 -0.04"/>
                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <inertial pos="0.060149 -0.014117 -0.010517" mass="1.666555" diaginertia="0.001964 0.004354 0.005433"/>
                  <joint name="joint6" class="arm" axis="0 0 1" range="-0.0175 3.7525"/>
                  <geom class="arm" size="0.05" fromto="0 0 -0.04 0 0 0.04"/>
                  <geom class="arm" size="0.04" fromto="0 0 0 0.088 0 0"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                    <inertial pos="0.010517 -0.004252 0.061597" mass="0.735522" diaginertia="0.012516 0.010027 0.004815"/>
                    <joint name="joint7" class="arm" axis="0 0 1" range="-2.8973 2.8973"/>
                    <geom class="arm_dark" size="0.045" fromto="0 0 -0.03 0 0 0.08"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <inertial pos="-0.01 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom class="arm" type="box" size="0.03 0.1 0.028" pos="0 0 0.03"/>
                      <geom class="arm" type="cylinder" size="0.04 0.01" pos="0 0 0.005"/>
                      <camera name="wrist" pos="-0.075 0 0.03" xyaxes="0 -1 0 -0.970 0 0.243" fovy="75"/>
                      <site name="ee" pos="0 0 0.1034" size="0.006" group="4" rgba="1 0 0 1"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 0.01 0.03" mass="0.05" diaginertia="1e-5 1e-5 5e-6"/>
                        <joint name="finger_left" class="finger" axis="0 1 0"/>
                        <geom class="finger" size="0.01 0.009 0.018" pos="0 0.016 0.018"/>
                        <geom name="pad_left" class="pad" size="0.0095 0.006 0.011" pos="0 0.006 0.0445"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 -0.01 0.03" mass="0.05" diaginertia="1e-5 1e-5 5e-6"/>
                        <joint name="finger_right" class="finger" axis="0 -1 0"/>
                        <geom class="finger" size="0.01 0.009 0.018" pos="0 -0.016 0.018"/>
                        <geom name="pad_right" class="pad" size="0.0095 0.006 0.011" pos="0 -0.006 0.0445"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="act1" joint="joint1" kp="4500" kv="140" forcerange="-87 87" ctrlrange="-2.8973 2.8973"/>
    <position name="act2" joint="joint2" kp="4500" kv="140" forcerange="-87 87" ctrlrange="-1.7628 1.7628"/>
    <position name="act3" joint="joint3" kp="3500" kv="105" forcerange="-87 87" ctrlrange="-2.8973 2.8973"/>
    <position name="act4" joint="joint4" kp="3500" kv="105" forcerange="-87 87" ctrlrange="-3.0718 -0.0698"/>
    <position name="act5" joint="joint5" kp="2000" kv="40" forcerange="-40 40" ctrlrange="-2.8973 2.8973"/>
    <position name="act6" joint="joint6" kp="2000" kv="40" forcerange="-40 40" ctrlrange="-0.0175 3.7525"/>
    <position name="act7" joint="joint7" kp="2000" kv="40" forcerange="-40 40" ctrlrange="-2.8973 2.8973"/>
    <position name="act_finger_left" joint="finger_left" kp="300" kv="6" forcerange="-15 15" ctrlrange="0 0.04"/>
    <position name="act_finger_right" joint="finger_right" kp="300" kv="6" forcerange="-15 15" ctrlrange="0 0.04"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 -0.785398 0 -2.356194 0 1.570796 0.785398 0.04 0.04"
         ctrl="0 -0.785398 0 -2.356194 0 1.570796 0.785398 0.04 0.04"/>
  </keyframe>
</mujoco>
