"""The tests: unit/ mirrors the packages (firmware_interface/, sim/, udt_sitl/), integration/
runs real processes on 127.0.0.1, system/ real SITL binaries; shared helpers in helpers/."""
