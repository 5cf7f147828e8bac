<mujoco model="cheetah">
  <compiler angle="radian" coordinate="local" inertiafromgeom="true" settotalmass="14" />
  <default>
    <joint armature=".1" damping=".01" limited="true" solimplimit="0 .8 .03" solreflimit=".02 1" stiffness="8" />
    <geom conaffinity="0" condim="3" contype="1" friction="0.8 .1 .1" rgba="0.8 0.6 .4 1" solimp="0.0 0.8 0.01" solref="0.02 1" />
    <motor ctrllimited="true" ctrlrange="-1 1" />
  </default>
  <size nstack="300000" nuser_geom="1" />
  <option gravity="0 0 -9.81" timestep="0.01" />
  <worldbody>
    <body name="torso" pos="0.0 0.0 1.3232307754620694">
      <joint armature="0" axis="1 0 0" damping="0" limited="false" name="ignorex" pos="0 0 0" stiffness="0" type="slide" />
      <joint armature="0" axis="0 0 1" damping="0" limited="false" name="ignorez" pos="0 0 0" stiffness="0" type="slide" />
      <joint armature="0" axis="0 1 0" damping="0" limited="false" name="ignorey" pos="0 0 0" stiffness="0" type="hinge" />
      <geom fromto="-0.5 0.0 0.0 0.5183630220642721 0.0 0.0" name="torso" size="0.07143857148058974" type="capsule" />
      <geom axisangle="0 1 0 .87" name="head" pos="0.6183630220642721 0.0 0.1" size="0.04965493440805781 0.15" type="capsule" />
      
      <body name="bthigh" pos="-.5 0 0">
        <joint axis="0 1 0" damping="6" name="bthigh" pos="0 0 0" range="-.52 1.05" stiffness="240" type="hinge" />
        <geom axisangle="0 1 0 -3.8" name="bthigh" pos="0.14669374914604127 0.0 -0.19070187388985366" size="0.0322 0.22158344274745764" type="capsule" />
        <body name="bshin" pos="0.2533874982920825 0.0 -0.3714037477797073">
          <joint axis="0 1 0" damping="4.5" name="bshin" pos="0 0 0" range="-.785 .785" stiffness="180" type="hinge" />
          <geom axisangle="0 1 0 -2.03" name="bshin" pos="-0.21086032438659807 0.0 -0.10543016219329904" rgba="0.9 0.6 0.6 1" size="0.0322 0.22922425111805964" type="capsule" />
          <body name="bfoot" pos="-0.42172064877319615 0.0 -0.21086032438659807">
            <joint axis="0 1 0" damping="3" name="bfoot" pos="0 0 0" range="-.4 .785" stiffness="120" type="hinge" />
            <geom axisangle="0 1 0 -.27" name="bfoot" pos="0.04466924364997847 0.0 -0.14443055446826375" rgba="0.9 0.6 0.6 1" size="0.0322 0.14364719736731738" type="capsule" />
            <inertial mass="10" />
          </body>
        </body>
      </body>
      <body name="fthigh" pos="0.5183630220642721 0.0 0.0">
        <joint axis="0 1 0" damping="4.5" name="fthigh" pos="0 0 0" range="-1.5 0.8" stiffness="180" type="hinge" />
        <geom axisangle="0 1 0 .52" name="fthigh" pos="-0.1132211045326037 0.0 -0.19409332205589203" size="0.0322 0.21877811055447885" type="capsule" />
        <body name="fshin" pos="-0.2264422090652074 0.0 -0.38818664411178405">
          <joint axis="0 1 0" damping="3" name="fshin" pos="0 0 0" range="-1.2 1.1" stiffness="120" type="hinge" />
          <geom axisangle="0 1 0 -.6" name="fshin" pos="0.10502677433356414 0.0 -0.1454216875387811" rgba="0.9 0.6 0.6 1" size="0.0322 0.17436450916371996" type="capsule" />
          <body name="ffoot" pos="0.21005354866712828 0.0 -0.2908433750775622">
            <joint axis="0 1 0" damping="1.5" name="ffoot" pos="0 0 0" range="-3.1 -0.3" stiffness="60" type="hinge" />
            <geom axisangle="0 1 0 -.6" name="ffoot" pos="0.06941324444782263 0.0 -0.10797615802994631" rgba="0.9 0.6 0.6 1" size="0.0322 0.1151463739760415" type="capsule" />
            <inertial mass="10" />
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor gear="120" joint="bthigh" name="bthigh" />
    <motor gear="90" joint="bshin" name="bshin" />
    <motor gear="60" joint="bfoot" name="bfoot" />
    <motor gear="120" joint="fthigh" name="fthigh" />
    <motor gear="60" joint="fshin" name="fshin" />
    <motor gear="30" joint="ffoot" name="ffoot" />
  </actuator>
</mujoco>