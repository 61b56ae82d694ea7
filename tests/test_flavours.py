"""Autopilot flavours as data (mavswarm.wire.flavours): one contract, run over every flavour — PX4, ArduPilot and
a toy one defined here, which plugs into the vehicle bridge and the simulated fleet without a line of either
changed: registered, it is found by its heartbeat, taken off by its own start-up sequence (in another order than
the built-in ones) and flown, held and resumed by the bridge."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavswarm.vehicle.bridge import STEP_PHASE, Phase
from mavswarm.wire.flavours import ARDUPILOT, PX4, Flavour, Step, flavour, flavour_of_autopilot, names, register, unregister
from mavswarm.wire.mavlink import mav2
from tests.test_vehicle_bridge import Harness, local_position, phases_until_flying

# ---- the toy: a firmware nobody ships, with its own modes, order of start-up and rules ---------------------

TOY_MODES = {"IDLE": 10, "HOVER": 11, "EXTERNAL": 12, "DOWN": 13}


def _toy_set_mode(fw, mode: int, now: float) -> int:
    if mode not in TOY_MODES.values():
        return mav2.MAV_RESULT_UNSUPPORTED
    if mode != TOY_MODES["EXTERNAL"]:
        fw.takeoff_alt = None
    fw.enter(mode)
    return mav2.MAV_RESULT_ACCEPTED


def _toy_takeoff(fw, alt_param: float) -> int:
    if fw.custom_mode != TOY_MODES["EXTERNAL"]:
        return mav2.MAV_RESULT_DENIED
    fw.start_takeoff(alt_param if math.isfinite(alt_param) and alt_param > 0 else fw.sc.mavlink.takeoff_altitude_m)
    return mav2.MAV_RESULT_ACCEPTED


def _toy_loss(fw) -> None:
    if fw.target.kind in ("velocity", "accel"):  # setpoints were flowing, and stopped: hover where it is
        fw.enter(TOY_MODES["HOVER"])


TOY = Flavour(
    name="toy", autopilot=mav2.MAV_AUTOPILOT_GENERIC, modes=TOY_MODES, offboard_mode=TOY_MODES["EXTERNAL"],
    hold_mode=TOY_MODES["HOVER"], boot_mode=TOY_MODES["IDLE"], land_mode=TOY_MODES["DOWN"],
    holding_modes=frozenset({TOY_MODES["IDLE"], TOY_MODES["HOVER"]}),
    startup=(Step.ARM, Step.SET_MODE, Step.TAKEOFF_COMMAND, Step.CLIMB), stream_before_offboard=False,
    encode_mode=lambda mode: (float(mode), 0.0), decode_mode=lambda p2, p3: int(p2),
    name_of=lambda mode: next((k for k, v in TOY_MODES.items() if v == mode), f"TOY{mode}"),
    params=lambda sc, sysid, climb, land: {"TOY_LOSS_S": (sc.autopilot.setpoint_timeout, False), "TOY_DISARM_S": (1.0, False),
                              "TOY_ID": (sysid, True)},
    offboard_timeout_param="TOY_LOSS_S", disarm_delay_param="TOY_DISARM_S", bytewise_params=False, version=1 << 24,
    sends_odometry=False, set_mode=_toy_set_mode, arm_refusal=lambda fw, now: None, takeoff=_toy_takeoff,
    on_disarm=lambda fw: None, on_takeoff_complete=lambda fw: None, on_offboard_loss=_toy_loss,
)


@pytest.fixture
def toy():
    register(TOY)
    yield TOY
    unregister(TOY.name)


ALL = ["px4", "ardupilot", "toy"]


def _flavour(name: str) -> Flavour:
    return {"px4": PX4, "ardupilot": ARDUPILOT, "toy": TOY}[name]


@pytest.mark.parametrize("name", ALL)
def test_the_flavour_data_is_consistent(name, toy):
    fl = flavour(name)
    assert fl is _flavour(name) and name in names() and flavour_of_autopilot(fl.autopilot) is fl
    for mname, mode in fl.modes.items():
        assert fl.mode_name(mode) == mname
        assert fl.mode_from_set_mode(*fl.set_mode_params(mode)) == mode  # DO_SET_MODE's encoding round-trips
    assert {fl.offboard_mode, fl.hold_mode, fl.boot_mode, fl.land_mode} <= set(fl.modes.values())
    assert fl.hold_mode in fl.holding_modes and fl.offboard_mode not in fl.holding_modes
    assert Step.ARM in fl.startup and Step.SET_MODE in fl.startup
    assert fl.startup[-1] in (Step.CLIMB, Step.CLIMB_BY_SETPOINTS)  # the last step climbs
    assert (Step.PRESTREAM in fl.startup) <= fl.stream_before_offboard  # prestreaming is for a mode that needs it
    assert {fl.offboard_timeout_param, fl.disarm_delay_param} <= set(fl.params(_scenario(), 1, 1.0, 0.7))


def _scenario():
    from mavswarm.scenario import load

    return load("exp4")


@pytest.mark.parametrize("name", ALL)
def test_the_bridge_takes_off_flies_holds_and_resumes_every_flavour(name, toy):
    """The contract, end to end over UDP against the simulated firmware of the flavour: the bridge finds the
    flavour by the heartbeat alone, goes through its start-up steps in its order, flies the agent's
    accelerations, holds when the agent falls silent and flies again when it speaks."""
    fl = _flavour(name)
    h = Harness(fl)
    try:
        seen = phases_until_flying(h)
        steps = list(dict.fromkeys(STEP_PHASE[s] for s in fl.startup))
        assert seen == [Phase.CONNECTING, Phase.CONFIGURING, *steps, Phase.FLYING], seen
        assert h.bridge.fl is fl and h.ap.custom_mode == fl.offboard_mode and h.ap.armed
        assert local_position(h)[2] == pytest.approx(h.sc.mavlink.takeoff_altitude_m, abs=0.15)
        p0 = local_position(h).copy()
        for _ in range(45):
            h.step(setpoint_enu=(1.0, 0.0, 0.0))
        assert local_position(h)[0] - p0[0] > 0.5  # the agent's accelerations fly it
        for _ in range(45):
            h.step(setpoint_enu=(-1.0, 0.0, 0.0))  # and stop it
        h.run_until(lambda: h.bridge.phase == Phase.HOLDING, max_s=2.0)  # the agent falls silent
        h.run_until(lambda: h.ap.custom_mode == fl.hold_mode, max_s=1.5)
        held = local_position(h).copy()
        for _ in range(60):
            h.step()
        assert np.linalg.norm(local_position(h) - held) < 0.2  # it holds instead of repeating an acceleration
        h.run_until(lambda: h.ap.custom_mode == fl.offboard_mode, max_s=2.0, setpoint_enu=(0.0, 0.0, 0.0))
        assert h.bridge.phase == Phase.FLYING and h.bridge.counters.holds == 1
        assert h.bridge.status(h.sim.t).flavour == name
    finally:
        h.close()


def test_an_unknown_flavour_names_the_known_ones(toy):
    with pytest.raises(ValueError, match="flavour 'cube': must be one of ardupilot, px4, toy"):
        flavour("cube")
