<!-- The A-axis model with a floor, a light and a camera, for viewing and rendering. -->
<mujoco model="a_axis scene">
  <include file="a_axis.xml"/>

  <statistic center="0 0.1 0.85" extent="1.4"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="135" elevation="-20"/>
  </visual>

  <worldbody>
    <light name="key_light" pos="1.5 -1.5 3" dir="-0.45 0.45 -0.77" directional="true"/>
    <geom name="floor" type="plane" size="3 3 0.05" pos="0 0 0" contype="0" conaffinity="0"
          rgba="0.82 0.84 0.86 1"/>
    <camera name="head" pos="1.9 -1.9 1.7" mode="targetbody" target="gear"/>
  </worldbody>
</mujoco>
