<!-- Four-armed spinner (MMBench's held-out spinner-*-four tasks), written for this project from the facts
     of MMBench's body: the five-armed spinner's ball torso with its fifth arm (at 288 degrees) removed, so
     the four arms keep their 72-degree spacing (0, 72, 144, 216) and leave a gap where the fifth one was.
     Every geom collides, as in MMBench's body: the arms, which all start at the torso's centre, are
     always in contact with each other there (MuJoCo filters only parent-child pairs). Those contacts
     lie on the arms' common hinge axis and change the motion only at round-off level (5e-7 over 300 steps
     when removed); they are kept so that the simulation is MMBench's to the last bit.
     The whole body, eyes included, weighs 2 kg, spread over the geoms by volume. -->
<mujoco model="spinner with four arms">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>

  <compiler settotalmass="2"/>
  <statistic center="0 0 .7" extent="2"/>
  <option timestep="0.01"/>

  <default>
    <default class="body">
      <joint type="hinge" axis="0 1 0" limited="true" stiffness="8" damping=".01" armature=".1"/>
      <geom contype="1" conaffinity="1" condim="3" friction=".15 .1 .1" material="self"/>
      <default class="arm">
        <joint range="-35 35" stiffness="220" damping="5"/>
        <geom type="capsule" fromto="0 0 0 0 0 .566" size=".052"/>
      </default>
      <default class="hand">
        <geom type="sphere" pos="0 0 .566" size=".078"/>
      </default>
    </default>
    <!-- the planar root joints: free, no springs, no damping -->
    <default class="root">
      <joint limited="false" stiffness="0" damping="0" armature="0"/>
    </default>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="100"/>
  </default>

  <worldbody>
    <geom name="ground" type="plane" conaffinity="1" pos="98 0 0" size="200 .8 .5" material="grid"/>
    <body name="torso" pos="0 0 .9" childclass="body">
      <light name="light" pos="0 0 2" mode="trackcom"/>
      <camera name="side" pos="0 -3 0" quat="0.707 0.707 0 0" mode="trackcom"/>
      <joint name="rootx" class="root" type="slide" axis="1 0 0"/>
      <joint name="rootz" class="root" type="slide" axis="0 0 1"/>
      <joint name="rooty" class="root" type="hinge" axis="0 1 0"/>
      <geom name="torso" type="sphere" size=".22"/>
      <geom name="eye_left" type="sphere" pos="-.06 -.16 .12" size=".037" material="eye"/>
      <geom name="eye_right" type="sphere" pos=".06 -.16 .12" size=".037" material="eye"/>
      <body name="arm0" euler="0 0 0">
        <joint name="arm0" class="arm"/>
        <geom name="arm0" class="arm"/>
        <geom name="hand0" class="hand"/>
      </body>
      <body name="arm1" euler="0 72 0">
        <joint name="arm1" class="arm"/>
        <geom name="arm1" class="arm"/>
        <geom name="hand1" class="hand"/>
      </body>
      <body name="arm2" euler="0 144 0">
        <joint name="arm2" class="arm"/>
        <geom name="arm2" class="arm"/>
        <geom name="hand2" class="hand"/>
      </body>
      <body name="arm3" euler="0 216 0">
        <joint name="arm3" class="arm"/>
        <geom name="arm3" class="arm"/>
        <geom name="hand3" class="hand"/>
      </body>
    </body>
  </worldbody>

  <sensor>
    <subtreelinvel name="torso_subtreelinvel" body="torso"/>
  </sensor>

  <actuator>
    <motor name="arm0" joint="arm0"/>
    <motor name="arm1" joint="arm1"/>
    <motor name="arm2" joint="arm2"/>
    <motor name="arm3" joint="arm3"/>
  </actuator>
</mujoco>
