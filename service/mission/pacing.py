"""How the mission driver paces its waits and retries, and the heights it judges a vehicle by.

Kept beside the driver (service/mission/driver.py) so each number says why it is what it is.
Times are simulated seconds (the driver divides them by the time scale).
"""

from __future__ import annotations

# A vehicle found armed above this fraction of the mission altitude at start is already flying:
# it is not armed again nor climbed from the ground (half way up cannot be a vehicle on the ground
# with a drifting barometer, and a vehicle that high is past any take-off transient).
AIRBORNE_FRACTION = 0.5
# The mode switch is asked this often, MODE_RETRY_S apart, before a vehicle is dropped: the
# autopilots refuse OFFBOARD/GUIDED until they have seen the setpoint stream, which a lost
# command or a slow first setpoint can delay by a fraction of a second.
MODE_ATTEMPTS = 3
MODE_RETRY_S = 0.5           # simulated s
# Take-off is done once every vehicle is within 10 % of the altitude: the last metres of a climb
# approach the setpoint asymptotically, and the formation controller takes the rest. An ArduCopter
# vehicle (climbing on its own take-off command) joins the setpoint stream at the same height.
TAKEOFF_REACHED_FRACTION = 0.9
# How often (simulated s) the driver looks again while it waits on the fleet: a tenth of a
# second is one control tick, so a phase never ends later than the tick that finished it.
PHASE_POLL_S = 0.1           # climbing, paused, flying
READY_POLL_S = 0.2           # vehicles connecting / reporting a position; re-engagement checks
ARM_RETRY_S = 1.0            # a refused arm is asked again (the autopilot's pre-arm checks)
# Shut-down: a vehicle more than this high above home (m) counts as still flying even when its
# landed state is unknown, so it is not disarmed in the air.
ALOFT_MIN_M = 1.0

# Reference governor while flying: the reference point slows down when the fleet lags behind
# its formation slots (mean distance, m) and runs at full speed again once it has caught up.
GOVERNOR_FULL_M = 1.0    # at or below this formation error: full speed
GOVERNOR_SLOW_M = 2.5    # at or above: the slowest rate
GOVERNOR_MIN_RATE = 0.2  # never stopped outright, so a vehicle stuck behind an obstacle cannot
                         # hold the whole fleet forever


def governor_rate(formation_error_m: float | None) -> float:
    """Reference time advanced per unit of mission time, from the fleet's formation error.

    Without it, a fleet that had to brake (a failed solve) or detour finds its reference far
    ahead and chases it at the speed limit, where the avoidance constraints are hardest to meet.
    """
    if formation_error_m is None or formation_error_m <= GOVERNOR_FULL_M:
        return 1.0
    frac = (formation_error_m - GOVERNOR_FULL_M) / (GOVERNOR_SLOW_M - GOVERNOR_FULL_M)
    return float(max(GOVERNOR_MIN_RATE, 1.0 - (1.0 - GOVERNOR_MIN_RATE) * min(frac, 1.0)))
