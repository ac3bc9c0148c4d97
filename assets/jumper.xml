<!-- Jumper (MMBench jumper-jump), written for this project: a planar ball with two springy legs.
     The torso is a sphere; each leg hangs from a hinge at the torso centre, 36 degrees either side of vertical,
     and ends in a round foot. Body parts do not collide with each other (the legs meet inside the torso),
     only with the floor. -->
<mujoco model="jumper">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>

  <compiler settotalmass="2"/>
  <statistic center="0 0 .7" extent="2"/>
  <option timestep="0.01"/>

  <default>
    <default class="body">
      <joint type="hinge" axis="0 1 0" limited="true" range="-35 35" stiffness="220" damping="5" armature=".1"/>
      <geom contype="0" conaffinity="1" condim="3" friction=".15 .1 .1" material="self"/>
    </default>
    <default class="root">
      <joint limited="false" damping="0" armature="0" stiffness="0"/>
    </default>
    <default class="eye">
      <geom type="sphere" size=".03" contype="0" conaffinity="0" material="effector"/>
    </default>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="100"/>
  </default>

  <worldbody>
    <geom name="ground" type="plane" conaffinity="1" pos="0 0 0" size="200 .8 .5" material="grid"/>
    <body name="torso" pos="0 0 .9" childclass="body">
      <light name="light" pos="0 0 2" mode="trackcom"/>
      <camera name="side" pos="0 -3 0" quat="0.707 0.707 0 0" mode="trackcom"/>
      <joint name="rootx" type="slide" axis="1 0 0" class="root"/>
      <joint name="rootz" type="slide" axis="0 0 1" class="root"/>
      <joint name="rooty" type="hinge" axis="0 1 0" class="root"/>
      <geom name="torso" type="sphere" size=".22"/>
      <geom name="eye_left" class="eye" pos=".2 -.08 .08"/>
      <geom name="eye_right" class="eye" pos=".2 .08 .08"/>
      <body name="leg_front" euler="0 144 0">
        <joint name="leg_front"/>
        <geom name="leg_front" type="capsule" fromto="0 0 0 0 0 .566" size=".052"/>
        <geom name="foot_front" type="sphere" pos="0 0 .566" size=".078"/>
      </body>
      <body name="leg_back" euler="0 216 0">
        <joint name="leg_back"/>
        <geom name="leg_back" type="capsule" fromto="0 0 0 0 0 .566" size=".052"/>
        <geom name="foot_back" type="sphere" pos="0 0 .566" size=".078"/>
      </body>
    </body>
  </worldbody>

  <sensor>
    <subtreelinvel name="torso_subtreelinvel" body="torso"/>
  </sensor>

  <actuator>
    <motor name="leg_front" joint="leg_front"/>
    <motor name="leg_back" joint="leg_back"/>
  </actuator>
</mujoco>
