<!-- Test scene for dreamsteer_jax.sim.render: every primitive geom type, filtered geoms,
     two fixed cameras, a straight-down camera over empty floor and a camera on a moving body.
     Collisions are off: the tests only need kinematics (mjx.forward). -->
<mujoco model="render_test_scene">
  <option gravity="0 0 0"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <asset>
    <material name="floor_mat" rgba="0.55 0.5 0.45 1"/>
  </asset>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.05" material="floor_mat"/>
    <geom name="box" type="box" pos="0 0 0.05" size="0.05 0.05 0.05" euler="0 0 30" rgba="0.85 0.3 0.2 1"/>
    <geom name="sphere" type="sphere" pos="0.2 -0.15 0.06" size="0.06" rgba="0.2 0.4 0.9 1"/>
    <geom name="capsule" type="capsule" pos="-0.15 0.2 0.04" size="0.035 0.08" euler="90 0 30" rgba="0.2 0.8 0.3 1"/>
    <geom name="cylinder" type="cylinder" pos="-0.2 -0.15 0.07" size="0.05 0.07" rgba="0.9 0.85 0.2 1"/>
    <geom name="ellipsoid" type="ellipsoid" pos="0.15 0.22 0.06" size="0.09 0.05 0.06" euler="0 0 45" rgba="0.8 0.3 0.8 1"/>
    <geom name="tall_box" type="box" pos="-0.05 -0.3 0.1" size="0.03 0.06 0.1" euler="0 0 -20" rgba="0.2 0.8 0.85 1"/>
    <!-- Must never be drawn: group 3 (collision-only convention) and alpha 0. -->
    <geom name="hidden_group3" type="box" pos="0 0 0.3" size="0.3 0.3 0.02" group="3" rgba="1 1 1 1"/>
    <geom name="hidden_alpha0" type="sphere" pos="0 0 0.2" size="0.08" rgba="1 1 1 0"/>
    <camera name="left" pos="0.95 -0.75 0.75" xyaxes="0.6196 0.7849 0 -0.3801 0.3001 0.8749" fovy="45"/>
    <camera name="right" pos="0.95 0.75 0.75" xyaxes="-0.6196 0.7849 0 -0.3801 -0.3001 0.8749" fovy="50"/>
    <camera name="down" pos="1.5 1.5 0.8" xyaxes="1 0 0 0 1 0" fovy="45"/>
    <body name="marker" pos="0.25 0.2 0.1">
      <freejoint/>
      <geom name="marker" type="sphere" size="0.03" rgba="1 0 0 1"/>
    </body>
    <body name="hand" pos="0.1 -0.1 0.5">
      <joint name="hand_x" type="slide" axis="1 0 0"/>
      <joint name="hand_y" type="slide" axis="0 1 0"/>
      <joint name="hand_z" type="slide" axis="0 0 1"/>
      <joint name="hand_yaw" type="hinge" axis="0 0 1"/>
      <geom name="palm" type="box" pos="0 0 0.03" size="0.05 0.02 0.02" rgba="0.3 0.3 0.3 1"/>
      <geom name="finger_l" type="capsule" pos="0 0.035 -0.05" size="0.01 0.025" rgba="0.95 0.95 0.95 1"/>
      <geom name="finger_r" type="capsule" pos="0 -0.035 -0.05" size="0.01 0.025" rgba="0.95 0.95 0.95 1"/>
      <camera name="wrist" pos="0 0 0" xyaxes="1 0 0 0 1 0" fovy="60"/>
    </body>
  </worldbody>
</mujoco>
