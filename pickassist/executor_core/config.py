"""The executor's configuration: timing, distances and limits, and the cell's values.

:class:`ExecutorConfig` holds every figure the executor core works with
(:mod:`~pickassist.executor_core.core`), each with the measurement that set it;
:func:`cell_config` is the configuration the executor service runs with.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from pickassist.errors import UserError
from pickassist.executor_core.follower import FollowerConfig
from pickassist.executor_core.safety import SafetyConfig
from pickassist.geometry import CELL
from pickassist.perception import TRUSTED_HAND_CONFIDENCE

__all__ = ["DEFAULT_ACCELERATION_SCALE", "ExecutorConfig", "cell_config"]


@dataclass(frozen=True)
class ExecutorConfig:
    """Timing, distances and limits of the executor (SI units; times in ns)."""

    plan_timeout_ns: int = 500_000_000
    """Watchdog: largest plan age while following plans."""
    hand_timeout_ns: int = 500_000_000
    """Watchdog: largest hand-observation age while following plans."""
    grasp_timeout_ns: int = 15_000_000_000
    """How long PUO waits for a grasp candidate of its object (the grasp service's first
    result can take several seconds after the cell starts)."""
    plan_wait_timeout_ns: int = 20_000_000_000
    """How long HO/FO/OC wait for a first acceptable plan."""
    catch_up_max_age_ns: int = 15_000_000_000
    """A plan-following subtask that starts after the newest plan's time has passed (the
    person was faster than the robot's pick-up) follows that plan's path re-timed from now,
    if the plan is at most this old and the hand is still being observed."""
    catch_up_scales: tuple[float, ...] = (0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0)
    """Time scales tried for a re-timed plan, fastest first; the first one that passes every
    check is followed."""
    slow_scales: tuple[float, ...] = (1.1, 1.25, 1.5, 2.0, 2.8)
    """Time stretch factors tried, smallest first, for a plan/robot whose only fault is a
    joint speed or acceleration over the limits (see ``ExecutorCore._slowed``)."""
    meet_distance: float = 0.15
    """CO-R of a hand-over: a resting hand this close (m) to the TCP but not within the
    release distance is met by the TCP (see ``_WaitHand``)."""
    meet_gap: float = 0.02
    meet_lift: float = 0.10
    """Height (m) above the higher of tool and hand that a meeting move may pass through."""
    meet_side: float = 0.04
    """Distance (m) from a resting hand of the meeting points beside, above and diagonally
    above-beside it (within CO-R's 5 cm release distance)."""
    meet_after_ns: int = 1_500_000_000
    """HO: how long without an acceptable plan before a resting hand is met directly."""
    plans_gone_ns: int = 600_000_000
    """… or at once, the first time, if the newest plan/robot is older than this: the
    predictor publishes a plan for every hand sample of a motion (every 60-110 ms in the
    cell) and none once the motion has ended, so no plan is coming.  A hand-over's HO
    starts after the pick-up, 2-3 s after the person's reach ended (cell runs): it waited
    ``meet_after_ns`` for nothing."""
    hand_min_confidence: float = TRUSTED_HAND_CONFIDENCE
    """A hand sample under this confidence keeps the hand's last confident position (see
    ``on_hand``): with the tool at the resting hand, the tracker's occluded samples (0-0.5)
    were 2.6-6.7 cm off (cell run OHTH_screw seed 3), and CO-R met that hand over and over,
    7 times in 11 s, each time 5-12 cm from where it was, until a protective stop.  The
    predictor ignores the same samples (its ``min_confidence``, the same default)."""
    meet_rest: float = 0.01
    """A hand that moved less than this (m) over ``release_hold_ns`` rests."""
    goal_tolerance: float = 0.005
    """HO and OC end once the person's hand rests and the TCP is this close (m) to the end
    of the plan being followed (a goal tolerance, as ROS's FollowJointTrajectory has one):
    a plan's last stretch is the primitive's slow convergence, slowed further to the joint
    limits (a covering run: 1.9 cm from its end when the person stopped, 5 mm 0.30 s
    later, settled 0.69 s later).  The arm goes on to settle on the plan's end."""
    done_plan_left: float = 0.05
    """The person is done (:meth:`ExecutorCore.person_done`) once the hand rests and the
    newest plan's TCP has less than this (m) left to go, though its timing runs on: the
    predictor's plan often ends after the person.  Replayed hand-overs (10 + 10 cell runs):
    at the pick-up's lift the hand had rested for 0.3 s in all 20, and in 5 the plan ran on
    0.02-0.40 s, with 0.1-4.9 cm left; the lift went straight up, stopped, and met the hand
    0.63 s later.  (The one run whose plan had 7.6 cm left recognised the wrong object.)"""
    release_distance: float = 0.05
    release_hold_ns: int = 300_000_000
    fetch_approach_height: float = 0.10
    """A fetch (FO) takes the tool from the person's hand as a pick-up takes it from the
    table, by a grasp of ``grasp/pose`` kept clear of the hand (``clear_of_hand``):
    down onto it from this far (m) above it.  The plans and the meetings of a resting hand
    take the TCP there (:meth:`ExecutorCore.hand_offset`).  The grasp service checks the
    gripper's way down from 10 cm above the grasp against the glove's points; from 6 cm
    above the handle's grasp the fingertips pass 4 cm or more over the palm."""
    fetch_offset_ramp_ns: int = 600_000_000
    fetch_turn_ramp_ns: int = 1_400_000_000
    """FO's plans take the seen grasp's offset from the hand, and turn the TCP to its
    orientation, over these from when the first grasp came (``w = s^2 (3 - 2 s)``).  The
    handle's grasp closes across the hand's y: a quarter turn of wrist 3 from the plans'
    orientation, whose smoothstep over T needs ``6 (pi / 2) / T^2`` rad/s^2 at its ends,
    4.8 at 1.4 s (the limit is 5.0); turned over FO's 0.4 s ramp, the plans asked
    5.9 rad/s of it and were refused."""
    fetch_turn_until: float = 0.04
    """A fetch's take turns the gripper to the grasp on its way down, done this far (m)
    above the grasp, and comes the rest of the way down turned
    (``ExecutorCore._turning_take``)."""
    fetch_hand_room: float = 0.03
    """The hand a fetch's take is checked against reaches this much less far (m) than the
    grasp is from the palm's centre (``ExecutorCore._fetch_hand``)."""
    fetch_grasp_reach: float = 0.25
    """A fetch's grasp is of the tool in the hand if it lies this near (m) the hand at its
    frame's stamp (the screwdriver's handle: 11-12 cm from the palm's centre)."""
    release_timeout_ns: int = 30_000_000_000
    approach_height: float = 0.10
    lift_height: float = 0.12
    retreat_back: float = 0.10
    tcp_speed: float = 0.75
    """Largest TCP speed of the executor's own moves (m/s): the peak of the minimum-jerk
    moves they replaced (0.4 m/s on average)."""
    tail_check: float = 0.10
    """A rounded route's last this far (m) is swept from its end, solved backwards from the
    end's IK solution, before the whole route's joint path is solved and swept (0: not).
    The routes refused are those that end beside the box, within the margin near their end
    (:func:`~pickassist.executor_core.safety.sweep_clearance`); the lift's meeting of a
    hand beside the screw box tried 7 routes, 6 of them refused (then in one control
    step; one per step now, ``stages._RouteSearch``).  A
    refusal there takes the route to end on the end's IK solution, as the end pose's check
    does; the 40 replays of a series gave the same subtask ends, warnings and box distances
    with it as without."""
    corner_radius: float = 0.05
    """An own move through via points rounds each corner, from this far (m) before it to
    this far after it (:mod:`~pickassist.executor_core.tcp_path`), and goes through it
    without stopping; 0 stops at every corner.  (A rounded route the checks refused was
    tried again with sharp corners at first: over 20 replayed hand-overs that passed none
    of the 28 routes refused, and doubled their checks in the control loop.)"""
    limit_fraction: float = 0.85
    """Fraction of the joint velocity and acceleration limits the executor's own moves are
    timed for (:func:`~pickassist.executor_core.timing`); the plan checks use the full
    limits, on the waypoints' IK solved again and differenced, so the rest is their margin:
    even at 0.85, the replayed hand-overs of a 40-run series had 0-4 own moves per run
    found over a limit and re-timed slower (by 1.25 then; by the stretch that fits now,
    ``safety.dynamics_stretch``: 3 own moves in the 40 runs of a later series)."""
    gripper_speed: float = 0.15
    """Opening/closing rate of the gripper (m/s): the Robotiq 2F-85's fastest, from its
    manual's 20-150 mm/s (airo-robots' ``ROBOTIQ_2F85_DEFAULT_SPECS``).  Was 0.10:
    closing from wide open on a presented tool took 0.59 s of each fetch's FO.  Replayed
    over the 30 hand-overs and fetches of a 40-run series, HO ended 0.08 s sooner and FO
    0.20 s sooner (medians 1.68 / 2.53 / 0.57 s after the person, from 1.76 / 2.61 /
    0.77: screwdriver, screw box, fetch)."""
    grasp_squeeze: float = 0.004
    """Close this much below the object's width (m)."""
    close_hand_clearance: float = 0.10
    """The pick-up's gripper does not close, or stops closing where it is, while the
    person's hand (a fresh sample) is within this (m) of the TCP: the hand is in none of
    the clearance checks, and a person reaching for the same tool would have had a finger
    between the pads (a review of the executor's safety paths).  10 cm: the pads span
    4.3 cm either side of the TCP, and the hand point is the palm's centre.  It goes on
    closing once the hand is farther.  Not for the fetch's close, which takes the tool
    from the hand by design (README, "What the checks do not cover")."""
    held_extent_tolerance: float = 0.03
    """A grasped object's last seen extent (``grasp/pose``) is taken as the held object's
    volume only if the TCP is within this (m) of it (the gripper holds it): else it was
    seen elsewhere (a fetched tool moved with the hand since) and is not checked."""
    put_down_height: float = 0.06
    """TCP height above the table top when putting the screwdriver down (PD)."""
    live_min_clearance: float = 0.01
    """Clearance (m) below which a protective stop latches during motion."""
    covering_offset: tuple[float, float, float] = CELL.covering_robot_offset
    handover_offset: tuple[float, float, float] = CELL.handover_robot_offset
    """A hand-over (HO, and CO-R until the release) takes the object to the hand shifted by
    this: the plans' points (taken in over ``handover_offset_ramp_ns`` from HO's start),
    the meeting moves to a resting hand, and CO-R's release rule (the hand within
    ``release_distance`` of the TCP less this)."""
    present_release_distance: float = 0.025
    """CO-R's release distance (m) in a hand-over that presents its object (``handover_offset``):
    the palm within this of the point under the object.  The world hands an object over
    when its centre is within 8 cm of the palm's (``HANDOVER_ATTACH_DISTANCE``); at the point
    the screw box's is 4.8 cm from it and the screwdriver's 5.8 (its grasp is 3.6 cm along
    it), and the 5 cm of ``release_distance`` on top let the screw box be let go 8.4 cm
    from it (a replayed run whose plan ended 4 cm off the resting hand).  Farther, CO-R
    brings the object there first."""
    hand_model_radius: float = 0.13
    """The person's hand as a hand-over's meeting moves are checked against it
    (:class:`~pickassist.executor_core.safety.PersonHand`): a flat disc this wide (m) round
    the tracked palm centre, out to the fingertips whichever way they point (a glove: 12.5
    cm) …"""
    hand_model_half_thickness: float = 0.015
    """… and half this thick (m): the palm, 3 cm."""
    handover_offset_ramp_ns: int = 400_000_000
    """HO's plans take ``handover_offset`` in over this long from HO's start, the same
    function of time for every plan (consecutive plans agree where they overlap)."""
    min_obstacle_confidence: float = 0.5
    """An env/obstacle box below this confidence with the arm inside it is taken for the
    arm measured as an obstacle (see ``ExecutorCore.on_obstacle``)."""
    obstacle_shrink_ratio: float = 0.5
    """During a task a box is not taken if it lies inside the one the checks use (its centre
    does) with less than this fraction of its volume: a box does not shrink while it is
    being covered or worked beside; the camera's view of it does (a covering run: the
    cloth over a 0.30 m box measured as 0.034 m and 0.005 m slivers at its far end, taken,
    and the arm passed 4 mm over the real box's corner)."""
    prepare: str | None = None
    """An object to pick up and hold before any task (``"cloth"``: the robot takes its edge
    of the cloth as soon as grasp/pose shows it, so that robot and person hold the cloth
    together when the person starts covering; a later PUO of that object is then done)."""
    wait_for_obstacle: bool = False
    """Start no task (neither the preparation nor a decided intent) before the first
    ``env/obstacle`` message, detected or not: until the scene has been measured the
    clearance checks have no box to check against.  A decided intent waits and starts
    then.  On in the cell (:func:`cell_config`): a cell run whose obstacle service was
    starved of CPU published its first box 0.65 s into the person's covering; the plans
    accepted before it went through the box and the live check stopped the arm."""
    hedge_mass: float | None = 0.99
    """Before the decision, an undecided task/intent with at least this much probability on
    tasks that begin by picking up a tool (PUO: the hand-overs) starts the arm, idle at rest
    with nothing held, toward their objects: to above their grasps' approach points averaged
    with the intent's probabilities, the gripper opening for the widest.  The decision's
    pick-up then blends in from wherever the arm has got to.  The intents of the person's
    first ~0.1-0.3 of a reach already put all the probability on the two hand-overs, but
    the screw box's was decided only at a median 0.41 of it (a 40-run live series), the arm
    first moving at 0.52 and its base then turning 67 deg at the acceleration limit.  In
    the next live series the arm moved at 0.36 of a screw-box reach (0.59 in the series
    before it) and 0.34 of a screwdriver reach (0.47); replayed, HO ended 0.17 s sooner
    with the screw box and 0.01 s later with the screwdriver.
    None: nothing moves before the decision."""
    course_ahead_s: float = 0.15
    """A pick-up decided while the arm moves toward the objects (``hedge_mass``) goes on
    along its course for this long at its speed before turning to its grasp (the corner
    rounded), timed from that speed: in a test, a decision 0.35 s into the hedge grasps the
    screw box 0.24 s sooner than from home; started from rest there instead, 0.06 s."""
    course_min_ahead: float = 0.02
    """... unless that is less than this (m): the pick-up then starts as from rest."""
    hedge_timeout_ns: int = 3_000_000_000
    """An arm that moved toward the objects before a decision (``hedge_mass``) goes back home
    if no task has started this long after it set off."""
    prepare_lift: float = 0.03
    """How far the prepared object is lifted (m): the cloth's edge just off the table."""
    ready_move_max_height: float = 0.10
    """PUO's first move is planned ahead while idle (``ExecutorCore._prepare_first_moves``)
    only to a grasp at most this high (m) above the table top, where the cell's tools rest
    (their grasps 3-6 cm up).  A grasp higher up is of a tool in someone's hand: after a
    hand-over the person's, whose every move brought a new grasp/pose and planned the
    pick-up again while the arm rested (40 runs replayed: 12 plans of up to 47 ms, in 4
    runs; every run's subtasks the same without them).  Its pick-up, if a task asks for
    it, is planned then."""
    hold_grasp_orientation: bool = True
    """While the gripper holds an object, every plan/robot point is checked and followed at
    the orientation the object was grasped with, not the plan's own.  The demonstrations
    carry positions only, and the predictor's orientation is the home one
    (``pickassist.predictor_core.GRIPPER_DOWN``): turning the wrist to it turned what the
    robot held.  The cloth's round handle is grasped 45 deg from home, and every covering
    began by turning the wrist 0.72 rad on a joint move of 0.84 s onto the first plan (30
    replayed covering runs: the covering ended a median 0.30 s after the person, 0.03 s
    holding the grasp's orientation).  The cell's tools are grasped at the home
    orientation, so nothing changes for them."""
    connect_lifts: tuple[float, ...] = (0.06, 0.12)
    """Heights (m) the TCP may rise first on the move onto a plan's start when the direct
    move is not clear (see ``ExecutorCore._connected``)."""
    blend_min_clearance: float = 0.015
    """Clearance (m) the simulated motion into a newer plan keeps: between the plans' own
    2 cm (``SafetyConfig.min_clearance``, on their reference paths) and the live check's
    protective stop at ``live_min_clearance``, because the arm's real path leaves the
    reference by a few mm wherever it lags (measured: 14-19 mm where plans had 20)."""
    blend_sim_step_ns: int = 20_000_000
    """Step of the follower simulation that checks the motion into a newer plan."""
    blend_check_ns: int = 30_000_000
    """A newer plan that comes while the arm follows one is taken this much later (rounded
    up to whole control steps), and the motion into it is checked meanwhile, a share at
    each control step (:mod:`~pickassist.executor_core.blend_check`): done at once, that
    check held the control loop for 60-208 ms at a time in the live cell while the arm
    moved."""
    blend_drift_tol: float = 2e-3
    """A plan whose blend was checked is not taken if the arm, when it is due, is further
    than this (rad, max norm) from where the check predicted it (the control steps came at
    other times than predicted)."""
    control_step_ns: int = 10_000_000
    """The control loop's period (the executor service's ``--rate-hz``), at which the blend
    check predicts the arm."""
    blend_settle_ns: int = 3_000_000_000
    """The simulated motion into a newer plan goes on past the plan's end and the blend until
    the arm has settled on that end, for at most this long; a plan the arm would not settle
    on by then is refused (``unsettled``): the rest of its motion would go unchecked."""
    max_step_ns: int = 20_000_000
    """Longest single control step; a longer gap between calls is made up in sub-steps."""
    late_report_ns: int = 100_000_000
    """A gap between control steps longer than this is reported (``control_late``)."""
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    follower: FollowerConfig = field(default_factory=FollowerConfig)


DEFAULT_ACCELERATION_SCALE = 2.0
"""The URDF's joint acceleration limit is 2.5 rad/s^2, but human-speed paths need 3-5.5.
A UR5e has no joint acceleration limit of its own, only torque limits; Universal Robots'
ROS 2 driver gives MoveIt 5.0 rad/s^2 on every joint, "chosen conservatively to work in
most use cases" (UniversalRobots/Universal_Robots_ROS2_Driver,
ur_moveit_config/config/joint_limits.yaml), far below the 40 rad/s^2 the controller
accepts for ``movej`` (ur_rtde's UR_JOINT_ACCELERATION_MAX).  The default scale 2.0
uses that 5.0 rad/s^2."""


def cell_config(acceleration_scale: float = DEFAULT_ACCELERATION_SCALE,
                prepare: str | None = None) -> ExecutorConfig:
    """The executor service's configuration: the URDF's acceleration limits times
    ``acceleration_scale`` (0.1 to 10, else UserError) for the plan checks and the
    follower alike."""
    if not 0.1 <= acceleration_scale <= 10.0:
        raise UserError(f"--acceleration-scale {acceleration_scale} outside 0.1..10")
    base = ExecutorConfig()
    return replace(base, safety=replace(base.safety, acceleration_margin=acceleration_scale),
                   follower=replace(base.follower, acceleration_fraction=acceleration_scale),
                   prepare=prepare, wait_for_obstacle=True)
