"""Autopilot flavours as data: everything the vehicle bridge and the simulated fleet know of an autopilot family,
one module per flavour (``px4``, ``ardupilot``) holding its mode numbers, its parameters, its start-up sequence
and its firmware's mode rules, each building a ``Flavour`` (``base``) and ``register``ing it. Neither the bridge
nor the simulated fleet names a flavour: a new one is one more such module (tests/test_flavours.py plugs in a
toy one, defined in the test, without touching either).
"""

from mavswarm.wire.flavours import ardupilot, px4
from mavswarm.wire.flavours.base import Flavour, Step, flavour, flavour_of_autopilot, names, register, unregister

PX4 = px4.FLAVOUR
ARDUPILOT = ardupilot.FLAVOUR

__all__ = ["ARDUPILOT", "PX4", "Flavour", "Step", "flavour", "flavour_of_autopilot", "names", "register", "unregister"]
