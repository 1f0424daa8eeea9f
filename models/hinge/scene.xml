<mujoco model="hinge scene">
  <include file="hinge.xml"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.2 0.25 0.3"
      width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 0.05" material="grid" contype="0" conaffinity="0"/>
    <geom name="bearing" type="box" pos="0 0 0.045" size="0.03 0.04 0.045" rgba="0.6 0.6 0.6 1"
      contype="0" conaffinity="0"/>
    <camera name="side" pos="0.4 -0.6 0.35" xyaxes="0.83 0.55 0 -0.2 0.3 0.93"/>
  </worldbody>
</mujoco>
