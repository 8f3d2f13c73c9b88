<mujoco>
  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="1280" offheight="960"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3" width="512" height="512" mark="edge" markrgb="0.5 0.5 0.5"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance="0.1"/>
    <material name="body" rgba="0.8 0.6 0.4 1"/>
    <material name="foot" rgba="0.3 0.3 0.35 1"/>
    <material name="site" rgba="0.9 0.1 0.1 1"/>
  </asset>
  <worldbody>
    <light name="top" pos="0 -2 4" dir="0 0.5 -1"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="3" friction="1 0.005 0.0001"/>
    <camera name="side" pos="0.2 -3.6 0.8" xyaxes="1 0 0 0 0 1"/>
  </worldbody>
</mujoco>
