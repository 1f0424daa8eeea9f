<!-- A SCARA-like robot after the handbook's Fig. 10.8 (chapter 10): a base
     column 1000 mm high, a first arm of 500 mm about a vertical axis
     (joint "shoulder"), a second arm of 400 mm about a vertical axis, hung
     60 mm below the first (joint "elbow"), and a vertical quill (prismatic
     joint "quill", positive up) whose tool point "tool" is 300 mm below the
     second arm. Each joint: a plain motor (torque [N m] or force [N], gear
     1: the drive's gearbox is folded into the joint values), viscous
     friction (damping) and Coulomb friction (frictionloss), and the
     reflected rotor inertia of its drive (armature). Gravity acts on the
     quill only (the rotary axes are vertical). Masses and inertias: see
     README.md. Joint positions are 0 at the home pose: both arms along +x,
     the tool point at (0.9, 0, 0.64) m. Friction is a stiff constraint
     (solreffriction at twice the step, solimpfriction at MuJoCo's largest
     impedance) so that, with ffbench's noslip passes, the coupled arms stick
     at rest: MuJoCo's soft default lets the shoulder creep 8e-6 rad/s. -->
<mujoco model="scara">
  <compiler angle="radian"/>

  <option timestep="1e-3" integrator="RK4" noslip_iterations="20" gravity="0 0 -9.81"/>

  <default>
    <default class="scara">
      <joint limited="false" solreffriction="0.002 1" solimpfriction="0.9999 0.9999 0.001 0.5 2"/>
      <geom contype="0" conaffinity="0"/>
      <motor ctrllimited="false" gear="1"/>
    </default>
  </default>

  <worldbody>
    <body name="column" childclass="scara">
      <geom name="column" type="cylinder" pos="0 0 0.5" size="0.1 0.5" rgba="0.55 0.55 0.6 1"/>
      <!-- First arm: 500 mm, about the column's vertical axis. -->
      <body name="arm1" pos="0 0 1.0">
        <inertial pos="0.25 0 0" mass="6" diaginertia="0.006 0.128 0.128"/>
        <joint name="shoulder" type="hinge" axis="0 0 1" damping="2" frictionloss="2" armature="0.02"/>
        <geom name="arm1" type="box" pos="0.25 0 0" size="0.27 0.05 0.03" rgba="0.2 0.45 0.8 1"/>
        <!-- Second arm: 400 mm, 60 mm below the first; its inertial includes the quill's drive at its end. -->
        <body name="arm2" pos="0.5 0 -0.06">
          <inertial pos="0.22 0 0" mass="4" diaginertia="0.003 0.06 0.06"/>
          <joint name="elbow" type="hinge" axis="0 0 1" damping="1" frictionloss="1" armature="0.01"/>
          <geom name="arm2" type="box" pos="0.2 0 0" size="0.23 0.04 0.025" rgba="0.85 0.45 0.15 1"/>
          <!-- Quill: slides vertically at the end of the second arm; the tool point 300 mm below the arm. -->
          <body name="quill" pos="0.4 0 0">
            <inertial pos="0 0 -0.1" mass="2" diaginertia="0.025 0.025 0.0003"/>
            <joint name="quill" type="slide" axis="0 0 1" damping="20" frictionloss="5" armature="0.5"/>
            <geom name="quill" type="cylinder" pos="0 0 -0.1" size="0.015 0.2" rgba="0.7 0.7 0.75 1"/>
            <site name="tool" pos="0 0 -0.3" size="0.01" rgba="1 0.2 0.2 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder" class="scara" joint="shoulder"/>
    <motor name="elbow" class="scara" joint="elbow"/>
    <motor name="quill" class="scara" joint="quill"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0 0"/>
  </keyframe>
</mujoco>
