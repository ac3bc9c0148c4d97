<!-- Three-link planar reacher (MMBench reacher-three-easy/-hard), this project's MJCF of MMBench's body
     (nicklashansen/newt, tdmpc2/envs/tasks/reacher_three_links.xml): the same geometry, masses, joints and
     actuators, so rollouts match. Three hinges about z: an unlimited shoulder, then two joints limited to
     +-80 degrees, the joints .09 apart; the fingertip sits .09 past the wrist, so it reaches .27 from the
     base, which covers every target (radius <= .20). The hand capsule is .1 long, reaching .01 past the
     fingertip's centre (as in MMBench; its length sets the hand's mass and inertia). Contacts are off. -->
<mujoco model="three-link planar reacher">
  <include file="./common/skybox.xml"/>
  <include file="./common/visual.xml"/>
  <include file="./common/materials.xml"/>

  <option timestep="0.02">
    <flag contact="disable"/>
  </option>

  <default>
    <joint type="hinge" axis="0 0 1" damping="0.01"/>
    <geom type="capsule" size=".01" material="self"/>
    <motor gear=".05" ctrlrange="-1 1" ctrllimited="true"/>
  </default>

  <worldbody>
    <light name="light" pos="0 0 1"/>
    <camera name="fixed" pos="0 0 .75" quat="1 0 0 0"/>
    <geom name="ground" type="plane" pos="0 0 0" size=".3 .3 10" material="grid"/>
    <geom name="wall_px" type="plane" pos=".3 0 .02" zaxis="-1 0 0" size=".02 .3 .02" material="decoration"/>
    <geom name="wall_nx" type="plane" pos="-.3 0 .02" zaxis="1 0 0" size=".02 .3 .02" material="decoration"/>
    <geom name="wall_py" type="plane" pos="0 .3 .02" zaxis="0 -1 0" size=".3 .02 .02" material="decoration"/>
    <geom name="wall_ny" type="plane" pos="0 -.3 .02" zaxis="0 1 0" size=".3 .02 .02" material="decoration"/>

    <geom name="root" type="cylinder" fromto="0 0 0 0 0 .02" size=".011" material="decoration"/>
    <body name="upper_arm" pos="0 0 .01">
      <joint name="shoulder0"/>
      <geom name="upper_arm" fromto="0 0 0 .09 0 0"/>
      <body name="forearm" pos=".09 0 0">
        <joint name="shoulder1" limited="true" range="-80 80"/>
        <geom name="forearm" fromto="0 0 0 .09 0 0"/>
        <body name="hand" pos=".09 0 0">
          <joint name="wrist" limited="true" range="-80 80"/>
          <geom name="hand" fromto="0 0 0 .1 0 0"/>
          <body name="finger" pos=".09 0 0">
            <camera name="hand" pos="0 0 .2" mode="track"/>
            <geom name="finger" type="sphere" size=".01" material="effector"/>
          </body>
        </body>
      </body>
    </body>

    <!-- Radius and position are set by the task at every reset. -->
    <geom name="target" type="sphere" pos="0 0 .01" size=".05" material="target"/>
  </worldbody>

  <actuator>
    <motor name="shoulder0" joint="shoulder0"/>
    <motor name="shoulder1" joint="shoulder1"/>
    <motor name="wrist" joint="wrist"/>
  </actuator>
</mujoco>
