"""Scenario configuration for the companion's users (re-export of the shared schema).

The schema lives in ``firmware_interface.scenario`` because the plant and the simulated
autopilot read the same file; see that module for the frames and the validation rules.
"""

from firmware_interface.scenario import *  # noqa: F403
from firmware_interface.scenario import (  # noqa: F401
    named_scenarios,
    resolve,
    schema_rows,
    to_dict,
)
