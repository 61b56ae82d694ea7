"""Perception shared by the world, the agent and the vehicle bridge: the WhyCon pattern detector, the
circle pose from a conic, patterns to neighbour centres, camera images on the wire."""
