"""The harness around the companion: ``udt-sitl`` (the CLI), the launcher of the three programs,
the real SITL builds, the Rerun recorder and the run summary. Not deployed to a vehicle."""
