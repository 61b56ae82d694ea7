"""The world: simulated quadrotors with autopilots, the environment, and per-agent sensors."""
