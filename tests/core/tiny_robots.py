"""Tiny robots whose distances have closed forms, shared by the collision and damper tests."""

SLIDER = """<?xml version="1.0"?>
<robot name="slider">
  <link name="base"/>
  <joint name="j1" type="prismatic">
    <parent link="base"/><child link="carriage"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/>
  </joint>
  <link name="carriage"/>
  <joint name="j2" type="prismatic">
    <parent link="carriage"/><child link="ball"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/>
  </joint>
  <link name="ball">
    <collision><origin xyz="0 0.1 0"/><geometry><sphere radius="0.05"/></geometry></collision>
  </link>
</robot>
"""
"""Two prismatic joints (x, then y) carrying a sphere of radius 0.05 m, 0.1 m along y from
the second joint: its centre is (q1, q2 + 0.1, 0) in the base frame."""
