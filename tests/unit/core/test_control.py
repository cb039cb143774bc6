"""The waypoint follower: turn in place, straight legs, and legs driven in reverse.

The closed-loop tests integrate an ideal skid-steer body (unicycle kinematics from the wheel
speeds) at the drive task's 20 ms period and check where it ends up against the leg.
"""

from __future__ import annotations

import itertools
import math

import pytest

from marted.control import ARC_SPIN_ABOVE_RAD, SPIN_ABOVE_RAD, FollowCommand, FollowParams, corner, follow_step
from marted.geometry import wrap_pi

PARAMS = FollowParams(max_speed_m_s=0.4, max_accel_m_s2=0.8, max_turn_rate_rad_s=math.radians(45.0), track_m=0.5)
DT_S = 0.02


def _drive(x: float, y: float, yaw: float, start: tuple[float, float], goal: tuple[float, float], *,
           reverse: bool = False, turning: bool = True, final_yaw: float | None = None,
           max_steps: int = 5000) -> tuple[float, float, float, list[FollowCommand]]:
    """Run the follower in closed loop on a unicycle body until it reports arrival."""
    commands: list[FollowCommand] = []
    for _ in range(max_steps):
        cmd = follow_step(x, y, yaw, start, goal, PARAMS, turning, final_yaw, reverse)
        commands.append(cmd)
        if cmd.mode == "arrived":
            return x, y, yaw, commands
        if cmd.mode == "drive":
            turning = False
        v = 0.5 * (cmd.left_m_s + cmd.right_m_s)
        omega = (cmd.right_m_s - cmd.left_m_s) / PARAMS.track_m
        x += v * math.cos(yaw) * DT_S
        y += v * math.sin(yaw) * DT_S
        yaw = wrap_pi(yaw + omega * DT_S)
    raise AssertionError("the follower never arrived")


def _cross(x: float, y: float, start: tuple[float, float], goal: tuple[float, float]) -> float:
    ux, uy = goal[0] - start[0], goal[1] - start[1]
    n = math.hypot(ux, uy)
    return (-(x - start[0]) * uy + (y - start[1]) * ux) / n


def test_forward_leg_turns_first_then_drives_to_the_goal() -> None:
    start, goal = (0.0, 0.0), (0.0, 1.5)
    x, y, _, cmds = _drive(0.0, 0.0, 0.0, start, goal)
    assert cmds[0].mode == "turn"
    # A turn in place: wheels opposite, no forward speed.
    assert cmds[0].left_m_s == pytest.approx(-cmds[0].right_m_s)
    assert math.hypot(x - goal[0], y - goal[1]) <= PARAMS.arrive_tolerance_m + 0.01
    speeds = [0.5 * (c.left_m_s + c.right_m_s) for c in cmds if c.mode == "drive"]
    assert max(speeds) == pytest.approx(PARAMS.max_speed_m_s, rel=0.02)
    assert min(speeds) > 0.0


def test_forward_leg_closes_a_cross_track_offset() -> None:
    start, goal = (0.0, 0.0), (3.0, 0.0)
    offset = 0.08
    _, y, yaw, cmds = _drive(0.0, offset, 0.0, start, goal, turning=False)
    assert abs(y) < 0.01
    assert abs(yaw) < math.radians(3.0)
    assert cmds[0].cross_track_m == pytest.approx(offset)
    # Left of the line, moving forward: steer clockwise (right wheel slower).
    assert cmds[0].right_m_s < cmds[0].left_m_s


@pytest.mark.parametrize("offset_m", [0.08, -0.08])
def test_reverse_leg_backs_along_the_line_without_turning(offset_m: float) -> None:
    # The rover faces +x and backs 1.2 m toward -x, starting off the line.
    start, goal = (2.0, offset_m), (0.8, 0.0)
    # The leg is from (2, 0) to (0.8, 0); the rover begins beside its start.
    leg_start = (2.0, 0.0)
    x, y, yaw, cmds = _drive(start[0], start[1], 0.0, leg_start, goal, reverse=True, turning=False)
    assert all(c.mode != "turn" for c in cmds)
    drive = [c for c in cmds if c.mode == "drive"]
    assert all(c.left_m_s + c.right_m_s < 0.0 for c in drive)
    # Reverse is slower: the LIDAR does not look where the rover goes.
    assert max(abs(0.5 * (c.left_m_s + c.right_m_s)) for c in drive) <= PARAMS.reverse_speed_m_s + 1e-9
    assert math.hypot(x - goal[0], y - goal[1]) <= PARAMS.arrive_tolerance_m + 0.01
    # The same law as forwards: most of the offset is gone within the 1.2 m leg.
    assert abs(_cross(x, y, leg_start, goal)) < 0.3 * abs(offset_m)
    # Still facing +x: it backed, it did not turn around.
    assert abs(wrap_pi(yaw)) < math.radians(5.0)
    # The offset shrank all along the way (no overshoot to the other side).
    crosses = [abs(c.cross_track_m) for c in drive]
    assert all(b <= a + 1e-9 for a, b in itertools.pairwise(crosses))
    assert all(math.copysign(1.0, c.cross_track_m) == math.copysign(1.0, -offset_m) for c in drive)


