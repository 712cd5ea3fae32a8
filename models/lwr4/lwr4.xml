<!--
  KUKA LWR-4 (7 revolute joints) with a payload held at the flange.
  Written for bimanual-cmp from the public facts in ../README.md: kinematics, limits and masses are
  KUKA's public numbers; inertias are cylinder approximations of each link (see README).
  Each joint has a link-side torque sensor (a <torque> sensor at a site on its anchor, z along its axis).
  Every name here is bare (base, link1, a1, tcp, ...): the scene attaches two copies with the prefixes
  left/ and right/.
-->
<mujoco model="lwr4">
  <compiler angle="radian"/>
  <option timestep="0.001" integrator="implicitfast"/>

  <default>
    <default class="lwr4">
      <joint limited="true" damping="0.5" armature="0.1"/>
      <motor ctrllimited="true" gear="1"/>
      <default class="visual">
        <geom type="capsule" contype="0" conaffinity="0" group="2" density="0" rgba="1 0.42 0.05 1"/>
        <default class="visual_grey">
          <geom rgba="0.45 0.47 0.5 1"/>
        </default>
      </default>
      <!-- Torque sensor sites: at each joint's anchor in the child body, z along the joint axis. -->
      <default class="torque_sensor">
        <site type="sphere" size="0.005" group="5" rgba="0 0 0 0"/>
      </default>
      <default class="wrist">
        <joint damping="0.2" armature="0.05"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" childclass="lwr4">
      <inertial pos="-0.0006 0 0.0482" mass="1.21" diaginertia="0.002702 0.002702 0.002965"/>
      <geom class="visual_grey" type="cylinder" size="0.07 0.055" pos="0 0 0.055"/>
      <body name="link1" pos="0 0 0.11">
        <joint name="a1" axis="0 0 1" range="-2.96706 2.96706"/>
        <site name="a1_torque" class="torque_sensor" zaxis="0 0 1"/>
        <inertial pos="0 0.0233 0.1181" mass="2.3" diaginertia="0.009737 0.009737 0.00414"/>
        <geom class="visual" size="0.06" fromto="0 0 0.02 0 0 0.2005"/>
        <body name="link2" pos="0 0 0.2005">
          <joint name="a2" axis="0 -1 0" range="-2.094395 2.094395"/>
          <site name="a2_torque" class="torque_sensor" zaxis="0 -1 0"/>
          <inertial pos="0 -0.0327 0.0737" mass="2.3" diaginertia="0.009737 0.009737 0.00414"/>
          <geom class="visual_grey" type="cylinder" size="0.062 0.05" quat="0.707107 0.707107 0 0"/>
          <geom class="visual" size="0.058" fromto="0 0 0.02 0 0 0.2"/>
          <body name="link3" pos="0 0 0.2">
            <joint name="e1" axis="0 0 1" range="-2.96706 2.96706"/>
            <site name="e1_torque" class="torque_sensor" zaxis="0 0 1"/>
            <inertial pos="0 -0.0233 0.1182" mass="2.3" diaginertia="0.009737 0.009737 0.00414"/>
            <geom class="visual" size="0.058" fromto="0 0 0.0 0 0 0.2"/>
            <body name="link4" pos="0 0 0.2">
              <joint name="a3" axis="0 1 0" range="-2.094395 2.094395"/>
              <site name="a3_torque" class="torque_sensor" zaxis="0 1 0"/>
              <inertial pos="0 0.0327 0.0737" mass="2.3" diaginertia="0.009737 0.009737 0.00414"/>
              <geom class="visual_grey" type="cylinder" size="0.06 0.05" quat="0.707107 0.707107 0 0"/>
              <geom class="visual" size="0.055" fromto="0 0 0.02 0 0 0.2"/>
              <body name="link5" pos="0 0 0.2">
                <joint name="a4" class="wrist" axis="0 0 1" range="-2.96706 2.96706"/>
                <site name="a4_torque" class="torque_sensor" zaxis="0 0 1"/>
                <inertial pos="0 0.0208 0.0862" mass="1.6" diaginertia="0.005813 0.005813 0.002"/>
                <geom class="visual" size="0.05" fromto="0 0 0.0 0 0 0.19"/>
                <body name="link6" pos="0 0 0.19">
                  <joint name="a5" class="wrist" axis="0 -1 0" range="-2.094395 2.094395"/>
                  <site name="a5_torque" class="torque_sensor" zaxis="0 -1 0"/>
                  <inertial pos="0 -0.0045 -0.003" mass="1.49" diaginertia="0.002173 0.002173 0.001863"/>
                  <geom class="visual_grey" type="cylinder" size="0.052 0.045" quat="0.707107 0.707107 0 0"/>
                  <body name="link7" pos="0 0 0.078">
                    <joint name="a6" class="wrist" axis="0 0 1" range="-2.96706 2.96706"/>
                    <site name="a6_torque" class="torque_sensor" zaxis="0 0 1"/>
                    <inertial pos="0 0 -0.0158" mass="0.11" diaginertia="4.77e-05 4.77e-05 8.8e-05"/>
                    <geom class="visual_grey" type="cylinder" size="0.04 0.01" pos="0 0 -0.01"/>
                    <site name="tcp" size="0.012" rgba="0.1 0.8 0.2 1"/>
                    <!-- The carried load (plant only: the controller's model deletes this body). -->
                    <body name="payload" pos="0 0 0.06">
                      <inertial pos="0 0 0" mass="2.5" diaginertia="0.003646 0.003646 0.003125"/>
                      <geom class="visual_grey" type="cylinder" size="0.05 0.05" rgba="0.2 0.25 0.3 1"/>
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
    <motor name="a1" class="lwr4" joint="a1" ctrlrange="-176 176"/>
    <motor name="a2" class="lwr4" joint="a2" ctrlrange="-176 176"/>
    <motor name="e1" class="lwr4" joint="e1" ctrlrange="-100 100"/>
    <motor name="a3" class="lwr4" joint="a3" ctrlrange="-100 100"/>
    <motor name="a4" class="lwr4" joint="a4" ctrlrange="-100 100"/>
    <motor name="a5" class="lwr4" joint="a5" ctrlrange="-38 38"/>
    <motor name="a6" class="lwr4" joint="a6" ctrlrange="-38 38"/>
  </actuator>

  <!-- The LWR-4's link-side joint torque sensors: the 3-D torque the parent body exerts on the child's
       subtree at the joint anchor, in the site frame; its z component is the joint's torque. -->
  <sensor>
    <torque name="a1" site="a1_torque"/>
    <torque name="a2" site="a2_torque"/>
    <torque name="e1" site="e1_torque"/>
    <torque name="a3" site="a3_torque"/>
    <torque name="a4" site="a4_torque"/>
    <torque name="a5" site="a5_torque"/>
    <torque name="a6" site="a6_torque"/>
  </sensor>
</mujoco>
