<!--
  Cart double pendulum with obstacle sites: a cart on a rail carrying two hinged links, the tip at the end of
  the second. Every number Python uses is read from this file by name (youla_mjx/derived.py for the
  dynamics). Modelling choices are listed in models/README.md.
-->
<mujoco model="cart_double_pendulum">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <!-- dt = T / N = 5 s / 200 samples, RK4, as in cartpole.xml. -->
  <option timestep="0.025" integrator="RK4" gravity="0 0 -9.81">
    <flag contact="disable" energy="disable"/>
  </option>

  <custom>
    <!-- Task constants of the obstacle penalty (Section 4), as in cartpole.xml. -->
    <numeric name="eps_safe" data="0.05"/>
    <numeric name="kappa" data="20"/>
    <numeric name="beta" data="1"/>
    <!-- LQR weights, state order (slider, hinge1, hinge2, slider_dot, hinge1_dot, hinge2_dot), and R. -->
    <numeric name="lqr_q" data="10 100 100 1 1 1"/>
    <numeric name="lqr_r" data="0.1"/>
  </custom>

  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
    <site type="sphere"/>
  </default>

  <worldbody>
    <light pos="0 -4 4" dir="0 1 -1"/>
    <geom name="rail" type="capsule" fromto="-3.5 0 0 1.5 0 0" size="0.01" rgba="0.4 0.4 0.4 1"/>
    <!-- Obstacles are circles in the x-z plane: centre = site pos (x, z), radius = site size[0]. -->
    <site name="obstacle1" pos="-1.5 0 1.0" size="0.1" rgba="0.85 0.2 0.2 0.6"/>
    <site name="obstacle2" pos="-2.0 0 0.9" size="0.1" rgba="0.85 0.2 0.2 0.6"/>
    <!-- Goal: the tip at the upright equilibrium x = 0. -->
    <site name="goal" pos="0 0 1.0" size="0.03" rgba="0.2 0.8 0.2 1"/>

    <body name="cart" pos="0 0 0">
      <!-- Unlimited slider with viscous damping (N s/m). -->
      <joint name="slider" type="slide" axis="1 0 0" damping="0.1"/>
      <inertial pos="0 0 0" mass="1.0" diaginertia="1e-3 1e-3 1e-3"/>
      <geom name="cart" type="box" size="0.1 0.05 0.05" rgba="0.3 0.5 0.8 1"/>
      <body name="link1" pos="0 0 0">
        <!-- Hinge about +y: a positive angle moves the link's end toward +x; 0 is upright. -->
        <joint name="hinge1" type="hinge" axis="0 1 0" damping="0.01"/>
        <!-- Point mass at the link's end on a massless rod (diaginertia cannot be zero). -->
        <inertial pos="0 0 0.5" mass="0.3" diaginertia="1e-15 1e-15 1e-15"/>
        <geom name="rod1" type="capsule" fromto="0 0 0 0 0 0.5" size="0.01" rgba="0.8 0.7 0.3 1"/>
        <body name="link2" pos="0 0 0.5">
          <!-- Angle relative to link1: the second link's absolute angle is hinge1 + hinge2. -->
          <joint name="hinge2" type="hinge" axis="0 1 0" damping="0.01"/>
          <inertial pos="0 0 0.5" mass="0.3" diaginertia="1e-15 1e-15 1e-15"/>
          <geom name="rod2" type="capsule" fromto="0 0 0 0 0 0.5" size="0.01" rgba="0.7 0.6 0.3 1"/>
          <site name="tip" pos="0 0 0.5" size="0.03" rgba="0.9 0.6 0.1 1"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- Horizontal force on the cart, u in newtons (gear 1, no control limits). -->
    <motor name="force" joint="slider" gear="1"/>
  </actuator>
</mujoco>
