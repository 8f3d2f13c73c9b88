<mujoco>
  <!-- Physics step 2 ms: 5 substeps per 10 ms control period (paper T = 0.01 s).
       implicitfast + Newton keeps the box-on-plane contact stable at this step.
       Elliptic friction cone with impratio 10: a loaded sole holds (under 1 mm creep per second at 0.7 mu F_n);
       the default pyramidal cone with impratio 1 let it creep at 25 mm/s, a slide the contact checks would flag. -->
  <option timestep="0.002" integrator="implicitfast" solver="Newton" iterations="50" tolerance="1e-10" cone="elliptic" impratio="10"/>
  <default>
    <joint limited="false" damping="0" armature="0"/>
    <geom contype="2" conaffinity="0" material="body" group="1"/>
    <site material="site" size="0.015" group="4"/>
    <motor ctrllimited="true"/>
    <default class="hinge">
      <joint type="hinge" axis="0 -1 0" limited="false"/>
    </default>
    <default class="foot">
      <geom contype="1" conaffinity="0" material="foot" friction="1 0.005 0.0001" group="0"/>
    </default>
  </default>
</mujoco>
