"""The vehicle bridge: one MAV's autopilot (MAVLink) on one side, its agent's two Zenoh keys on the other."""
