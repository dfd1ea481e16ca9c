"""Core layer: kinematics, measures, the IK step, limits and value types.

Pure functions and small value objects. May import numpy and pinocchio only: no threads,
clocks, sockets, environment variables or logging setup.
"""
