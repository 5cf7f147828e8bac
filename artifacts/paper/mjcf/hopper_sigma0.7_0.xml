<mujoco model="hopper">
  <compiler angle="degree" coordinate="global" inertiafromgeom="true" />
  <default>
    <joint armature="1" damping="1" limited="true" />
    <geom conaffinity="1" condim="1" contype="1" margin="0.001" friction="0.8 .1 .1" material="geom" rgba="0.8 0.6 .4 1" solimp=".8 .8 .01" solref=".02 1" />
    <motor ctrllimited="true" ctrlrange="-.4 .4" />
  </default>
  <option integrator="RK4" timestep="0.002" />
  <worldbody>
    
    <body name="torso" pos="0 0 0.5440162220895234">
      <joint armature="0" axis="1 0 0" damping="0" limited="false" name="ignore1" pos="0 0 0" stiffness="0" type="slide" />
      <joint armature="0" axis="0 0 1" damping="0" limited="false" name="ignore2" pos="0 0 0" ref="1.25" stiffness="0" type="slide" />
      <joint armature="0" axis="0 1 0" damping="0" limited="false" name="ignore3" pos="0 0 0" stiffness="0" type="hinge" />
      <geom fromto="0 0 1.45 0 0 1.05" name="torso_geom" size="0.08002126700116709" type="capsule" />
      <body name="thigh">
        <joint axis="0 -1 0" name="thigh_joint" pos="0 0 1.05" range="-150 0" type="hinge" />
        <geom fromto="0.0 0.0 1.05 0.0 0.0 0.3423081053260152" name="thigh_geom" size="0.06374317041710253" type="capsule" />
        <body name="leg" pos="0.0 0.0 -0.2576918946739848">
          <joint axis="0 -1 0" name="leg_joint" pos="0 0 0.6" range="-150 0" type="hinge" />
          <geom fromto="0.0 0.0 0.6 0.0 0.0 -0.1863243274155386" name="leg_geom" size="0.050994536333682026" type="capsule" />
          <body name="foot" pos="0.0 0.0 -0.2863243274155386">
            <joint axis="0 -1 0" name="foot_joint" pos="0 0 0.1" range="-45 45" type="hinge" />
            <geom fromto="-0.055757528569982874 0.0 0.1 0.11151505713996575 0.0 0.1" name="foot_geom" size="0.04944412255783829" type="capsule" />
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="200.0" joint="thigh_joint" />
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="200.0" joint="leg_joint" />
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="200.0" joint="foot_joint" />
  </actuator>
</mujoco>