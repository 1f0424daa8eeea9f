<!-- A rotary inertia: one disc on a hinge about the x axis, driven by a torque
     motor. Viscous friction to the ground is the joint damping [N m s/rad],
     Coulomb friction the joint frictionloss [N m]. The inertia about the axis
     is the body's (centre of mass on the axis, isotropic inertia, no armature):
     2e-3 kg m^2, the motor of two_inertia alone. Scenarios (and ffbench fit)
     set their own `inertia`, `viscous` and `coulomb` through mujoco.MjSpec. -->
<mujoco model="hinge">
  <compiler angle="radian"/>

  <option timestep="1e-3" integrator="RK4" noslip_iterations="20"/>

  <default>
    <default class="hinge">
      <joint type="hinge" axis="1 0 0" limited="false" damping="0" frictionloss="0" armature="0"/>
      <geom contype="0" conaffinity="0" density="0"/>
      <motor ctrllimited="false" gear="1"/>
    </default>
  </default>

  <worldbody>
    <!-- The rotor disc and a white marker that shows the angle. -->
    <body name="rotor" childclass="hinge" pos="0 0 0.15">
      <inertial pos="0 0 0" mass="1.5" diaginertia="2e-3 2e-3 2e-3"/>
      <joint name="hinge"/>
      <geom name="rotor" type="cylinder" fromto="-0.03 0 0 0.03 0 0" size="0.05" rgba="0.2 0.45 0.8 1"/>
      <geom name="marker" type="box" pos="0 0 0.045" size="0.031 0.006 0.008" rgba="0.95 0.95 0.95 1"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="hinge" class="hinge" joint="hinge"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0"/>
  </keyframe>
</mujoco>
