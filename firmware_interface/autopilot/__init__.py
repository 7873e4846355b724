"""The simulated PX4-flavoured autopilot ``udt-autopilot`` (PROTOCOLS.md sections 1, 2 and 5).

Pipeline per HIL_SENSOR tick (sim time owned by the plant):

    sim_side (PX4 simulator protocol over TCP 4560)
      -> estimator (attitude + position/velocity from HIL sensors only)
      -> commander (arming, modes, offboard keep-alive, failsafes, land detector)
      -> control (position/velocity -> geometric attitude on SO(3) -> moments)
      -> mixer (quad-X allocation, desaturation, thrust curve inversion)
      -> HIL_ACTUATOR_CONTROLS back to the plant
      -> offboard_api (telemetry streams on 14540 / 14550, commands, PARAM protocol)

The autopilot works in NED / FRD internally, as PX4 does: every input and output of it is on
the wire in NED / FRD, so converting to the project's NWU / FLU would only cost time. Records
(``autopilot/est/*``) are converted to W / B as docs/INTERFACES.md asks.
"""
