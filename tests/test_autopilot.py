"""AutopilotState (tiltlink/mavlink/autopilot.py): who the autopilot is, and when the vehicle is airborne."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from tiltlink.mavlink.autopilot import FLYING_TYPES, GROUND_TYPES, NOT_A_VEHICLE_TYPES, AutopilotState

S = 1_000_000_000  # ns
ARDUPILOT = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
IN_AIR_STATES = (mavlink2.MAV_LANDED_STATE_IN_AIR, mavlink2.MAV_LANDED_STATE_TAKEOFF, mavlink2.MAV_LANDED_STATE_LANDING)
ON_GROUND_STATES = (mavlink2.MAV_LANDED_STATE_UNDEFINED, mavlink2.MAV_LANDED_STATE_ON_GROUND)
MAV_TYPES = {k: v.name for k, v in mavlink2.enums["MAV_TYPE"].items() if v.name != "MAV_TYPE_ENUM_END"}


def test_every_mav_type_of_the_protocol_is_classified_once_under_its_name():
    tables = (FLYING_TYPES, GROUND_TYPES, NOT_A_VEHICLE_TYPES)
    assert sorted(k for t in tables for k in t) == sorted(MAV_TYPES)
    for table in tables:
        for value, name in table.items():
            assert MAV_TYPES[value] == f"MAV_TYPE_{name}"
    flying = {MAV_TYPES[k] for k in FLYING_TYPES}
    for word in ("ROTOR", "VTOL", "WING", "HELICOPTER", "AIRSHIP", "COAXIAL"):
        assert {n for n in MAV_TYPES.values() if word in n} <= flying, word


@pytest.mark.parametrize("mav_type", sorted(FLYING_TYPES))
def test_a_flying_type_is_airborne_when_armed_or_in_air(mav_type):
    state = AutopilotState()
    assert state.heartbeat(1, 1, mav_type, ARDUPILOT, ARMED, 0)
    assert state.airborne(0)
    state.heartbeat(1, 1, mav_type, ARDUPILOT, DISARMED, S)
    assert not state.airborne(S)
    for landed in ON_GROUND_STATES:
        assert state.extended_sys_state(1, 1, landed, S)
        assert not state.airborne(S)
    for landed in IN_AIR_STATES:  # disarmed but in air (a glider, an armed flag lost): still airborne
        state.extended_sys_state(1, 1, landed, S)
        assert state.airborne(S)


@pytest.mark.parametrize("mav_type", sorted(GROUND_TYPES))
def test_a_ground_vehicle_boat_or_unknown_type_is_never_airborne(mav_type):
    state = AutopilotState()
    assert state.heartbeat(1, 1, mav_type, ARDUPILOT, ARMED, 0)
    for landed in IN_AIR_STATES:
        state.extended_sys_state(1, 1, landed, 0)
        assert not state.airborne(0)


def test_no_autopilot_is_not_airborne():
    assert not AutopilotState().airborne(0)
    assert AutopilotState().view(0) is None


def test_a_stale_heartbeat_or_landed_state_no_longer_counts():
    state = AutopilotState(stale_s=3.5)
    state.heartbeat(1, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, ARMED, 0)
    assert state.airborne(3 * S)
    assert not state.airborne(4 * S) and not state.fresh(4 * S)
    state.heartbeat(1, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, DISARMED, 4 * S)
    state.extended_sys_state(1, 1, mavlink2.MAV_LANDED_STATE_IN_AIR, 4 * S)
    state.heartbeat(1, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, DISARMED, 7 * S)
    assert state.airborne(7 * S)
    state.heartbeat(1, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, DISARMED, 10 * S)
    assert not state.airborne(10 * S)  # the HEARTBEAT is fresh, the landed state (at 4 s) is not
    assert state.view(10 * S).landed_state is None


@pytest.mark.parametrize(
    "source, mav_type, autopilot",
    [
        ((255, 190), mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID),  # QGroundControl
        ((255, 190), mavlink2.MAV_TYPE_GCS, ARDUPILOT),  # a GCS that fills in the autopilot field
        ((255, 190), mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT),  # a GCS's component claiming to be a vehicle
        ((1, 191), mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID),  # tiltlink's own
        ((1, 197), mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, ARDUPILOT),  # another companion
        ((1, 154), mavlink2.MAV_TYPE_GIMBAL, ARDUPILOT),
        ((1, 100), mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_INVALID),  # a quadrotor type, no autopilot
        ((0, 1), mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT),  # system 0 is broadcast, not a vehicle
    ],
)
def test_a_gcs_companion_or_tiltlink_itself_never_counts(source, mav_type, autopilot):
    state = AutopilotState(own=(1, 191))
    assert not state.heartbeat(*source, mav_type, autopilot, ARMED, 0)
    assert not state.extended_sys_state(*source, mavlink2.MAV_LANDED_STATE_IN_AIR, 0)
    assert not state.airborne(0) and not state.is_autopilot(*source, 0)


def test_tiltlink_itself_never_counts_even_with_a_real_autopilot_field():
    state = AutopilotState(own=(1, 191))
    assert not state.heartbeat(1, 191, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, ARMED, 0)
    assert not state.airborne(0)


def test_one_autopilot_component_1_preferred_and_only_it_speaks_for_the_vehicle():
    state = AutopilotState(own=(1, 191))
    assert state.heartbeat(1, 2, mavlink2.MAV_TYPE_GROUND_ROVER, ARDUPILOT, ARMED, 0)
    assert state.heartbeat(1, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, ARMED, 0)  # component 1 takes over
    assert state.is_autopilot(1, 1, 0) and not state.is_autopilot(1, 2, 0)
    assert not state.heartbeat(1, 2, mavlink2.MAV_TYPE_GROUND_ROVER, ARDUPILOT, ARMED, S)
    assert not state.heartbeat(2, 1, mavlink2.MAV_TYPE_GROUND_ROVER, ARDUPILOT, ARMED, S)  # another vehicle
    state.heartbeat(1, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, DISARMED, S)
    assert not state.extended_sys_state(2, 1, mavlink2.MAV_LANDED_STATE_IN_AIR, S)  # not from the autopilot
    assert not state.airborne(S)
    view = state.view(S)
    assert (view.system_id, view.component_id, view.mav_type, view.armed) == (1, 1, 2, False)
    # Once it is silent, another source may be the autopilot.
    assert state.heartbeat(2, 1, mavlink2.MAV_TYPE_HEXAROTOR, ARDUPILOT, ARMED, 10 * S)
    assert state.airborne(10 * S) and state.is_autopilot(2, 1, 10 * S)


def test_a_configured_system_id_takes_only_that_systems_autopilot():
    state = AutopilotState(system_id=3)
    assert not state.heartbeat(1, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, ARMED, 0)
    assert state.heartbeat(3, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, ARMED, 0)
    assert state.airborne(0)


def test_once_tiltlinks_system_is_known_only_that_systems_autopilot_counts():
    state = AutopilotState()
    state.set_own((1, 191), same_system=True)  # adopted (or configured) system 1
    assert not state.heartbeat(7, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, ARMED, 0)
    assert state.heartbeat(1, 1, mavlink2.MAV_TYPE_QUADROTOR, ARDUPILOT, ARMED, 0)
