"""A small MJCF scene of primitives for testing the renderer without the benchmark scene.

A desk (box) on a ground plane, three coloured blocks (one on a free joint), a sphere, a capsule,
a cylinder, an ellipsoid, a small green "LED" box, and a camera named "static" looking down at the
desk from the front. Every geom gets a material because `mjx.ray` indexes `mat_rgba`.
"""

TEST_SCENE_XML = """
<mujoco model="render_test">
  <asset>
    <material name="floor" rgba="0.45 0.45 0.5 1"/>
    <material name="wood" rgba="0.6 0.42 0.25 1"/>
  </asset>
  <visual><global offwidth="256" offheight="256"/></visual>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="floor"/>
    <geom name="desk" type="box" pos="0 0 0.35" size="0.5 0.3 0.05" material="wood"/>
    <geom name="leg" type="box" pos="0 0 0.15" size="0.05 0.05 0.15" material="wood"/>
    <geom name="led" type="box" pos="0.35 0.2 0.41" size="0.03 0.03 0.01" rgba="0 0.3 0 1"/>
    <geom name="hidden" type="box" pos="0 0 1" size="0.1 0.1 0.1" rgba="1 1 1 1" group="3"/>
    <geom name="far_away" type="box" pos="0 40 0.5" size="0.1 0.1 0.1" rgba="1 1 1 1"/>
    <body name="red_block" pos="0 0 0.425">
      <freejoint/>
      <geom name="red_block" type="box" size="0.035 0.025 0.025" rgba="0.9 0.1 0.1 1"/>
    </body>
    <geom name="blue_block" type="box" pos="-0.2 0.05 0.425" size="0.05 0.025 0.025"
          euler="0 0 30" rgba="0.1 0.2 0.9 1"/>
    <geom name="ball" type="sphere" pos="0.25 -0.1 0.45" size="0.05" rgba="0.9 0.8 0.1 1"/>
    <geom name="capsule" type="capsule" fromto="-0.35 -0.15 0.43 -0.15 -0.2 0.43" size="0.03"
          rgba="0.9 0.4 0.8 1"/>
    <geom name="cylinder" type="cylinder" pos="0.2 0.15 0.45" size="0.04 0.05"
          rgba="0.2 0.8 0.8 1" contype="0" conaffinity="0"/>
    <geom name="egg" type="ellipsoid" pos="-0.35 0.15 0.44" size="0.04 0.06 0.04"
          rgba="0.95 0.95 0.95 1" contype="0" conaffinity="0"/>
    <camera name="static" pos="0 -1.2 1.1" xyaxes="1 0 0 0 0.6 0.8" fovy="45"/>
    <camera name="top" pos="0 0 2" xyaxes="1 0 0 0 1 0" fovy="40"/>
  </worldbody>
</mujoco>
"""
