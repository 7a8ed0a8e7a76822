<mujoco model="panda_like">
  <!-- A Panda-like arm of capsules (real link offsets, joint limits; approximate masses), a table,
       an open box with a hinged lid and a free cube: the benchmark scene until the task scenes
       exist. Geom groups: 0-2 rendered, 3 collision-only (hidden). -->
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <default>
    <geom contype="0" conaffinity="0" group="2"/>
    <joint damping="1" armature="0.1"/>
    <position kp="200" kv="20" forcerange="-87 87"/>
    <default class="col"><geom contype="1" conaffinity="1" group="3" rgba="0 0 0 0"/></default>
    <default class="white"><geom rgba="0.95 0.95 0.95 1"/></default>
    <default class="dark"><geom rgba="0.2 0.2 0.22 1"/></default>
  </default>
  <worldbody>
    <light directional="true" dir="0.3 0.3 -1" pos="0 0 3"/>
    <camera name="front" pos="1.7 -1.0 1.5" xyaxes="0.581 0.814 0 -0.360 0.257 0.897" fovy="50"/>
    <geom name="floor" type="plane" size="3 3 0.1" rgba="0.55 0.6 0.65 1" group="0"/>
    <geom name="table" type="box" pos="0.45 0 0.2" size="0.6 0.6 0.2" rgba="0.62 0.47 0.33 1" group="0" contype="1" conaffinity="1"/>
    <body name="link0" pos="0 0 0.4">
      <geom class="white" type="capsule" fromto="0 0 0 0 0 0.14" size="0.07"/>
      <body name="link1" pos="0 0 0.333">
        <joint name="joint1" axis="0 0 1" range="-2.8973 2.8973"/>
        <inertial pos="0 0 -0.1" mass="4.97" diaginertia="0.7 0.7 0.01"/>
        <geom class="white" type="capsule" fromto="0 0 -0.19 0 0 -0.02" size="0.065"/>
        <body name="link2" quat="1 -1 0 0">
          <joint name="joint2" axis="0 0 1" range="-1.7628 1.7628"/>
          <inertial pos="0 -0.1 0" mass="0.65" diaginertia="0.03 0.03 0.03"/>
          <geom class="white" type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.06"/>
          <geom class="white" type="capsule" fromto="0 0 0 0 -0.2 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0">
            <joint name="joint3" axis="0 0 1" range="-2.8973 2.8973"/>
            <inertial pos="0.04 0 -0.03" mass="3.23" diaginertia="0.04 0.04 0.01"/>
            <geom class="white" type="capsule" fromto="0 0 -0.12 0 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0">
              <joint name="joint4" axis="0 0 1" range="-3.0718 -0.0698"/>
              <inertial pos="-0.04 0.04 0" mass="3.59" diaginertia="0.04 0.04 0.01"/>
              <geom class="dark" type="sphere" size="0.065"/>
              <geom class="white" type="capsule" fromto="-0.0825 0.05 0 -0.0825 0.25 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0">
                <joint name="joint5" axis="0 0 1" range="-2.8973 2.8973"/>
                <inertial pos="0 0.04 -0.1" mass="1.23" diaginertia="0.04 0.04 0.01"/>
                <geom class="white" type="capsule" fromto="0 0 -0.24 0 0 -0.02" size="0.055"/>
                <geom class="white" type="capsule" fromto="0 0.07 -0.2 0 0.07 -0.1" size="0.035"/>
                <body name="link6" quat="1 1 0 0">
                  <joint name="joint6" axis="0 0 1" range="-0.0175 3.7525"/>
                  <inertial pos="0.06 0 0" mass="1.67" diaginertia="0.002 0.002 0.002"/>
                  <geom class="dark" type="capsule" fromto="0 0 -0.04 0 0 0.04" size="0.05"/>
                  <geom class="white" type="capsule" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0">
                    <joint name="joint7" axis="0 0 1" range="-2.8973 2.8973"/>
                    <inertial pos="0 0 0.08" mass="0.74" diaginertia="0.01 0.01 0.01"/>
                    <geom class="dark" type="capsule" fromto="0 0 -0.03 0 0 0.06" size="0.045"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834">
                      <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom class="white" type="box" pos="0 0 0.03" size="0.02 0.1 0.025"/>
                      <geom class="col" type="box" pos="0 0 0.03" size="0.02 0.1 0.025"/>
                      <site name="tcp" pos="0 0 0.105"/>
                      <body name="left_finger" pos="0 0 0.0584">
                        <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.04"/>
                        <inertial pos="0 0 0.02" mass="0.015" diaginertia="1e-5 1e-5 1e-5"/>
                        <geom class="dark" type="box" pos="0 0.01 0.03" size="0.01 0.008 0.025"/>
                        <geom class="col" type="box" pos="0 0.01 0.03" size="0.01 0.008 0.025" friction="1.5"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584">
                        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.04"/>
                        <inertial pos="0 0 0.02" mass="0.015" diaginertia="1e-5 1e-5 1e-5"/>
                        <geom class="dark" type="box" pos="0 -0.01 0.03" size="0.01 0.008 0.025"/>
                        <geom class="col" type="box" pos="0 -0.01 0.03" size="0.01 0.008 0.025" friction="1.5"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="box" pos="0.55 0.15 0.46">
      <geom type="box" pos="0 0 -0.05" size="0.09 0.07 0.005" rgba="0.2 0.45 0.8 1"/>
      <geom type="box" pos="0.085 0 0" size="0.005 0.07 0.05" rgba="0.2 0.45 0.8 1"/>
      <geom type="box" pos="-0.085 0 0" size="0.005 0.07 0.05" rgba="0.2 0.45 0.8 1"/>
      <geom type="box" pos="0 0.065 0" size="0.09 0.005 0.05" rgba="0.2 0.45 0.8 1"/>
      <geom type="box" pos="0 -0.065 0" size="0.09 0.005 0.05" rgba="0.2 0.45 0.8 1"/>
      <body name="lid" pos="-0.09 0 0.05">
        <joint name="lid_hinge" axis="0 1 0" range="-2.2 0" damping="0.1"/>
        <geom type="box" pos="0.09 0 0.004" size="0.09 0.07 0.004" rgba="0.25 0.55 0.9 1" mass="0.05"/>
        <geom class="col" type="box" pos="0.09 0 0.004" size="0.09 0.07 0.004"/>
      </body>
    </body>
    <body name="cube" pos="0.45 -0.2 0.425">
      <freejoint/>
      <geom type="box" size="0.025 0.025 0.025" rgba="0.85 0.15 0.12 1" mass="0.05"/>
      <geom class="col" type="box" size="0.025 0.025 0.025"/>
    </body>
  </worldbody>
  <actuator>
    <position joint="joint1" ctrlrange="-2.8973 2.8973"/>
    <position joint="joint2" ctrlrange="-1.7628 1.7628"/>
    <position joint="joint3" ctrlrange="-2.8973 2.8973"/>
    <position joint="joint4" ctrlrange="-3.0718 -0.0698"/>
    <position joint="joint5" ctrlrange="-2.8973 2.8973" forcerange="-12 12"/>
    <position joint="joint6" ctrlrange="-0.0175 3.7525" forcerange="-12 12"/>
    <position joint="joint7" ctrlrange="-2.8973 2.8973" forcerange="-12 12"/>
    <position joint="finger_left" ctrlrange="0 0.04" kp="100" kv="5" forcerange="-20 20"/>
    <position joint="finger_right" ctrlrange="0 0.04" kp="100" kv="5" forcerange="-20 20"/>
  </actuator>
  <keyframe>
    <key name="home" qpos="0 -0.785 0 -2.356 0 1.571 0.785 0.04 0.04 0 0.45 -0.2 0.425 1 0 0 0" ctrl="0 -0.785 0 -2.356 0 1.571 0.785 0.04 0.04"/>
  </keyframe>
</mujoco>
