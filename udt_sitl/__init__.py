"""udt-sitl: the companion (``udt_sitl.companion``, what deploys) and the harness that runs it
against the plant and an autopilot (``udt_sitl.harness``: the CLI, launcher, recorder, summary)."""

__version__ = "0.1.0"
