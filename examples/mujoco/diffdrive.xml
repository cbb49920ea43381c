<!--
  A small differential-drive robot for flying ofdr plans in MuJoCo (examples/mujoco/diffdrive.py).

  Frame: the chassis body's origin is the midpoint of the wheel axle at axle height; x forward,
  y left, z up. The robot is a free body (freejoint): gravity presses it onto the floor, and it
  moves only through the friction of its two driven wheels, so wheel slip, pitching on hard
  accelerations and the wheel servos' lag are all in the physics.

  * Two driven wheels (radius 0.035 m, 0.16 m apart), each on a hinge about the world
    y axis (positive = rolling forward), driven by a velocity servo: torque = kv (target - speed),
    clipped to forcerange (the motor's torque limit, 0.4 N m: about the traction limit of the
    wheels, so the hardest planned accelerations slip a little). ctrlrange is the wheel speed
    limit; the bridge overwrites it from the plan's input limits.
  * Two casters, front and back (frictionless spheres, condim 1: they carry load but cannot
    resist motion), so the robot cannot tip forward or backward under braking; the centre of mass
    is over the axle, which puts almost all the weight on the driven wheels.
  * Site "track": the point whose position the plan is about and the position sensor measures. The
    bridge moves it: the axle midpoint for the unicycle, a point ahead of the axle for the double
    integrator (the offset point of the feedback linearisation).
  * Sensors: the tracked point's position and velocity, the chassis orientation (heading), the
    wheel speeds (encoders). What the controller sees is only what the plan's sensor model says
    (position, optionally heading) plus the plan's measurement noise, added by the bridge.

  Obstacles, the goal region and the workspace outline are added per map by the bridge
  (mujoco.MjSpec), as extruded convex polygons. By default they are visual only: the plan's risk
  event is the tracked point being inside a polygon (a point robot, as ofdr validate counts it), and
  a solid obstacle would stop the robot at its footprint, which the plan does not model.
-->
<mujoco model="ofdr-diffdrive">
  <compiler angle="radian" autolimits="true"/>
  <!-- implicitfast: the velocity servos' damping is integrated implicitly (stable at a stiff kv). -->
  <option timestep="0.002" integrator="implicitfast" gravity="0 0 -9.81"/>

  <default>
    <geom contype="1" conaffinity="1" solref="0.005 1" solimp="0.95 0.99 0.001"/>
    <default class="wheel">
      <!-- The tyre: a sphere of the wheel's radius touches the floor at one point under the hub (a
           cylinder touches at both tread edges, whose different ground speeds in a turn scrub and
           resist turning far more than a real tyre's narrow contact patch). Rubber on a hard
           floor: sliding friction 1.0; the torsional and rolling terms are unused at condim 3. -->
      <geom type="sphere" size="0.035" mass="0.15" friction="1.0 0.005 0.0001" condim="3" group="3"/>
      <!-- armature: the gear motor's reflected rotor inertia; damping: bearing and gearbox losses -->
      <joint type="hinge" axis="0 0 1" armature="0.0002" damping="0.0005"/>
    </default>
    <default class="caster">
      <!-- priority: MuJoCo otherwise takes the larger condim and friction of the pair (the floor's) -->
      <geom type="sphere" size="0.0125" mass="0.02" condim="1" priority="1" friction="0 0 0"
            rgba="0.6 0.6 0.6 1"/>
    </default>
    <default class="ghost">
      <!-- visual only: no contacts and no mass -->
      <geom contype="0" conaffinity="0" group="2" density="0"/>
    </default>
  </default>

  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <worldbody>
    <light name="sun" pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" friction="1.0 0.005 0.0001" rgba="0.85 0.85 0.8 1"/>

    <body name="chassis" pos="0 0 0.035">
      <freejoint name="root"/>
      <!-- battery plate and electronics, 2 kg, its centre 5 mm behind the axle: the robot rests on
           its wheels and, lightly, on the back caster -->
      <geom name="chassis" type="box" size="0.1 0.065 0.015" pos="-0.005 0 0" mass="2.0" contype="0"
            conaffinity="0" rgba="0.2 0.4 0.8 1"/>
      <geom name="nose" class="ghost" type="sphere" size="0.012" pos="0.09 0 0.02" rgba="1 1 1 1"/>
      <site name="axle" pos="0 0 0" size="0.006" rgba="0 0 0 1"/>
      <site name="track" pos="0 0 0" size="0.01" rgba="1 0.5 0 1"/>
      <!-- Wheel bodies: local z (the cylinder's axis and the hinge) along the world y axis. -->
      <body name="left_wheel" pos="0 0.08 0" euler="-1.5707963267948966 0 0">
        <joint name="left" class="wheel"/>
        <geom name="left_wheel" class="wheel"/>
        <geom name="left_rim" class="ghost" type="cylinder" size="0.035 0.01" rgba="0.15 0.15 0.15 1"/>
      </body>
      <body name="right_wheel" pos="0 -0.08 0" euler="-1.5707963267948966 0 0">
        <joint name="right" class="wheel"/>
        <geom name="right_wheel" class="wheel"/>
        <geom name="right_rim" class="ghost" type="cylinder" size="0.035 0.01" rgba="0.15 0.15 0.15 1"/>
      </body>
      <!-- casters: sphere bottoms 1 mm above the floor when level (axle height 0.035 = 0.0215 +
           0.0125 + 0.001), so the wheels carry the weight and a caster only stops pitching -->
      <geom name="front_caster" class="caster" pos="0.085 0 -0.0215"/>
      <geom name="back_caster" class="caster" pos="-0.085 0 -0.0215"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="left" joint="left" kv="0.1" ctrlrange="-30 30" forcerange="-0.4 0.4"/>
    <velocity name="right" joint="right" kv="0.1" ctrlrange="-30 30" forcerange="-0.4 0.4"/>
  </actuator>

  <sensor>
    <framepos name="track_pos" objtype="site" objname="track"/>
    <framelinvel name="track_vel" objtype="site" objname="track"/>
    <!-- xbody: the body frame itself (objtype "body" would be its principal inertia frame) -->
    <framequat name="chassis_quat" objtype="xbody" objname="chassis"/>
    <jointvel name="left_speed" joint="left"/>
    <jointvel name="right_speed" joint="right"/>
  </sensor>
</mujoco>
