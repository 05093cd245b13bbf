<!--
  ROBOTIS OP3, written for op3mjx from the numbers in OP3_FACTS.md (kinematic tree, masses and
  inertias of the URDF, joint limits of op3_kinematics_dynamics, servo fit of the public MJCF).

  * Frames: x forward, y left, z up; body_link origin at hip-yaw height between the hips.
  * Every geom has contype = conaffinity = 0: nothing collides unless the scene adds an explicit
    <pair> (op3mjx/scene.py adds the sole spheres, and optionally the body geoms, against the terrain).
    This keeps MJX from paying for foot-foot and self-collision pairs.
  * Soles: each foot is a 0.127 x 0.078 m box (visual) with four r = 5 mm collision spheres at its
    corners, bottom 0.0305 m below the ankle axes, set 13 mm outward like the real sole.
  * Actuators: position servos kp 21.1 N m/rad, force +-5 N m; joints damping 1.084 N m s/rad,
    armature 0.045 kg m^2, frictionloss 0.03 N m. Control range = joint range.
-->
<mujoco model="op3">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <joint damping="1.084" armature="0.045" frictionloss="0.03"/>
    <position kp="21.1" forcerange="-5 5"/>
    <geom contype="0" conaffinity="0" density="0"/>
    <default class="visual">
      <geom group="2" rgba="0.25 0.25 0.28 1"/>
    </default>
    <default class="frame">
      <geom group="2" rgba="0.85 0.85 0.88 1"/>
    </default>
    <default class="sole">
      <geom type="sphere" size="0.005" group="3" rgba="0.9 0.2 0.2 1" friction="1 0.005 0.0001"/>
    </default>
    <default class="body_collision">
      <geom group="3" rgba="0.2 0.6 0.9 0.4"/>
    </default>
  </default>

  <worldbody>
    <body name="body_link" pos="0 0 0.25">
      <freejoint name="root"/>
      <inertial pos="-0.01501 0.00013 0.06582" mass="1.34928"
                fullinertia="3.40499e-3 2.96939e-3 3.17331e-3 5.72e-6 -4.256e-5 -5.9e-7"/>
      <site name="torso" pos="0 0 0" size="0.005"/>
      <site name="imu" pos="-0.015 0 0.066" size="0.008" rgba="1 0.6 0 1"/>
      <geom name="trunk_visual" class="frame" type="box" pos="-0.016 0 0.068" size="0.056 0.065 0.073"/>
      <geom name="trunk_collision" class="body_collision" type="box" pos="-0.016 0 0.068" size="0.056 0.065 0.073"/>
      <camera name="track" mode="trackcom" pos="0.35 -1.1 0.35" xyaxes="0.95 0.31 0 -0.08 0.25 0.96"/>

      <body name="head_pan_link" pos="-0.001 0 0.1365">
        <joint name="head_pan" axis="0 0 1" range="-1.5707963 1.5707963"/>
        <inertial pos="0.00233 0 0.00823" mass="0.01176" fullinertia="3.97e-6 1.65e-6 3.87e-6 0 -3.1e-7 0"/>
        <geom class="visual" type="box" pos="0.0035 0 0.0155" size="0.0165 0.021 0.0155"/>
        <body name="head_tilt_link" pos="0.010 0.019 0.0285">
          <joint name="head_tilt" axis="0 -1 0" range="-1.5707963 1.5707963"/>
          <inertial pos="0.0023 -0.01863 0.0277" mass="0.13631"
                    fullinertia="1.0612e-4 8.721e-5 4.529e-5 1.1e-7 -9.1e-6 8.4e-7"/>
          <geom name="head_visual" class="frame" type="sphere" pos="0.006 -0.019 0.028" size="0.045"/>
          <geom name="head_collision" class="body_collision" type="sphere" pos="0.006 -0.019 0.028" size="0.045"/>
        </body>
      </body>

      <body name="l_sho_pitch_link" pos="-0.001 0.060 0.111">
        <joint name="l_sho_pitch" axis="0 1 0" range="-1.5707963 1.5707963"/>
        <inertial pos="0 0.00823 -0.00233" mass="0.01176" fullinertia="1.65e-6 3.87e-6 3.97e-6 0 0 3.1e-7"/>
        <geom class="visual" type="box" pos="0 0.0155 -0.0035" size="0.021 0.0155 0.0165"/>
        <body name="l_sho_roll_link" pos="0.019 0.0285 -0.010">
          <joint name="l_sho_roll" axis="-1 0 0" range="-0.9424778 1.5707963"/>
          <inertial pos="-0.01844 0.04514 0.00028" mass="0.17758" fullinertia="2.2804e-4 3.042e-5 2.3474e-4 0 0 5.9e-7"/>
          <geom class="visual" type="capsule" fromto="-0.017 0.005 0 -0.017 0.085 0" size="0.016"/>
          <body name="l_el_link" pos="0 0.0904 -0.0001">
            <joint name="l_el" axis="1 0 0" range="-1.5707963 1.5707963"/>
            <inertial pos="-0.019 0.07033 0.0038" mass="0.04127" fullinertia="6.196e-5 1.231e-5 6.854e-5 0 0 -3.72e-6"/>
            <geom class="frame" type="capsule" fromto="-0.019 0.005 0 -0.019 0.135 0" size="0.014"/>
          </body>
        </body>
      </body>

      <body name="r_sho_pitch_link" pos="-0.001 -0.060 0.111">
        <joint name="r_sho_pitch" axis="0 -1 0" range="-1.5707963 1.5707963"/>
        <inertial pos="0 -0.00823 -0.00233" mass="0.01176" fullinertia="1.65e-6 3.87e-6 3.97e-6 0 0 -3.1e-7"/>
        <geom class="visual" type="box" pos="0 -0.0155 -0.0035" size="0.021 0.0155 0.0165"/>
        <body name="r_sho_roll_link" pos="0.019 -0.0285 -0.010">
          <joint name="r_sho_roll" axis="-1 0 0" range="-1.5707963 0.9424778"/>
          <inertial pos="-0.01844 -0.04514 0.00028" mass="0.17758" fullinertia="2.2804e-4 3.042e-5 2.3474e-4 0 0 -5.9e-7"/>
          <geom class="visual" type="capsule" fromto="-0.017 -0.005 0 -0.017 -0.085 0" size="0.016"/>
          <body name="r_el_link" pos="0 -0.0904 -0.0001">
            <joint name="r_el" axis="1 0 0" range="-1.5707963 1.5707963"/>
            <inertial pos="-0.019 -0.07033 0.0038" mass="0.04127" fullinertia="6.196e-5 1.231e-5 6.854e-5 0 0 3.72e-6"/>
            <geom class="frame" type="capsule" fromto="-0.019 -0.005 0 -0.019 -0.135 0" size="0.014"/>
          </body>
        </body>
      </body>

      <body name="l_hip_yaw_link" pos="0 0.035 0">
        <joint name="l_hip_yaw" axis="0 0 -1" range="-1.4137167 1.4137167"/>
        <inertial pos="-0.00157 0 -0.00774" mass="0.01181" fullinertia="1.51e-6 4.30e-6 4.12e-6 0 1e-8 0"/>
        <geom class="visual" type="box" pos="-0.0015 0 -0.0155" size="0.0225 0.013 0.0155"/>
        <body name="l_hip_roll_link" pos="-0.024 0 -0.0285">
          <joint name="l_hip_roll" axis="-1 0 0" range="-0.9424778 0.9424778"/>
          <inertial pos="0.00388 0.00028 -0.01214" mass="0.17886"
                    fullinertia="4.661e-5 1.2523e-4 1.0857e-4 -1.01e-6 -1.31e-6 -6e-8"/>
          <geom class="visual" type="box" pos="0.004 0.002 -0.012" size="0.04 0.021 0.023"/>
          <body name="l_hip_pitch_link" pos="0.0241 0.019 0">
            <joint name="l_hip_pitch" axis="0 1 0" range="-1.2566371 1.2566371"/>
            <inertial pos="0.00059 -0.01901 -0.08408" mass="0.11543"
                      fullinertia="1.0499e-4 9.613e-5 2.493e-5 -1e-8 -7.1e-7 3.53e-6"/>
            <geom class="frame" type="capsule" fromto="0 -0.019 -0.012 0 -0.019 -0.098" size="0.018"/>
            <body name="l_knee_link" pos="0 0 -0.11015">
              <joint name="l_knee" axis="0 1 0" range="-0.3141593 2.1991149"/>
              <inertial pos="0 -0.02151 -0.055" mass="0.04015" fullinertia="3.715e-5 2.751e-5 1.511e-5 0 0 0"/>
              <geom class="frame" type="capsule" fromto="0 -0.02 -0.012 0 -0.02 -0.098" size="0.016"/>
              <geom name="l_knee_collision" class="body_collision" type="sphere" pos="0.012 -0.02 0" size="0.018"/>
              <body name="l_ank_pitch_link" pos="0 0 -0.110">
                <joint name="l_ank_pitch" axis="0 -1 0" range="-1.4137167 1.4137167"/>
                <inertial pos="-0.02022 -0.01872 0.01214" mass="0.17886"
                          fullinertia="4.661e-5 1.2523e-4 1.0857e-4 -1.01e-6 1.31e-6 6e-8"/>
                <geom class="visual" type="box" pos="-0.02 -0.017 0.012" size="0.04 0.021 0.023"/>
                <body name="l_ank_roll_link" pos="-0.0241 -0.019 0">
                  <joint name="l_ank_roll" axis="1 0 0" range="-1.4137167 1.4137167"/>
                  <inertial pos="0.02373 0.01037 -0.0276" mass="0.06934"
                            fullinertia="4.034e-5 7.874e-5 1.1579e-4 -1.9e-7 1.2e-7 1.01e-6"/>
                  <geom name="l_sole_visual" class="frame" type="box" pos="0.024 0.0125 -0.0265" size="0.0635 0.039 0.004"/>
                  <site name="l_sole" pos="0.024 0 -0.0305" size="0.004"/>
                  <geom name="l_sole_fo" class="sole" pos="0.0825 0.0465 -0.0255"/>
                  <geom name="l_sole_fi" class="sole" pos="0.0825 -0.0215 -0.0255"/>
                  <geom name="l_sole_bo" class="sole" pos="-0.0345 0.0465 -0.0255"/>
                  <geom name="l_sole_bi" class="sole" pos="-0.0345 -0.0215 -0.0255"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>

      <body name="r_hip_yaw_link" pos="0 -0.035 0">
        <joint name="r_hip_yaw" axis="0 0 -1" range="-1.4137167 1.4137167"/>
        <inertial pos="-0.00157 0 -0.00774" mass="0.01181" fullinertia="1.51e-6 4.30e-6 4.12e-6 0 1e-8 0"/>
        <geom class="visual" type="box" pos="-0.0015 0 -0.0155" size="0.0225 0.013 0.0155"/>
        <body name="r_hip_roll_link" pos="-0.024 0 -0.0285">
          <joint name="r_hip_roll" axis="-1 0 0" range="-0.9424778 0.9424778"/>
          <inertial pos="0.00388 -0.00028 -0.01214" mass="0.17886"
                    fullinertia="4.661e-5 1.2523e-4 1.0857e-4 1.01e-6 -1.31e-6 6e-8"/>
          <geom class="visual" type="box" pos="0.004 -0.002 -0.012" size="0.04 0.021 0.023"/>
          <body name="r_hip_pitch_link" pos="0.0241 -0.019 0">
            <joint name="r_hip_pitch" axis="0 -1 0" range="-1.2566371 1.2566371"/>
            <inertial pos="0.00059 0.01901 -0.08408" mass="0.11543"
                      fullinertia="1.0499e-4 9.613e-5 2.493e-5 1e-8 -7.1e-7 -3.53e-6"/>
            <geom class="frame" type="capsule" fromto="0 0.019 -0.012 0 0.019 -0.098" size="0.018"/>
            <body name="r_knee_link" pos="0 0 -0.11015">
              <joint name="r_knee" axis="0 -1 0" range="-2.1991149 0.3141593"/>
              <inertial pos="0 0.02151 -0.055" mass="0.04015" fullinertia="3.715e-5 2.751e-5 1.511e-5 0 0 0"/>
              <geom class="frame" type="capsule" fromto="0 0.02 -0.012 0 0.02 -0.098" size="0.016"/>
              <geom name="r_knee_collision" class="body_collision" type="sphere" pos="0.012 0.02 0" size="0.018"/>
              <body name="r_ank_pitch_link" pos="0 0 -0.110">
                <joint name="r_ank_pitch" axis="0 1 0" range="-1.4137167 1.4137167"/>
                <inertial pos="-0.02022 0.01872 0.01214" mass="0.17886"
                          fullinertia="4.661e-5 1.2523e-4 1.0857e-4 1.01e-6 1.31e-6 -6e-8"/>
                <geom class="visual" type="box" pos="-0.02 0.017 0.012" size="0.04 0.021 0.023"/>
                <body name="r_ank_roll_link" pos="-0.0241 0.019 0">
                  <joint name="r_ank_roll" axis="1 0 0" range="-1.4137167 1.4137167"/>
                  <inertial pos="0.02373 -0.01037 -0.0276" mass="0.06934"
                            fullinertia="4.034e-5 7.874e-5 1.1579e-4 1.9e-7 1.2e-7 -1.01e-6"/>
                  <geom name="r_sole_visual" class="frame" type="box" pos="0.024 -0.0125 -0.0265" size="0.0635 0.039 0.004"/>
                  <site name="r_sole" pos="0.024 0 -0.0305" size="0.004"/>
                  <geom name="r_sole_fo" class="sole" pos="0.0825 -0.0465 -0.0255"/>
                  <geom name="r_sole_fi" class="sole" pos="0.0825 0.0215 -0.0255"/>
                  <geom name="r_sole_bo" class="sole" pos="-0.0345 -0.0465 -0.0255"/>
                  <geom name="r_sole_bi" class="sole" pos="-0.0345 0.0215 -0.0255"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="head_pan" joint="head_pan" ctrlrange="-1.5707963 1.5707963"/>
    <position name="head_tilt" joint="head_tilt" ctrlrange="-1.5707963 1.5707963"/>
    <position name="l_sho_pitch" joint="l_sho_pitch" ctrlrange="-1.5707963 1.5707963"/>
    <position name="l_sho_roll" joint="l_sho_roll" ctrlrange="-0.9424778 1.5707963"/>
    <position name="l_el" joint="l_el" ctrlrange="-1.5707963 1.5707963"/>
    <position name="r_sho_pitch" joint="r_sho_pitch" ctrlrange="-1.5707963 1.5707963"/>
    <position name="r_sho_roll" joint="r_sho_roll" ctrlrange="-1.5707963 0.9424778"/>
    <position name="r_el" joint="r_el" ctrlrange="-1.5707963 1.5707963"/>
    <position name="l_hip_yaw" joint="l_hip_yaw" ctrlrange="-1.4137167 1.4137167"/>
    <position name="l_hip_roll" joint="l_hip_roll" ctrlrange="-0.9424778 0.9424778"/>
    <position name="l_hip_pitch" joint="l_hip_pitch" ctrlrange="-1.2566371 1.2566371"/>
    <position name="l_knee" joint="l_knee" ctrlrange="-0.3141593 2.1991149"/>
    <position name="l_ank_pitch" joint="l_ank_pitch" ctrlrange="-1.4137167 1.4137167"/>
    <position name="l_ank_roll" joint="l_ank_roll" ctrlrange="-1.4137167 1.4137167"/>
    <position name="r_hip_yaw" joint="r_hip_yaw" ctrlrange="-1.4137167 1.4137167"/>
    <position name="r_hip_roll" joint="r_hip_roll" ctrlrange="-0.9424778 0.9424778"/>
    <position name="r_hip_pitch" joint="r_hip_pitch" ctrlrange="-1.2566371 1.2566371"/>
    <position name="r_knee" joint="r_knee" ctrlrange="-2.1991149 0.3141593"/>
    <position name="r_ank_pitch" joint="r_ank_pitch" ctrlrange="-1.4137167 1.4137167"/>
    <position name="r_ank_roll" joint="r_ank_roll" ctrlrange="-1.4137167 1.4137167"/>
  </actuator>

  <sensor>
    <accelerometer name="imu_acc" site="imu"/>
    <gyro name="imu_gyro" site="imu"/>
  </sensor>
  <keyframe>
    <!-- The walking module's stance at the param.yaml defaults (OP3_FACTS 8.9): soles flat on the floor,
         torso pitched 7 deg forward, body_link origin 0.247 m above the soles, arms lowered. -->
    <key name="stand"
         qpos="0 0 0.24701 0.99813 0 0.06105 0
               0.00000 0.00000 -0.08727 1.20000 -0.30000 0.08727 -1.20000 0.30000
               0.00000 -0.03984 -0.54969 1.06943 0.64192 -0.03984
               0.00000 0.03984 0.54969 -1.06943 -0.64192 0.03984"
         ctrl="0.00000 0.00000 -0.08727 1.20000 -0.30000 0.08727 -1.20000 0.30000
               0.00000 -0.03984 -0.54969 1.06943 0.64192 -0.03984
               0.00000 0.03984 0.54969 -1.06943 -0.64192 0.03984"/>
  </keyframe>
</mujoco>
