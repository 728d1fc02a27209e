<!-- spffo-jax biped: floating pelvis/torso and two 5-joint legs (hip yaw, hip roll,
     hip pitch, knee, ankle pitch), 25.0 kg in all. Built for MJX speed (docs/design.md):
     only the feet collide, and only with the floor; 4 ms steps; Newton with few
     iterations. Torques come from envs/biped.py's software PD law through motors whose
     ctrlrange is the per-joint torque limit, so ctrl is a torque in N*m.

     Geometry (metres): hip joints 0.09 m either side of the pelvis centre and 0.05 m below;
     thigh 0.31, shank 0.31, ankle axis to sole 0.05. Nominal pose (hip pitch -0.36, knee
     0.72, ankle -0.36 rad) puts each sole centre 0.630 m below its hip, inside Table 1's
     z range [-0.67, -0.59].
     Sign conventions: hip pitch < 0 swings the thigh forward; knee > 0 bends it
     (shank backward); ankle < 0 lifts the toe relative to the shank; hip roll > 0 (about +x)
     swings the foot towards +y; hip yaw is about +z. -->
<mujoco model="spffo_biped">
  <compiler angle="radian" autolimits="true"/>
  <!-- Euler (MJX 3.17 has no 'implicit'); iterations/ls_iterations as Playground's humanoids. -->
  <option timestep="0.004" iterations="3" ls_iterations="5" integrator="Euler"/>

  <default>
    <!-- No geom collides unless it says so below (feet and floor). -->
    <geom contype="0" conaffinity="0" friction="1.0 0.005 0.0001" rgba="0.7 0.7 0.75 1"/>
    <!-- armature = reflected rotor inertia of a geared actuator; it also keeps the explicit
         software PD law (Kd = 18 N*m*s/rad at 4 ms) stable: Kd*dt/I < 2 needs I > 0.036. -->
    <joint armature="0.08" damping="0.2"/>
    <motor ctrllimited="true"/>
  </default>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <!-- The floor: contype 1, conaffinity 0. Feet: contype 0, conaffinity 1. So only
         floor-foot pairs pass MuJoCo's (contype & conaffinity) filter. -->
    <geom name="floor" type="plane" size="0 0 0.05" contype="1" conaffinity="0" rgba="0.3 0.35 0.4 1"/>

    <body name="pelvis" pos="0 0 0.681">
      <freejoint name="root"/>
      <!-- Pelvis + torso + arms lumped into one 13 kg box, centre 0.12 m above the pelvis. -->
      <geom name="torso" type="box" pos="0 0 0.12" size="0.08 0.13 0.17" mass="13.0"/>
      <site name="imu" pos="0 0 0" size="0.01"/>
      <site name="left_hip" pos="0 0.09 -0.05" size="0.01"/>
      <site name="right_hip" pos="0 -0.09 -0.05" size="0.01"/>

      <body name="left_hip_yaw_link" pos="0 0.09 -0.05">
        <joint name="left_hip_yaw" axis="0 0 1" range="-0.6 0.6"/>
        <geom type="sphere" size="0.04" mass="0.7"/>
        <body name="left_hip_roll_link">
          <joint name="left_hip_roll" axis="1 0 0" range="-0.5 0.5"/>
          <geom type="sphere" size="0.04" mass="0.7"/>
          <body name="left_thigh">
            <joint name="left_hip_pitch" axis="0 1 0" range="-1.6 0.9"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.31" size="0.04" mass="2.5"/>
            <body name="left_shank" pos="0 0 -0.31">
              <joint name="left_knee" axis="0 1 0" range="-0.05 2.3"/>
              <geom type="capsule" fromto="0 0 0 0 0 -0.31" size="0.035" mass="1.5"/>
              <body name="left_foot" pos="0 0 -0.31">
                <joint name="left_ankle" axis="0 1 0" range="-1.0 0.9"/>
                <geom name="left_foot" type="box" pos="0 0 -0.025" size="0.1 0.05 0.025"
                      mass="0.6" contype="0" conaffinity="1" rgba="0.8 0.4 0.3 1"/>
                <site name="left_sole" pos="0 0 -0.05" size="0.01"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <body name="right_hip_yaw_link" pos="0 -0.09 -0.05">
        <joint name="right_hip_yaw" axis="0 0 1" range="-0.6 0.6"/>
        <geom type="sphere" size="0.04" mass="0.7"/>
        <body name="right_hip_roll_link">
          <joint name="right_hip_roll" axis="1 0 0" range="-0.5 0.5"/>
          <geom type="sphere" size="0.04" mass="0.7"/>
          <body name="right_thigh">
            <joint name="right_hip_pitch" axis="0 1 0" range="-1.6 0.9"/>
            <geom type="capsule" fromto="0 0 0 0 0 -0.31" size="0.04" mass="2.5"/>
            <body name="right_shank" pos="0 0 -0.31">
              <joint name="right_knee" axis="0 1 0" range="-0.05 2.3"/>
              <geom type="capsule" fromto="0 0 0 0 0 -0.31" size="0.035" mass="1.5"/>
              <body name="right_foot" pos="0 0 -0.31">
                <joint name="right_ankle" axis="0 1 0" range="-1.0 0.9"/>
                <geom name="right_foot" type="box" pos="0 0 -0.025" size="0.1 0.05 0.025"
                      mass="0.6" contype="0" conaffinity="1" rgba="0.8 0.4 0.3 1"/>
                <site name="right_sole" pos="0 0 -0.05" size="0.01"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- ctrl is torque (gear 1); ctrlrange = Table 3's per-joint limits. Order = joint order. -->
  <actuator>
    <motor name="left_hip_yaw"    joint="left_hip_yaw"    ctrlrange="-28 28"/>
    <motor name="left_hip_roll"   joint="left_hip_roll"   ctrlrange="-60 60"/>
    <motor name="left_hip_pitch"  joint="left_hip_pitch"  ctrlrange="-60 60"/>
    <motor name="left_knee"       joint="left_knee"       ctrlrange="-60 60"/>
    <motor name="left_ankle"      joint="left_ankle"      ctrlrange="-28 28"/>
    <motor name="right_hip_yaw"   joint="right_hip_yaw"   ctrlrange="-28 28"/>
    <motor name="right_hip_roll"  joint="right_hip_roll"  ctrlrange="-60 60"/>
    <motor name="right_hip_pitch" joint="right_hip_pitch" ctrlrange="-60 60"/>
    <motor name="right_knee"      joint="right_knee"      ctrlrange="-60 60"/>
    <motor name="right_ankle"     joint="right_ankle"     ctrlrange="-28 28"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0 0.681 1 0 0 0
                           0 0 -0.36 0.72 -0.36
                           0 0 -0.36 0.72 -0.36"/>
  </keyframe>
</mujoco>
