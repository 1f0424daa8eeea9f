<!-- A carriage on a horizontal rail: one slide joint, one force actuator.
     Viscous friction to the ground is the joint damping [N s/m], Coulomb
     friction the joint frictionloss [N]. The values here are the plain
     frictionless plant of the course notes (m = 1 kg); scenarios set their
     own through mujoco.MjSpec. -->
<mujoco model="sliding_mass">
  <compiler angle="radian"/>

  <!-- noslip_iterations: MuJoCo's soft friction constraint lets a mass creep
       (about 2e-4 m/s) under a force below the friction level; the noslip
       pass makes stiction hold (creep below 1e-12 m/s, see models/README.md). -->
  <option timestep="1e-3" integrator="RK4" noslip_iterations="3"/>

  <default>
    <default class="sliding_mass">
      <joint type="slide" axis="1 0 0" limited="false" damping="0" frictionloss="0"/>
      <geom type="box" contype="0" conaffinity="0" rgba="0.2 0.45 0.8 1"/>
      <motor ctrllimited="false" gear="1"/>
    </default>
  </default>

  <worldbody>
    <body name="carriage" childclass="sliding_mass" pos="0 0 0.05">
      <inertial pos="0 0 0" mass="1" diaginertia="1e-3 1e-3 1e-3"/>
      <joint name="slide"/>
      <geom name="carriage" size="0.05 0.04 0.04"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="slide" class="sliding_mass" joint="slide"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0"/>
  </keyframe>
</mujoco>
