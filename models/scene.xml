<!--
  Bimanual scene: two KUKA LWR-4 arms side by side on a table, each holding a payload.
  Both arms hang under one root body ("bimanual") so that pinocchio's MJCF parser, which reads only
  the first body of <worldbody>, sees both. Floor, table and lights are plain worldbody geoms/lights.
-->
<mujoco model="bimanual_lwr4">
  <compiler angle="radian"/>
  <option timestep="0.001" integrator="implicitfast"/>

  <asset>
    <model name="lwr4" file="lwr4/lwr4.xml"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.84 0.86" rgb2="0.74 0.76 0.78" width="300" height="300"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.05"/>
  </asset>

  <worldbody>
    <light name="key" pos="1.5 -1.0 3.0" dir="-0.5 0.3 -1" directional="true"/>
    <light name="fill" pos="-1.0 1.5 2.5" dir="0.3 -0.5 -1" directional="true" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="grid" pos="0 0 -0.75"/>
    <geom name="table" type="box" size="0.45 0.7 0.375" pos="0.15 0 -0.375" rgba="0.55 0.45 0.35 1"/>
    <body name="bimanual">
      <body name="left/mount" pos="0 0.4 0">
        <attach model="lwr4" body="base" prefix="left/"/>
      </body>
      <body name="right/mount" pos="0 -0.4 0">
        <attach model="lwr4" body="base" prefix="right/"/>
      </body>
    </body>
  </worldbody>

  <keyframe>
    <!-- Mirrored, well-conditioned posture (TCPs 0.55 m ahead, 0.35 m up, 0.4 m apart, flanges down):
         per-arm condition number of the 6x6 Jacobian about 9. Order: left a1 a2 e1 a3 a4 a5 a6, right ... -->
    <key name="home" qpos="-0.35 -0.67 0 1.43 0 -1.04 -0.35  0.35 -0.67 0 1.43 0 -1.04 0.35"/>
  </keyframe>
</mujoco>
