"""One MAV's companion computer: localization of anonymous neighbours and the swarm rules."""
