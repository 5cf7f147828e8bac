<mujoco model="walker2d">
  <compiler angle="degree" coordinate="global" inertiafromgeom="true" />
  <default>
    <joint armature="0.01" damping=".1" limited="true" />
    <geom conaffinity="0" condim="3" contype="1" density="1000" friction="0.8 .1 .1" rgba="0.8 0.6 .4 1" />
  </default>
  <option integrator="RK4" timestep="0.002" />
  <worldbody>
    
    <body name="torso" pos="0 0 -0.4003845587753022">
      <joint armature="0" axis="1 0 0" damping="0" limited="false" name="ignorex" pos="0 0 0" stiffness="0" type="slide" />
      <joint armature="0" axis="0 0 1" damping="0" limited="false" name="ignorez" pos="0 0 0" ref="1.25" stiffness="0" type="slide" />
      <joint armature="0" axis="0 1 0" damping="0" limited="false" name="ignorey" pos="0 0 0" stiffness="0" type="hinge" />
      <geom fromto="0 0 1.45 0 0 1.05" name="torso_geom" size="0.04909757056322422" type="capsule" />
      <body name="thigh">
        <joint axis="0 -1 0" name="thigh_joint" pos="0 0 1.05" range="-150 0" type="hinge" />
        <geom fromto="0.0 0.0 1.05 0.0 0.0 0.7896558436304063" name="thigh_geom" size="0.0720724115729782" type="capsule" />
        <body name="leg" pos="0.0 0.0 0.18965584363040633">
          <joint axis="0 -1 0" name="leg_joint" pos="0 0 0.6" range="-150 0" type="hinge" />
          <geom fromto="0.0 0.0 0.6 0.0 0.0 0.31072871514489586" name="leg_geom" size="0.057657929258382555" type="capsule" />
          <body name="foot" pos="0.0 0.0 0.21072871514489586">
            <joint axis="0 -1 0" name="foot_joint" pos="0 0 0.1" range="-45 45" type="hinge" />
            <geom fromto="-0.0 0.0 0.1 0.3371719328557241 0.0 0.1" name="foot_geom" size="0.06099941149913951" type="capsule" />
          </body>
        </body>
      </body>
      
      <body name="thigh_left">
        <joint axis="0 -1 0" name="thigh_left_joint" pos="0 0 1.05" range="-150 0" type="hinge" />
        <geom fromto="0.0 0.0 1.05 0.0 0.0 0.7896558436304063" name="thigh_left_geom" rgba=".7 .3 .6 1" size="0.0720724115729782" type="capsule" />
        <body name="leg_left" pos="0.0 0.0 0.18965584363040633">
          <joint axis="0 -1 0" name="leg_left_joint" pos="0 0 0.6" range="-150 0" type="hinge" />
          <geom fromto="0.0 0.0 0.6 0.0 0.0 0.31072871514489586" name="leg_left_geom" rgba=".7 .3 .6 1" size="0.057657929258382555" type="capsule" />
          <body name="foot_left" pos="0.0 0.0 0.21072871514489586">
            <joint axis="0 -1 0" name="foot_left_joint" pos="0 0 0.1" range="-45 45" type="hinge" />
            <geom fromto="-0.0 0.0 0.1 0.3371719328557241 0.0 0.1" name="foot_left_geom" rgba=".7 .3 .6 1" size="0.06099941149913951" type="capsule" />
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="thigh_joint" />
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="leg_joint" />
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="foot_joint" />
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="thigh_left_joint" />
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="leg_left_joint" />
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" gear="100" joint="foot_left_joint" />
    
  </actuator>
</mujoco>