<!-- Spinner (MMBench spinner-*), written for this project: the jumper's torso with five evenly spaced legs
     (one straight up), so the body can roll like a star-shaped wheel or push itself off the floor.
     Body parts do not collide with each other (the legs meet inside the torso), only with the floor. -->
<mujoco model="spinner">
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
      <default class="leg">
        <geom type="capsule" fromto="0 0 0 0 0 .566" size=".052"/>
      </default>
      <default class="foot">
        <geom type="sphere" pos="0 0 .566" size=".078"/>
      </default>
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
      <body name="leg0" euler="0 0 0">
        <joint name="leg0"/>
        <geom name="leg0" class="leg"/>
        <geom name="foot0" class="foot"/>
      </body>
      <body name="leg1" euler="0 72 0">
        <joint name="leg1"/>
        <geom name="leg1" class="leg"/>
        <geom name="foot1" class="foot"/>
      </body>
      <body name="leg2" euler="0 144 0">
        <joint name="leg2"/>
        <geom name="leg2" class="leg"/>
        <geom name="foot2" class="foot"/>
      </body>
      <body name="leg3" euler="0 216 0">
        <joint name="leg3"/>
        <geom name="leg3" class="leg"/>
        <geom name="foot3" class="foot"/>
      </body>
      <body name="leg4" euler="0 288 0">
        <joint name="leg4"/>
        <geom name="leg4" class="leg"/>
        <geom name="foot4" class="foot"/>
      </body>
    </body>
  </worldbody>

  <sensor>
    <subtreelinvel name="torso_subtreelinvel" body="torso"/>
  </sensor>

  <actuator>
    <motor name="leg0" joint="leg0"/>
    <motor name="leg1" joint="leg1"/>
    <motor name="leg2" joint="leg2"/>
    <motor name="leg3" joint="leg3"/>
    <motor name="leg4" joint="leg4"/>
  </actuator>
</mujoco>
