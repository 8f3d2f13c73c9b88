<mujoco model="three_link">
  <!-- mjbalance three_link: squat strategy: shin, thigh and torso, actuated ankle, knee and hip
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
      <body name="shin">
        <joint name="ankle" class="hinge" range="-0.52 0.79"/>
        <inertial pos="0 0 0.165" mass="5.78" diaginertia="0.0524535 0.0524535 0.007225"/>
        <geom name="shin" type="capsule" fromto="0 0 0.06 0 0 0.28" size="0.05"/>
        <body name="thigh" pos="0 0 0.33">
          <joint name="knee" class="hinge" range="-0.01 1.87"/>
          <inertial pos="0 0 0.165" mass="13.7" diaginertia="0.124328 0.124328 0.033565"/>
          <geom name="thigh" type="capsule" fromto="0 0 0.05 0 0 0.26" size="0.07"/>
          <site name="knee" pos="0 0 0"/>
          <body name="torso" pos="0 0 0.33">
            <joint name="hip" class="hinge" range="-2.18 0.52"/>
            <inertial pos="0 0 0.3305" mass="29.5" diaginertia="1.0741 1.0741 0.1475"/>
            <geom name="torso" type="capsule" fromto="0 0 0.1 0 0 0.561" size="0.1"/>
            <site name="hip" pos="0 0 0"/>
            <site name="chest" pos="0 0 0.3966"/>
            <site name="head" pos="0 0 0.661"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="ankle" joint="ankle" ctrlrange="-50 50"/>
    <motor name="knee" joint="knee" ctrlrange="-245 245"/>
    <motor name="hip" joint="hip" ctrlrange="-157 157"/>
  </actuator>
  <sensor>
    <contact name="foot_floor" geom1="floor" geom2="sole" data="found force torque pos" reduce="netforce"/>
    <contact name="body_floor" geom1="floor" subtree2="shin" data="found" reduce="mindist"/>
  </sensor>
  <keyframe>
    <key name="stand" qpos="0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
