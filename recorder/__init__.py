"""Recording, replay and analysis of runs."""
