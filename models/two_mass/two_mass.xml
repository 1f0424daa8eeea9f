<!-- Two masses on a rail joined by a spring-damper: the motor mass A carries
     the force actuator and the friction to the ground (joint damping [N s/m],
     joint frictionloss [N]); the load mass B hangs on A through the spring.
     The spring is a fixed tendon over both slide joints, length x_b - x_a,
     with stiffness [N/m] and damping [N s/m] and rest length 0.
     Values: the handbook's two-mass case (m_a 1 kg, m_b 0.5 kg, k 15 N/m,
     c 0.3 N s/m), without friction; scenarios set their own. -->
<mujoco model="two_mass">
  <compiler angle="radian"/>

  <option timestep="1e-3" integrator="RK4" noslip_iterations="3"/>

  <default>
    <default class="two_mass">
      <joint type="slide" axis="1 0 0" limited="false" damping="0" frictionloss="0"/>
      <geom type="box" contype="0" conaffinity="0"/>
      <motor ctrllimited="false" gear="1"/>
      <default class="motor_side">
        <geom rgba="0.2 0.45 0.8 1"/>
      </default>
      <default class="load_side">
        <geom rgba="0.85 0.45 0.15 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="mass_a" childclass="two_mass" pos="0 0 0.05">
      <inertial pos="0 0 0" mass="1" diaginertia="1e-3 1e-3 1e-3"/>
      <joint name="slide_a"/>
      <geom name="mass_a" class="motor_side" size="0.05 0.04 0.04"/>
    </body>
    <!-- Drawn 0.3 m ahead of A; both joint positions are 0 at rest. -->
    <body name="mass_b" childclass="two_mass" pos="0.3 0 0.05">
      <inertial pos="0 0 0" mass="0.5" diaginertia="1e-3 1e-3 1e-3"/>
      <joint name="slide_b"/>
      <geom name="mass_b" class="load_side" size="0.04 0.035 0.035"/>
    </body>
  </worldbody>

  <tendon>
    <fixed name="spring" stiffness="15" damping="0.3" springlength="0">
      <joint joint="slide_a" coef="-1"/>
      <joint joint="slide_b" coef="1"/>
    </fixed>
  </tendon>

  <actuator>
    <motor name="slide_a" class="two_mass" joint="slide_a"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0"/>
  </keyframe>
</mujoco>
