<!-- Giraffe (MMBench giraffe-run), written for this project: a planar cheetah-like runner with a shorter,
     thicker torso, shorter feet and an actuated long neck carrying the head. The leg chain keeps the
     cheetah's joint ranges, stiffnesses and gears; the neck is a stiff hinge with a weak motor. -->
<mujoco model="giraffe">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>

  <compiler settotalmass="16"/>
  <statistic center="0 0 .9" extent="2.5"/>
  <option timestep="0.01"/>

  <default>
    <default class="giraffe">
      <joint type="hinge" axis="0 1 0" limited="true" damping=".01" armature=".1" stiffness="8"/>
      <geom contype="1" conaffinity="1" condim="3" friction=".45 .1 .1" material="self"/>
    </default>
    <default class="root">
      <joint limited="false" damping="0" armature="0" stiffness="0"/>
    </default>
    <motor ctrllimited="true" ctrlrange="-1 1"/>
  </default>

  <worldbody>
    <geom name="ground" type="plane" conaffinity="1" pos="98 0 0" size="100 .8 .5" material="grid"/>
    <body name="torso" pos="0 0 .7" childclass="giraffe">
      <light name="light" pos="0 0 2.5" mode="trackcom"/>
      <camera name="side" pos="0 -3.5 .3" quat="0.707 0.707 0 0" mode="trackcom"/>
      <joint name="rootx" type="slide" axis="1 0 0" class="root"/>
      <joint name="rootz" type="slide" axis="0 0 1" class="root"/>
      <joint name="rooty" type="hinge" axis="0 1 0" class="root"/>
      <geom name="torso" type="capsule" fromto="-.34 0 0 .34 0 0" size=".092"/>
      <body name="neck" pos=".44 0 0">
        <joint name="neck" range="-5 20" stiffness="240" damping="6"/>
        <geom name="neck" type="capsule" pos=".1 0 .377" euler="0 15 0" size=".052 .39"/>
        <body name="head" pos=".17 0 .66">
          <geom name="head" type="capsule" pos=".07 0 0" euler="0 75 0" size=".046 .088"/>
        </body>
      </body>
      <body name="bthigh" pos="-.34 0 0">
        <joint name="bthigh" range="-30 60" stiffness="240" damping="6"/>
        <geom name="bthigh" type="capsule" pos=".1 0 -.13" euler="0 -214 0" size=".046 .145"/>
        <body name="bshin" pos=".16 0 -.25">
          <joint name="bshin" range="-50 50" stiffness="180" damping="4.5"/>
          <geom name="bshin" type="capsule" pos="-.14 0 -.07" euler="0 -116 0" size=".046 .15"/>
          <body name="bfoot" pos="-.28 0 -.14">
            <joint name="bfoot" range="-230 50" stiffness="120" damping="3"/>
            <geom name="bfoot" type="capsule" pos=".022 0 -.071" euler="0 -15 0" size=".046 .069"/>
          </body>
        </body>
      </body>
      <body name="fthigh" pos=".34 0 0">
        <joint name="fthigh" range="-57 .4" stiffness="180" damping="4.5"/>
        <geom name="fthigh" type="capsule" pos="-.07 0 -.12" euler="0 30 0" size=".046 .133"/>
        <body name="fshin" pos="-.14 0 -.24">
          <joint name="fshin" range="-70 50" stiffness="120" damping="3"/>
          <geom name="fshin" type="capsule" pos=".065 0 -.09" euler="0 -34 0" size=".046 .106"/>
          <body name="ffoot" pos=".13 0 -.18">
            <joint name="ffoot" range="-28 28" stiffness="60" damping="1.5"/>
            <geom name="ffoot" type="capsule" pos=".036 0 -.056" euler="0 -34 0" size=".046 .056"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- The neck's lower end sits next to the front thigh's upper end; a contact there would only lock them. -->
  <contact>
    <exclude body1="neck" body2="fthigh"/>
  </contact>

  <sensor>
    <subtreelinvel name="torso_subtreelinvel" body="torso"/>
  </sensor>

  <actuator>
    <motor name="bthigh" joint="bthigh" gear="120"/>
    <motor name="bshin" joint="bshin" gear="90"/>
    <motor name="bfoot" joint="bfoot" gear="60"/>
    <motor name="fthigh" joint="fthigh" gear="90"/>
    <motor name="fshin" joint="fshin" gear="60"/>
    <motor name="ffoot" joint="ffoot" gear="30"/>
    <motor name="neck" joint="neck" gear="30"/>
  </actuator>
</mujoco>
