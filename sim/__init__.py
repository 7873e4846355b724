"""The PyBullet plant: quadrotor + 1-DoF arm + inclined work surface, sensors, truth, HIL bridge.

``sim.plant.Plant`` (physics, truth), ``sim.sensors`` (sensor models), ``sim.bridge`` (PX4 TCP
and ArduPilot UDP servers), ``sim.cli`` (``udt-sim``); see ``sim/README.md``.
"""
