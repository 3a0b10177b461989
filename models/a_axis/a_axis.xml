<!--
  A-axis of a five-axis CNC milling head (Zhao, Shi & Huang 2016, Control Eng. Practice 53).
  Siemens 1FT7105 servo motor -> 2:1 timing belt -> dual-lead worm -> 90:1 gear on the A-axis
  shaft, which carries the spindle box with its motorized spindle.

  Frame: world z up. The A-axis is the world +y axis through (0, 0, 1). At theta = 0 the spindle
  and the load block point along world +x; positive theta tilts the spindle down.

  Inertias are explicit (inertiafromgeom="false"): geoms are visual only and never change them.
  Every rotating part has its centre of mass on its own spin axis and its Table 4 inertia about
  that axis. A-axis-side bodies are world-aligned, so their spin axis is local y; motor-side
  bodies (static here: the twin reflects their inertia onto the joint as armature) spin about
  their local z. Sources of every number: README.md.
-->
<mujoco model="a_axis">
  <compiler angle="degree" inertiafromgeom="false" autolimits="true"/>
  <option integrator="RK4" timestep="0.005" gravity="0 0 -9.80665"/>

  <custom>
    <numeric name="i_b" data="2"/>
    <numeric name="i_wg" data="90"/>
    <numeric name="alpha_deg" data="20"/>
    <numeric name="lambda_deg" data="5"/>
    <numeric name="r_w" data="0.04"/>
    <numeric name="r_g" data="0.18"/>
    <numeric name="mu_s" data="0.15"/>
  </custom>

  <default>
    <!-- no contacts anywhere: the model has no collisions to resolve, and stepping is faster -->
    <geom contype="0" conaffinity="0" group="1"/>
  </default>

  <worldbody>
    <site name="axis_ref" pos="0 0 1" size="0.01" rgba="1 0 1 1"/>

    <!-- frame: base, two columns with the A-axis bearings, worm and motor brackets -->
    <body name="support">
      <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>
      <geom name="base" type="box" pos="0 0.05 0.04" size="0.45 0.6 0.04" rgba="0.35 0.37 0.40 1"/>
      <geom name="column_left" type="box" pos="0 -0.275 0.56" size="0.12 0.025 0.48" rgba="0.45 0.47 0.50 1"/>
      <geom name="column_right" type="box" pos="0 0.275 0.56" size="0.12 0.025 0.48" rgba="0.45 0.47 0.50 1"/>
      <geom name="bearing_left" type="cylinder" fromto="0 -0.31 1  0 -0.24 1" size="0.13" rgba="0.30 0.30 0.33 1"/>
      <geom name="bearing_right" type="cylinder" fromto="0 0.24 1  0 0.31 1" size="0.13" rgba="0.30 0.30 0.33 1"/>
      <geom name="worm_bracket" type="box" pos="0 0.35 0.70" size="0.22 0.05 0.015" rgba="0.45 0.47 0.50 1"/>
      <geom name="worm_bearing_front" type="box" pos="0.20 0.40 0.745" size="0.025 0.05 0.045" rgba="0.30 0.30 0.33 1"/>
      <geom name="worm_bearing_back" type="box" pos="-0.20 0.40 0.745" size="0.025 0.05 0.045" rgba="0.30 0.30 0.33 1"/>
      <geom name="motor_flange" type="box" pos="-0.22 0.39 0.48" size="0.01 0.10 0.10" rgba="0.45 0.47 0.50 1"/>

      <!-- motor side: static in MuJoCo, spin axis = local z = world +x (parallel shafts) -->
      <body name="worm" pos="0 0.40 0.78" zaxis="1 0 0">
        <inertial pos="0 0 0" mass="12" diaginertia="0.095 0.095 0.009729"/>
        <geom name="worm_thread" type="cylinder" size="0.04 0.15" rgba="0.80 0.55 0.20 1"/>
        <geom name="worm_shaft" type="cylinder" fromto="0 0 -0.32  0 0 0.22" size="0.02" rgba="0.70 0.70 0.72 1"/>
      </body>
      <body name="big_pulley" pos="-0.30 0.40 0.78" zaxis="1 0 0">
        <inertial pos="0 0 0" mass="2.7" diaginertia="0.0100 0.0100 0.019434"/>
        <geom name="big_pulley_disc" type="cylinder" size="0.12 0.02" rgba="0.20 0.45 0.80 1"/>
      </body>
      <body name="small_pulley" pos="-0.30 0.40 0.48" zaxis="1 0 0">
        <inertial pos="0 0 0" mass="0.64" diaginertia="0.00060 0.00060 0.001146"/>
        <geom name="small_pulley_disc" type="cylinder" size="0.06 0.02" rgba="0.20 0.65 0.90 1"/>
      </body>
      <body name="expansion_sleeve" pos="-0.255 0.40 0.48" zaxis="1 0 0">
        <inertial pos="0 0 0" mass="0.6" diaginertia="0.00052 0.00052 0.000879"/>
        <geom name="expansion_sleeve_ring" type="cylinder" size="0.05 0.025" rgba="0.85 0.75 0.20 1"/>
      </body>
      <body name="motor_rotor" pos="0 0.40 0.48" zaxis="1 0 0">
        <inertial pos="0 0 0" mass="12" diaginertia="0.071 0.071 0.0178"/>
        <geom name="motor_rotor_core" type="cylinder" size="0.055 0.125" rgba="0.70 0.30 0.20 1"/>
        <geom name="motor_shaft" type="cylinder" fromto="0 0 -0.32  0 0 0.18" size="0.019" rgba="0.70 0.70 0.72 1"/>
      </body>

      <body name="motor_housing" pos="0 0.40 0.48">
        <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>
        <geom name="motor_housing_shell" type="box" size="0.20 0.09 0.09" rgba="0.15 0.20 0.25 0.35"/>
      </body>

      <!-- timing belt in the x = -0.30 plane: two straight spans (external tangents) and the wraps -->
      <body name="belt">
        <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>
        <geom name="belt_span_inner" type="capsule" fromto="-0.30 0.2824 0.756  -0.30 0.3412 0.468" size="0.006" rgba="0.10 0.10 0.10 1"/>
        <geom name="belt_span_outer" type="capsule" fromto="-0.30 0.5176 0.756  -0.30 0.4588 0.468" size="0.006" rgba="0.10 0.10 0.10 1"/>
        <geom name="belt_wrap_big" type="cylinder" fromto="-0.315 0.40 0.78  -0.285 0.40 0.78" size="0.126" rgba="0.10 0.10 0.10 1"/>
        <geom name="belt_wrap_small" type="cylinder" fromto="-0.315 0.40 0.48  -0.285 0.40 0.48" size="0.066" rgba="0.10 0.10 0.10 1"/>
      </body>

      <!-- hydraulic locking mechanism on the left (-y) end of the shaft -->
      <body name="locking_mechanism" pos="0 -0.42 1">
        <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>
        <geom name="lock_caliper_top" type="box" pos="0 0 0.19" size="0.06 0.05 0.05" rgba="0.80 0.15 0.15 1"/>
        <geom name="lock_caliper_bottom" type="box" pos="0 0 -0.19" size="0.06 0.05 0.05" rgba="0.80 0.15 0.15 1"/>
        <geom name="lock_cylinder" type="cylinder" fromto="0 -0.09 0  0 -0.04 0" size="0.11" rgba="0.80 0.15 0.15 1"/>
      </body>

      <!-- RCN228 reading head on the right (+y) end of the shaft -->
      <body name="encoder_head" pos="0 0.50 1.135">
        <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>
        <geom name="encoder_head_box" type="box" size="0.03 0.02 0.02" rgba="0.10 0.70 0.30 1"/>
      </body>
    </body>

    <!-- the moving A-axis side; the body frame is world-aligned, so every spin axis is local y -->
    <body name="gear" pos="0 0 1">
      <joint name="a_axis" type="hinge" axis="0 1 0" pos="0 0 0" range="-120 30" limited="true"/>
      <inertial pos="0 0.40 0" mass="6" diaginertia="0.041 0.07908 0.041"/>
      <geom name="gear_wheel" type="cylinder" fromto="0 0.38 0  0 0.42 0" size="0.18" rgba="0.75 0.55 0.25 1"/>
      <geom name="gear_hub" type="cylinder" fromto="0 0.36 0  0 0.44 0" size="0.09" rgba="0.60 0.45 0.20 1"/>

      <body name="spindle_box">
        <inertial pos="0 0 0" mass="150" diaginertia="2.8 6.60 6.2"/>
        <geom name="spindle_box_shell" type="box" size="0.30 0.20 0.18" rgba="0.85 0.85 0.80 1"/>
        <geom name="spindle" type="cylinder" fromto="0.30 0 0  0.43 0 0" size="0.07" rgba="0.60 0.62 0.68 1"/>
      </body>
      <body name="support_shaft">
        <inertial pos="0 0 0" mass="60" diaginertia="6.5 0.525368 6.5"/>
        <geom name="shaft_left" type="cylinder" fromto="0 -0.50 0  0 -0.20 0" size="0.10" rgba="0.55 0.58 0.62 1"/>
        <geom name="shaft_right" type="cylinder" fromto="0 0.20 0  0 0.52 0" size="0.10" rgba="0.55 0.58 0.62 1"/>
        <geom name="shaft_flange_left" type="cylinder" fromto="0 -0.23 0  0 -0.20 0" size="0.17" rgba="0.50 0.52 0.56 1"/>
        <geom name="shaft_flange_right" type="cylinder" fromto="0 0.20 0  0 0.23 0" size="0.17" rgba="0.50 0.52 0.56 1"/>
      </body>
      <body name="brake_fixed">
        <inertial pos="0 -0.42 0" mass="9.5" diaginertia="0.096 0.189 0.096"/>
        <geom name="brake_disc" type="cylinder" fromto="0 -0.44 0  0 -0.40 0" size="0.20" rgba="0.95 0.45 0.10 1"/>
      </body>
      <body name="encoder_scale">
        <!-- not in Table 4: massless -->
        <inertial pos="0 0.50 0" mass="0" diaginertia="0 0 0"/>
        <geom name="encoder_scale_ring" type="cylinder" fromto="0 0.495 0  0 0.505 0" size="0.11" rgba="0.20 0.90 0.40 1"/>
      </body>
      <body name="load_block" pos="0.5 0 0" gravcomp="1">
        <!-- 20 kg steel cube, edge 0.137 m; its weight enters through the `load` actuator -->
        <inertial pos="0 0 0" mass="20" diaginertia="0.0626 0.0626 0.0626"/>
        <geom name="load_block_cube" type="box" size="0.0685 0.0685 0.0685" rgba="0.20 0.20 0.85 1"/>
        <site name="load_site" pos="0 0 0" size="0.012" rgba="1 1 0 1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- ctrl = motor torque tau_m (Nm); gear i_b*i_wg, rewritten by the plant per mesh mode -->
    <motor name="motor" joint="a_axis" gear="180" ctrllimited="true" ctrlrange="-50 50"/>
    <!-- world-fixed downward force at the block's COM (bias m g, set by the plant) -->
    <general name="load" site="load_site" refsite="axis_ref" gear="0 0 -1 0 0 0"
             gainprm="0" biastype="affine" biasprm="0 0 0"/>
    <!-- ctrl = external cutting torque on the gear (Nm) -->
    <general name="cutting" joint="a_axis" gainprm="1"/>
  </actuator>

  <sensor>
    <jointpos name="theta" joint="a_axis"/>
    <jointvel name="theta_dot" joint="a_axis"/>
    <actuatorfrc name="tau_m" actuator="motor"/>
  </sensor>
</mujoco>
