<!-- Giraffe (MMBench giraffe-run), this project's MJCF of MMBench's giraffe body (nicklashansen/newt,
     tdmpc2/envs/tasks/giraffe.xml): the same geometry, masses, joints, actuators and contacts, so rollouts
     match. A planar cheetah-like runner: a capsule torso with a back and a front leg (thigh, shin, foot; the
     cheetah's joint ranges, stiffnesses, dampings and gears), plus a long, nearly upright neck on a stiff,
     weakly actuated hinge at the front, carrying a head that points forward and down. Every geom collides
     with the floor and with every body that is not its parent or child (e.g. the neck with the front
     thigh). -->
<mujoco model="giraffe">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>

  <!-- All masses come from the geom volumes at one density, then scaled to 16 kg in total. -->
  <compiler settotalmass="16"/>
  <statistic center="0 0 .7" extent="2"/>
  <option timestep="0.01"/>

  <default>
    <default class="limb">
      <joint type="hinge" axis="0 1 0" limited="true" stiffness="8" damping=".01" armature=".1"/>
      <geom type="capsule" contype="1" conaffinity="1" condim="3" friction=".45 .1 .1" material="self"/>
    </default>
    <default class="root">
      <joint limited="false" stiffness="0" damping="0" armature="0"/>
    </default>
    <motor ctrllimited="true" ctrlrange="-1 1"/>
  </default>

  <worldbody>
    <geom name="ground" type="plane" conaffinity="1" pos="98 0 0" size="200 .8 .5" material="grid"/>
    <body name="torso" pos="0 0 .7" childclass="limb">
      <light name="light" pos="0 0 2" mode="trackcom"/>
      <camera name="side" pos="0 -3 0" quat="0.707 0.707 0 0" mode="trackcom"/>
      <camera name="back" pos="-1.8 -1.3 .8" xyaxes=".45 -.9 0 .3 .15 .94" mode="trackcom"/>
      <joint name="rootx" type="slide" axis="1 0 0" class="root"/>
      <joint name="rootz" type="slide" axis="0 0 1" class="root"/>
      <joint name="rooty" type="hinge" axis="0 1 0" class="root"/>
      <geom name="torso" fromto="-.34 0 0 .34 0 0" size=".092"/>

      <!-- Neck: a .78 long capsule rising from .1 in front of the torso, tilted 6 degrees forward. -->
      <body name="neck" pos=".44 0 0">
        <joint name="neck" range="-5 20" stiffness="240" damping="6"/>
        <geom name="neck" pos="0 0 .39" euler="0 6 0" size=".052 .39"/>
        <body name="head" pos=".15 0 .66">
          <geom name="head" euler="0 -236 0" size=".046 .088"/>
        </body>
      </body>

      <!-- Back leg: the thigh points down and back from the torso's rear end. -->
      <body name="bthigh" pos="-.34 0 0">
        <joint name="bthigh" range="-30 60" stiffness="240" damping="6"/>
        <geom name="bthigh" pos=".1 0 -.13" euler="0 -200 0" size=".046 .145"/>
        <body name="bshin" pos=".16 0 -.25">
          <joint name="bshin" range="-50 50" stiffness="180" damping="4.5"/>
          <geom name="bshin" pos="-.14 0 -.07" euler="0 -116 0" size=".046 .15"/>
          <body name="bfoot" pos="-.28 0 -.14">
            <joint name="bfoot" range="-230 50" stiffness="120" damping="3"/>
            <geom name="bfoot" pos=".03 0 -.072" euler="0 -15 0" size=".046 .069"/>
          </body>
        </body>
      </body>

      <!-- Front leg, from the torso's front end. -->
      <body name="fthigh" pos=".34 0 0">
        <joint name="fthigh" range="-57 .4" stiffness="180" damping="4.5"/>
        <geom name="fthigh" pos="-.07 0 -.12" euler="0 30 0" size=".046 .133"/>
        <body name="fshin" pos="-.14 0 -.24">
          <joint name="fshin" range="-70 50" stiffness="120" damping="3"/>
          <geom name="fshin" pos=".065 0 -.09" euler="0 -34 0" size=".046 .106"/>
          <body name="ffoot" pos=".13 0 -.18">
            <joint name="ffoot" range="-28 28" stiffness="60" damping="1.5"/>
            <geom name="ffoot" pos=".045 0 -.056" euler="0 -34 0" size=".046 .056"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <sensor>
    <subtreelinvel name="torso_subtreelinvel" body="torso"/>
  </sensor>

  <!-- Leg gears as the cheetah's; the neck motor is weak against its stiff spring. -->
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
