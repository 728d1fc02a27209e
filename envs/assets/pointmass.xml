<!-- spffo-jax point mass for the staged memory tasks (envs/patrol.py, envs/cue.py).
     A 1 kg ball on two horizontal slide joints (x, y) with a velocity servo on each: the
     action is the commanded velocity (m/s, in [-1, 1] per axis) and the actuator pushes
     kv (v_cmd - v), at most 4 N (so at most 4 m/s^2); the velocity settles in about
     m / kv = 0.125 s. A velocity command keeps the experts' actions smooth functions of the
     state, so what a policy must learn is where to go, not force transients.
     Built to be cheap on MJX: no geom collides (contype = conaffinity = 0, contacts
     disabled), no gravity (the ball moves in the plane), one solver iteration (the slide
     joints are unlimited: nothing to solve), 25 ms Euler steps (kv dt / m = 0.2: stable). -->
<mujoco model="spffo_pointmass">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.025" iterations="1" ls_iterations="1" integrator="Euler">
    <flag contact="disable" gravity="disable"/>
  </option>
  <worldbody>
    <body name="ball" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <geom name="ball" type="sphere" size="0.05" mass="1.0" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <velocity name="vx" joint="x" kv="8" ctrlrange="-1 1" forcerange="-4 4"/>
    <velocity name="vy" joint="y" kv="8" ctrlrange="-1 1" forcerange="-4 4"/>
  </actuator>
</mujoco>
