<!-- Jumper (MMBench jumper-jump), this project's MJCF of MMBench's jumper body (nicklashansen/newt,
     tdmpc2/envs/tasks/jumper.xml): the same geometry, masses, joints, actuators and contacts, so rollouts
     match. A planar ball (radius .22) carrying two small eye spheres on its side and two springy legs that
     hang from hinges at the ball's centre, 36 degrees either side of straight down; each leg ends in a round
     foot. Every geom collides (contype = conaffinity = 1): the legs with the floor and with each other (they
     are sibling bodies and cross inside the ball), the eyes with the floor. The ball and its own legs never
     touch (MuJoCo skips parent-child pairs). -->
<mujoco model="jumper">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>

  <!-- All masses come from the geom volumes at one density, then scaled to 2 kg in total. -->
  <compiler settotalmass="2"/>
  <statistic center="0 0 .7" extent="2"/>
  <option timestep="0.01"/>

  <default>
    <default class="body">
      <joint type="hinge" axis="0 1 0" limited="true" stiffness="8" damping=".01" armature=".1"/>
      <geom contype="1" conaffinity="1" condim="3" friction=".15 .1 .1" material="self"/>
      <!-- A leg: stiff spring to its rest angle, +-35 degrees of travel. -->
      <default class="leg">
        <joint range="-35 35" stiffness="220" damping="5"/>
        <geom type="capsule" fromto="0 0 0 0 0 .566" size=".052"/>
      </default>
      <default class="foot">
        <geom type="sphere" pos="0 0 .566" size=".078"/>
      </default>
      <default class="eye">
        <geom type="sphere" size=".037" material="eye"/>
      </default>
    </default>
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
      <camera name="back" pos="-1.8 -1.3 .8" xyaxes=".45 -.9 0 .3 .15 .94" mode="trackcom"/>
      <joint name="rootx" type="slide" axis="1 0 0" class="root"/>
      <joint name="rootz" type="slide" axis="0 0 1" class="root"/>
      <joint name="rooty" type="hinge" axis="0 1 0" class="root"/>
      <geom name="torso" type="sphere" size=".22"/>
      <!-- The eyes sit on the camera side (-y), one either side of the top. -->
      <geom name="eye_left" class="eye" pos="-.06 -.16 .12"/>
      <geom name="eye_right" class="eye" pos=".06 -.16 .12"/>
      <!-- A leg's local +z points along it: 144 and 216 degrees about y put the feet below the ball. -->
      <body name="leg_front" euler="0 144 0">
        <joint name="leg_front" class="leg"/>
        <geom name="leg_front" class="leg"/>
        <geom name="foot_front" class="foot"/>
      </body>
      <body name="leg_back" euler="0 216 0">
        <joint name="leg_back" class="leg"/>
        <geom name="leg_back" class="leg"/>
        <geom name="foot_back" class="foot"/>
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