def test_reverse_leg_heading_error_is_against_the_back() -> None:
    # Facing +x, a leg toward -x: in reverse the rover is aligned, forward it is 180 deg off.
    cmd_rev = follow_step(1.0, 0.0, 0.0, (1.0, 0.0), (0.0, 0.0), PARAMS, True, None, True)
    cmd_fwd = follow_step(1.0, 0.0, 0.0, (1.0, 0.0), (0.0, 0.0), PARAMS, True, None, False)
    assert cmd_rev.heading_error_rad == pytest.approx(0.0, abs=1e-12)
    assert cmd_rev.mode == "drive"
    assert cmd_rev.left_m_s < 0.0 and cmd_rev.right_m_s < 0.0
    assert cmd_fwd.mode == "turn"
    assert abs(cmd_fwd.heading_error_rad) == pytest.approx(math.pi)


def test_reverse_leg_far_off_heading_spins_first() -> None:
    # 60 deg off the reverse direction: more than the 30 deg it may steer out while moving.
    yaw = math.radians(60.0)
    cmd = follow_step(1.0, 0.0, yaw, (1.0, 0.0), (0.0, 0.0), PARAMS, False, None, True)
    assert cmd.mode == "turn"
    assert cmd.heading_error_rad == pytest.approx(-yaw)
    x, y, yaw_end, _ = _drive(1.0, 0.0, yaw, (1.0, 0.0), (0.0, 0.0), reverse=True, turning=False)
    assert math.hypot(x, y) <= PARAMS.arrive_tolerance_m + 0.01
    assert abs(wrap_pi(yaw_end)) < math.radians(3.0)


def test_pure_turn_reaches_the_final_yaw() -> None:
    target = math.radians(-135.0)
    x, y, yaw, cmds = _drive(1.0, 1.0, 0.0, (1.0, 1.0), (1.0, 1.0), final_yaw=target)
    assert abs(wrap_pi(yaw - target)) <= PARAMS.heading_tolerance_rad
    assert (x, y) == (1.0, 1.0)
    assert all(c.mode in ("turn", "arrived") for c in cmds)
    omegas = [(c.right_m_s - c.left_m_s) / PARAMS.track_m for c in cmds]
    assert max(abs(o) for o in omegas) <= PARAMS.max_turn_rate_rad_s + 1e-9


@pytest.mark.parametrize("turn_deg", [179.0, 90.0, 10.0])
def test_a_spin_ends_at_the_rate_limit_without_overshoot(turn_deg: float) -> None:
    # A body whose yaw rate follows the command at the wheels' acceleration (2 a / track):
    # the spin takes the time at the rate limit plus the ramps, and stops inside the tolerance
    # on the near side (an exponential tail took 0.3 s longer and stopped at its edge).
    accel = 2.0 * PARAMS.max_accel_m_s2 / PARAMS.track_m
    target = math.radians(turn_deg)
    yaw = rate = t = 0.0
    while t < 10.0:
        cmd = follow_step(1.0, 1.0, yaw, (1.0, 1.0), (1.0, 1.0), PARAMS, True, target)
        want = 0.0 if cmd.mode == "arrived" else (cmd.right_m_s - cmd.left_m_s) / PARAMS.track_m
        for _ in range(4):
            rate += max(-accel * DT_S / 4, min(accel * DT_S / 4, want - rate))
            yaw += rate * DT_S / 4
        t += DT_S
        if cmd.mode == "arrived" and rate == 0.0:
            break
    w = PARAMS.max_turn_rate_rad_s
    ideal = max(target / w + w / accel, 2.0 * math.sqrt(target / accel))
    assert t <= ideal + 0.15
    assert 0.0 <= target - yaw <= PARAMS.heading_tolerance_rad


