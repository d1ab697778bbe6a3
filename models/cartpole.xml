<!--
  Cart-pole with obstacle sites: the single source of truth for the physics and the task geometry
  of youla_mjx. Every number Python uses is read from this file by name (youla_mjx/model.py).
  Modelling choices are listed in models/README.md.
-->
<mujoco model="cartpole">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <!-- dt = T / N = 5 s / 200 samples; RK4 so that MuJoCo and the analytic RK4 model take the same step. -->
  <option timestep="0.025" integrator="RK4" gravity="0 0 -9.81">
    <flag contact="disable" energy="disable"/>
  </option>

  <custom>
    <!-- Task constants that MJCF has no field for (obstacle penalty of Section 4). -->
    <numeric name="eps_safe" data="0.05"/>
    <numeric name="kappa" data="20"/>
    <numeric name="beta" data="1"/>
  </custom>

  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
    <site type="sphere"/>
  </default>

  <worldbody>
    <light pos="0 -4 4" dir="0 1 -1"/>
    <geom name="rail" type="capsule" fromto="-3.5 0 0 1.5 0 0" size="0.01" rgba="0.4 0.4 0.4 1"/>
    <!-- Obstacles are circles in the x-z plane: centre = site pos (x, z), radius = site size[0]. -->
    <site name="obstacle1" pos="-1.5 0 0.5" size="0.1" rgba="0.85 0.2 0.2 0.6"/>
    <site name="obstacle2" pos="-2.0 0 0.4" size="0.1" rgba="0.85 0.2 0.2 0.6"/>
    <!-- Goal: the tip at the upright equilibrium x = 0. -->
    <site name="goal" pos="0 0 0.5" size="0.03" rgba="0.2 0.8 0.2 1"/>

    <body name="cart" pos="0 0 0">
      <!-- Unlimited slider with viscous damping b (N s/m). -->
      <joint name="slider" type="slide" axis="1 0 0" damping="0.1"/>
      <inertial pos="0 0 0" mass="1.0" diaginertia="1e-3 1e-3 1e-3"/>
      <geom name="cart" type="box" size="0.1 0.05 0.05" rgba="0.3 0.5 0.8 1"/>
      <body name="pole" pos="0 0 0">
        <!-- Hinge about +y: a positive angle moves the tip toward +x, tip = (p + L sin th, L cos th). -->
        <joint name="hinge" type="hinge" axis="0 1 0"/>
        <!-- Point mass m at distance L on a massless rod (diaginertia cannot be zero). -->
        <inertial pos="0 0 0.5" mass="0.3" diaginertia="1e-15 1e-15 1e-15"/>
        <geom name="rod" type="capsule" fromto="0 0 0 0 0 0.5" size="0.01" rgba="0.8 0.7 0.3 1"/>
        <site name="tip" pos="0 0 0.5" size="0.03" rgba="0.9 0.6 0.1 1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- Horizontal force on the cart, u in newtons (gear 1, no control limits). -->
    <motor name="force" joint="slider" gear="1"/>
  </actuator>
</mujoco>
