"""Talking to flight firmware from both sides, plus a PX4-flavoured simulated autopilot.

Depends on pymavlink and numpy only (ARCHITECTURE.md)."""