def test_zero_leg_without_final_yaw_arrives_at_once() -> None:
    cmd = follow_step(0.5, 0.5, 1.0, (0.5, 0.5), (0.5, 0.5), PARAMS, True, None, True)
    assert cmd.mode == "arrived"
    assert (cmd.left_m_s, cmd.right_m_s) == (0.0, 0.0)


def test_past_the_goal_is_arrived_in_either_direction() -> None:
    fwd = follow_step(1.2, 0.0, 0.0, (0.0, 0.0), (1.0, 0.0), PARAMS, False)
    rev = follow_step(-0.2, 0.0, 0.0, (1.0, 0.0), (0.0, 0.0), PARAMS, False, None, True)
    assert fwd.mode == "arrived" and rev.mode == "arrived"
    assert fwd.remaining_m < 0.0 and rev.remaining_m < 0.0


def test_params_from_the_rover_section() -> None:
    from marted.config import Config

    rover = Config().with_updates(rover={"max_turn_rate_dps": 30.0}).rover
    p = FollowParams.from_config(rover)
    assert (p.max_speed_m_s, p.max_accel_m_s2, p.track_m) == (rover.max_speed_m_s, rover.max_accel_m_s2, rover.track_m)
    assert p.max_turn_rate_rad_s == pytest.approx(math.radians(30.0))


@pytest.mark.parametrize("turn_deg", [10.0, 22.5, 45.0])
def test_corner_arc_stays_within_its_deviation(turn_deg: float) -> None:
    turn = math.radians(turn_deg)
    v, hand_m = corner(PARAMS, turn, 0.05)
    assert 0.0 < v <= PARAMS.max_speed_m_s
    r_m = v / PARAMS.max_turn_rate_rad_s
    assert hand_m == pytest.approx(r_m * math.tan(0.5 * turn))
    assert r_m * (1.0 / math.cos(0.5 * turn) - 1.0) <= 0.05 + 1e-9


def test_corner_refuses_sharp_turns_and_zero_deviation() -> None:
    assert corner(PARAMS, math.radians(90.0), 0.05) == (0.0, 0.0)
    assert corner(PARAMS, math.radians(45.0), 0.0) == (0.0, 0.0)


@pytest.mark.parametrize("turn_deg", [45.0, -45.0, 20.0])
def test_a_corner_flown_as_an_arc_keeps_moving_and_stays_near_the_path(turn_deg: float) -> None:
    """Closed loop through a waypoint: leg 1 hands over moving, leg 2 is entered on the arc; the
    body never stops, never spins in place, and stays within a few cm of the polyline."""
    turn = math.radians(turn_deg)
    a, b = (0.0, 0.0), (2.0, 0.0)
    c = (b[0] + 2.0 * math.cos(turn), b[1] + 2.0 * math.sin(turn))
    v_c, hand_m = corner(PARAMS, turn, 0.05)
    x, y, yaw = 0.0, 0.0, 0.0
    worst_m, modes, speeds = 0.0, set(), []
    for start, goal, exit_v, hand, entered in ((a, b, v_c, hand_m, False), (b, c, 0.0, 0.0, True)):
        turning = not entered
        for _ in range(5000):
            cmd = follow_step(x, y, yaw, start, goal, PARAMS, turning, None, False, exit_v, hand,
                              ARC_SPIN_ABOVE_RAD if entered else SPIN_ABOVE_RAD)
            if cmd.mode == "arrived":
                break
            modes.add(cmd.mode)
            turning = turning and cmd.mode != "drive"
            v = 0.5 * (cmd.left_m_s + cmd.right_m_s)
            omega = (cmd.right_m_s - cmd.left_m_s) / PARAMS.track_m
            speeds.append(v)
            x += v * math.cos(yaw) * DT_S
            y += v * math.sin(yaw) * DT_S
            yaw = wrap_pi(yaw + omega * DT_S)
            # Distance to the polyline a-b-c.
            d1 = abs(y) if x <= b[0] else math.hypot(x - b[0], y - b[1])
            ux, uy = math.cos(turn), math.sin(turn)
            along = (x - b[0]) * ux + (y - b[1]) * uy
            d2 = abs(-(x - b[0]) * uy + (y - b[1]) * ux) if along >= 0 else math.hypot(x - b[0], y - b[1])
            worst_m = max(worst_m, min(d1, d2))
        else:
            raise AssertionError("the follower never arrived")
    assert "turn" not in modes  # no spin in place at the waypoint
    assert min(speeds[len(speeds) // 4: 3 * len(speeds) // 4]) > 0.5 * v_c  # it kept moving through
    assert worst_m < 0.08
    assert math.hypot(x - c[0], y - c[1]) < 0.05
