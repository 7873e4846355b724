"""The companion's read-back of the firmware parameters a run needs (udt_sitl.companion.offboard.ParamCheck,
issue 12 item 2): asked by name, again each second until answered; a differing value or none
within the timeout is the abort line before flight, naming the parameter."""

from __future__ import annotations

import struct

from firmware_interface.dialects import get_dialect
from udt_sitl.companion.offboard import PARAM_RETRY_US, PARAM_TIMEOUT_US, ParamCheck


def test_asks_for_every_pending_name_once_a_second() -> None:
    pc = ParamCheck({"THR_MDL_FAC": 1.0, "COM_RC_IN_MODE": 4.0})
    assert pc.due(0) == ["THR_MDL_FAC", "COM_RC_IN_MODE"]
    assert pc.due(PARAM_RETRY_US - 1) == []
    pc.on_value("THR_MDL_FAC", 1.0)
    pc.on_value("SOMETHING_ELSE", 3.0)  # not expected: ignored
    assert pc.due(PARAM_RETRY_US) == ["COM_RC_IN_MODE"]
    pc.on_value("COM_RC_IN_MODE", 4.0)
    assert pc.pending == [] and pc.due(10 * PARAM_RETRY_US) == [] and pc.error(0) == ""


def test_a_value_that_did_not_take_is_named() -> None:
    pc = ParamCheck({"THR_MDL_FAC": 1.0})
    pc.due(0)
    pc.on_value("THR_MDL_FAC", 0.0)  # PX4 as shipped: the thrust model stayed 0
    assert pc.error(0) == "parameter THR_MDL_FAC is 0 on the autopilot, the run needs 1"


def test_float32_storage_is_not_a_mismatch() -> None:
    # PX4 and ArduPilot store REAL32: 3.3 comes back as the nearest float32
    f32 = struct.unpack("<f", struct.pack("<f", 3.3))[0]
    pc = ParamCheck({"MPC_XY_VEL_MAX": 3.3})
    pc.on_value("MPC_XY_VEL_MAX", f32)
    assert pc.error(0) == ""


def test_silence_times_out_naming_the_missing_parameter() -> None:
    pc = ParamCheck({"NO_SUCH_PARAM": 1.0})
    pc.due(5_000_000)
    assert pc.error(5_000_000 + PARAM_TIMEOUT_US) == ""
    err = pc.error(5_000_000 + PARAM_TIMEOUT_US + 1)
    assert "NO_SUCH_PARAM not read back within 20 s" in err


def test_px4_int32_read_back_is_decoded_bytewise() -> None:
    # PX4 carries an INT32 parameter's bits in PARAM_VALUE's float (MAV_PARAM_TYPE_INT32 = 6)
    d = get_dialect("px4")
    wire = struct.unpack("<f", struct.pack("<i", 4))[0]
    pc = ParamCheck({"COM_RC_IN_MODE": 4.0})
    pc.on_value("COM_RC_IN_MODE", d.param_value(wire, 6))
    assert pc.error(0) == ""
