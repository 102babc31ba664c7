<!--
  mdteleop remote scene: a 7-DoF arm with the kinematics of the KUKA LWR 4 (DH parameters
  and limits in mdteleop/mujoco/lwr.py, with their sources), a wrist force/torque sensor
  (a welded body, as a JR3 is mounted between the flange and the tool), a probe with four
  distance sensors around it, a table, and the object (a slab whose top face is the
  scenario's plane; its stiffness areas are added by mdteleop.mujoco.scene).

  Frames: world z up, metres, kilograms. The arm's body frames are all aligned with the
  world in the zero configuration (arm straight up); the joint axes then follow from the
  DH table: z, -y, z, +y, z, -y, z. mdteleop.mujoco.scene places the base, the object,
  the sensor rays and the camera from the scenario, and tests/mujoco checks the forward
  kinematics against the DH parameters.

  The tool tip's contact with the object is computed by mdteleop (Kelvin-Voigt or
  Hunt-Crossley on the penetration, as in the built-in world) and applied as an external
  force, so the object has the stiffness it is configured with in N/m; MuJoCo's own contact
  solver is not used (every geom has contype = conaffinity = 0). Geom groups: 0 visual
  marks (stiffness areas, floor, table legs), 1 the environment the distance sensors see
  (object, table top), 2 the robot.
-->
<mujoco model="mdteleop_lwr_liver">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="640" offheight="480" fovy="40"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.1 0.1 0.1"/>
    <rgba haze="0.85 0.87 0.9 1"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0" group="2"/>
    <joint armature="0.05" damping="0" limited="true" solreflimit="0.004 1"/>
    <motor ctrllimited="true"/>
    <default class="link">
      <geom type="capsule" size="0.06" rgba="1.0 0.45 0.0 1"/>
    </default>
    <default class="env">
      <geom group="1"/>
    </default>
    <default class="mark">
      <geom group="0" mass="0"/>
    </default>
  </default>
  <asset>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.62 0.63 0.65" rgb2="0.55 0.56 0.58" width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="8 8"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.78 0.82 0.88" rgb2="0.42 0.46 0.52" width="64" height="64"/>
    <material name="table" rgba="0.72 0.6 0.45 1"/>
    <material name="object" rgba="0.5 0.17 0.13 1" specular="0.3" shininess="0.5"/>
    <material name="steel" rgba="0.72 0.74 0.76 1"/>
    <material name="dark" rgba="0.2 0.2 0.22 1"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.4 -0.6 1.8" dir="-0.25 0.35 -1" diffuse="0.55 0.55 0.55" castshadow="false"/>
    <light name="fill" pos="-0.8 0.8 1.5" dir="0.4 -0.4 -1" diffuse="0.25 0.25 0.25" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.8" material="floor" group="0"/>
    <camera name="scene" pos="0.55 -0.75 0.45" fovy="40"/>

    <body name="table" pos="-0.15 0 -0.1">
      <geom name="table_top" class="env" type="box" size="0.75 0.5 0.02" pos="0 0 -0.02" material="table"/>
      <geom class="mark" type="box" size="0.03 0.03 0.34" pos="0.68 0.43 -0.38" material="table"/>
      <geom class="mark" type="box" size="0.03 0.03 0.34" pos="-0.68 0.43 -0.38" material="table"/>
      <geom class="mark" type="box" size="0.03 0.03 0.34" pos="0.68 -0.43 -0.38" material="table"/>
      <geom class="mark" type="box" size="0.03 0.03 0.34" pos="-0.68 -0.43 -0.38" material="table"/>
    </body>

    <body name="object" pos="0 0 0">
      <geom name="slab" class="env" type="box" size="0.15 0.12 0.03" pos="0 0 -0.03" material="object"/>
    </body>

    <body name="lwr_base" pos="-0.55 0 -0.1">
      <geom type="cylinder" size="0.07 0.055" pos="0 0 0.055" rgba="0.25 0.25 0.27 1" mass="2.0"/>
      <body name="link1" pos="0 0 0.11">
        <joint name="j1" axis="0 0 1" range="-2.967 2.967"/>
        <geom class="link" fromto="0 0 0.01 0 0 0.2" mass="2.7"/>
        <body name="link2" pos="0 0 0.2">
          <joint name="j2" axis="0 -1 0" range="-2.094 2.094"/>
          <geom class="link" fromto="0 0 0 0 0 0.2" mass="2.7"/>
          <body name="link3" pos="0 0 0.2">
            <joint name="j3" axis="0 0 1" range="-2.967 2.967"/>
            <geom class="link" fromto="0 0 0 0 0 0.2" mass="2.5"/>
            <body name="link4" pos="0 0 0.2">
              <joint name="j4" axis="0 1 0" range="-2.094 2.094"/>
              <geom class="link" fromto="0 0 0 0 0 0.2" mass="2.5"/>
              <body name="link5" pos="0 0 0.2">
                <joint name="j5" axis="0 0 1" range="-2.967 2.967"/>
                <geom class="link" fromto="0 0 0 0 0 0.17" size="0.055" mass="1.7"/>
                <body name="link6" pos="0 0 0.19">
                  <joint name="j6" axis="0 -1 0" range="-2.094 2.094"/>
                  <geom type="sphere" size="0.06" rgba="0.55 0.56 0.58 1" mass="1.6"/>
                  <body name="link7" pos="0 0 0.078">
                    <joint name="j7" axis="0 0 1" range="-2.967 2.967"/>
                    <geom type="cylinder" size="0.04 0.012" pos="0 0 -0.012" rgba="0.25 0.25 0.27 1" mass="0.3"/>
                    <site name="flange" pos="0 0 0"/>
                    <body name="ft_sensor" pos="0 0 0">
                      <geom name="jr3" type="cylinder" size="0.0335 0.0125" pos="0 0 0.0125" material="steel" mass="0.15"/>
                      <body name="tool" pos="0 0 0.025">
                        <site name="ft" pos="0 0 0"/>
                        <geom type="cylinder" size="0.03 0.004" pos="0 0 0.004" material="dark" mass="0.05"/>
                        <geom type="capsule" fromto="0 0 0.008 0 0 0.113" size="0.006" material="steel" mass="0.06"/>
                        <geom name="tip" type="sphere" size="0.006" pos="0 0 0.119" rgba="0.9 0.9 0.92 1" mass="0.01"/>
                        <site name="tip" pos="0 0 0.125" size="0.002"/>
                        <site name="tool_com" pos="0 0 0.05" size="0.002"/>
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
  </worldbody>
  <actuator>
    <motor name="m1" joint="j1" ctrlrange="-176 176"/>
    <motor name="m2" joint="j2" ctrlrange="-176 176"/>
    <motor name="m3" joint="j3" ctrlrange="-100 100"/>
    <motor name="m4" joint="j4" ctrlrange="-100 100"/>
    <motor name="m5" joint="j5" ctrlrange="-100 100"/>
    <motor name="m6" joint="j6" ctrlrange="-38 38"/>
    <motor name="m7" joint="j7" ctrlrange="-38 38"/>
  </actuator>
  <sensor>
    <force name="ft_force" site="ft"/>
    <torque name="ft_torque" site="ft"/>
    <accelerometer name="tool_acc" site="tool_com"/>
  </sensor>
</mujoco>
