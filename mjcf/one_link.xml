<mujoco model="one_link">
  <!-- mjbalance one_link: ankle strategy: one rigid link on the foot, actuated ankle
       Numbers and their sources: mjcf/README.md. Sign rule: every hinge turns about -y,
       positive = the child link's upper end moves backward (-x). -->
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <include file="common/options.xml"/>
  <include file="common/scene.xml"/>
  <worldbody>
    <body name="foot" childclass="foot" pos="0 0 0.08">
      <joint name="root_x" type="slide" axis="1 0 0"/>
      <joint name="root_z" type="slide" axis="0 0 1"/>
      <joint name="root_pitch" type="hinge" axis="0 -1 0"/>
      <inertial pos="0 0 -0.04" mass="1" diaginertia="0.0054 0.0054 0.0054"/>
      <geom name="sole" type="box" size="0.12 0.05 0.04" pos="0 0 -0.04"/>
      <camera name="track" mode="trackcom" pos="0.2 -3.6 0.72" xyaxes="1 0 0 0 0 1"/>
      <body name="body">
        <joint name="ankle" class="hinge" range="-0.52 0.79"/>
        <inertial pos="0 0 0.748454" mass="48.97" diaginertia="5.77289 5.77289 0.24485"/>
        <geom name="body" type="capsule" fromto="0 0 0.06 0 0 1.254" size="0.06"/>
        <site name="hip" pos="0 0 0.653"/>
        <site name="chest" pos="0 0 1.0496"/>
        <site name="head" pos="0 0 1.314"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="ankle" joint="ankle" ctrlrange="-50 50"/>
  </actuator>
  <sensor>
    <contact name="foot_floor" geom1="floor" geom2="sole" data="found force torque pos" reduce="netforce"/>
    <contact name="body_floor" geom1="floor" subtree2="body" data="found" reduce="mindist"/>
  </sensor>
  <keyframe>
    <key name="stand" qpos="0 0 0 0"/>
  </keyframe>
</mujoco>
