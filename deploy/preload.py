"""Imported once by the agents' fork server (deploy.spawn): everything an agent process loads, loaded here.

One BLAS thread (an agent's matrices are 3x3 to 6x6, and a process with idle BLAS threads is not one to
fork from); the compiled kernels loaded; then ``gc.freeze()`` moves every object made so far out of the
collector's sight, so collections in the agents never write to (and un-share) the pages that hold them.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import gc

import mavswarm.agent.node  # noqa: F401 - imported for its modules (numpy, scipy, filterpy, protobuf, zenoh), no session opened
from mavswarm.agent import kernel

kernel.warm_up()
gc.collect()
gc.freeze()
