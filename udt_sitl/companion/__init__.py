"""The companion: what deploys to a companion computer (``udt-offboard``).

The static-equilibrium force model, the wrench observer, the controllers, the mission and the
offboard node. Imports ``firmware_interface``, numpy, scipy and filterpy only: never the plant
(PyBullet), the recorder (Rerun) or the harness.
"""
