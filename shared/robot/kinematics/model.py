"""Kinematic simulator of RoboChat programs on Aqua2: N candidate programs in one vectorised pass.

Every command is one *segment* of a single motion law, so one set of closed-form expressions covers
them all:

* surge speed relaxes first-order toward a target speed U:  u(t) = U + (u0 - U) exp(-t / tau);
* yaw rate is constant within the segment (omega), so the heading is linear in time;
* depth changes at a constant heave rate w and is clipped to [0, rated depth].

The horizontal displacement of such a segment has a closed form (complex notation, heading psi0):

    D(t) = exp(i psi0) [ U (exp(i omega t) - 1) / (i omega) + (u0 - U) (exp(a t) - 1) / a ],
    a = i omega - 1 / tau,

so nothing is integrated step by step except FOLLOW, whose target is unknown in advance: its motion
comes from M seeded target tracks simulated once with a fixed step (see FollowTracks), and a program
containing FOLLOW is evaluated once per track.  Range from the operator (the start point) is sampled
at `nodes_per_command` intervals of every segment for the farthest and average distances.

Frame: x forward at the start, y to starboard, z depth positive down (NED); the origin is the start
position, where the operator stays.  Headings are in radians, positive to starboard.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import chain
from operator import attrgetter
from typing import NamedTuple, Sequence

import numpy as np

from shared.robot.kinematics.profile import RobotProfile
from shared.contract.language import Instruction, Language, Program

SURFACE_EPSILON_M = 1e-6  # depth at or above which the robot counts as surfaced
_FOLLOW_PERMUTATIONS = 8
NODE_DTYPE = np.float32  # distinct track orders for a program's 1st, 2nd, ... FOLLOW


class Effect(NamedTuple):
    """What a command does, in terms of the segment law."""

    surge: str  # "cruise" | "turn" | "hold" | "circle" | "follow"
    yaw: int  # -1 port (LEFT), +1 starboard (RIGHT), 0 none
    heave: int  # -1 up, +1 down, 0 none
    duration: str  # "argument", "circle", "ascent" or a profile duration: picture, gps_fix, ...
    stops: bool = False  # the robot is at rest at the end (STOP)


# The simulated effect of each command; the argument is units x seconds_per_unit (3 s in the paper).
# LEFT/RIGHT yaw while swimming at turn_speed: a timed turn in the swimming gait covers ground, and a
# turn in place for 3n seconds at any useful yaw rate would spin the robot round several times.
EFFECTS: dict[str, Effect] = {
    "FORWARD": Effect("cruise", 0, 0, "argument"),
    "LEFT": Effect("turn", -1, 0, "argument"),
    "RIGHT": Effect("turn", +1, 0, "argument"),
    "UP": Effect("hold", 0, -1, "argument"),
    "DOWN": Effect("hold", 0, +1, "argument"),
    "STOP": Effect("hold", 0, 0, "stop", stops=True),
    "PICTURE": Effect("hold", 0, 0, "picture"),
    "MOVIE": Effect("hold", 0, 0, "argument"),
    "GPSFIX": Effect("hold", 0, -1, "ascent+gps_fix"),
    "GPSBEARING": Effect("hold", 0, 0, "gps_bearing"),
    "SURFACE": Effect("hold", 0, -1, "ascent"),
    "TUNETRACKER": Effect("hold", 0, 0, "tune_tracker"),
    "FOLLOW": Effect("follow", 0, 0, "argument"),
    "SWIMCIRCLE": Effect("circle", 0, 0, "circle"),
}

NOOP = 0  # code of the padding after a program's last command: zero duration, no effect


class ModelError(ValueError):
    """The language and the kinematic model do not fit together."""


@dataclass(frozen=True)
class EncodedBatch:
    """Programs as a padded array of instruction ids (code x (max_units + 1) + units; NOOP = 0)."""

    ids: np.ndarray
    lengths: np.ndarray

    @property
    def size(self) -> int:
        return int(self.ids.shape[0])

    def slice(self, start: int, stop: int) -> "EncodedBatch":
        """Programs start..stop-1, trimmed to their own longest program."""
        lengths = self.lengths[start:stop]
        width = int(lengths.max()) if len(lengths) else 0
        return EncodedBatch(self.ids[start:stop, :width], lengths)


class FollowTracks:
    """M robot tracks of FOLLOW in the robot's frame at the start of the command, sampled once.

    The target is a diver. It starts `standoff` ahead (where TUNETRACKER calibrated on it) and swims
    at a speed drawn uniformly per track (up to a finned diver's top speed, which may exceed the
    robot's), with a heading that random-walks and turns at random instants (Poisson) by a normal
    angle, and a depth that random-walks. The robot tracks it visually: the target is in view when it
    is within tracker_range and within the camera's half field of view of the robot's heading. In
    view, the robot pursues it: it turns toward it at most at max_yaw_rate, commands a speed
    proportional to the range beyond the standoff (capped at max_speed) through the surge time
    constant, and heaves toward its depth. Out of view, the target is lost: the robot swims to where
    it last saw it, then searches by yawing in place at max_yaw_rate, and takes it up again as soon
    as it is in view. Fixed-step integration is needed here only. Because the model is invariant to
    the robot's pose, one table serves every FOLLOW: a FOLLOW of T seconds reads the first T seconds
    of each track (so FOLLOW 6 is a prefix of FOLLOW 9 track by track, and every candidate sees the
    same M targets: common random numbers make the comparison between candidates fair).
    The start speed of the robot is not carried into FOLLOW: the pursuit starts from the hold that
    TUNETRACKER implies.
    """

    _TABLES = ("x", "y", "depth_change", "heading_change", "speed", "horizontal_distance", "vertical_distance", "lost_time")

    def __init__(self, profile: RobotProfile, max_duration_s: float):
        self.step = profile.follow_step
        self.samples = m = profile.follow_samples
        steps = int(math.ceil(max_duration_s / self.step - 1e-9))
        rng = np.random.default_rng(profile.follow_seed)
        target_speed = rng.uniform(profile.target_speed_min, profile.target_speed_max, m)
        target_heading = rng.normal(0.0, profile.target_initial_heading_sd, m)
        noise = rng.standard_normal((3, steps, m))
        turns = rng.random((steps, m)) < profile.target_turn_rate * self.step
        self.permutations = np.stack(
            [np.arange(m)] + [rng.permutation(m) for _ in range(_FOLLOW_PERMUTATIONS - 1)]
        )
        for name in self._TABLES:  # x, y: robot position in the frame of the FOLLOW start, x ahead
            setattr(self, name, np.zeros((m, steps + 1)))
        state = _PursuitState(profile, m)
        sqrt_dt = math.sqrt(self.step)
        for s in range(steps):
            target_heading = target_heading + profile.target_heading_diffusion * sqrt_dt * noise[0, s]
            target_heading = target_heading + np.where(turns[s], profile.target_turn_sd * noise[2, s], 0.0)
            state.target_depth = state.target_depth + profile.target_depth_diffusion * sqrt_dt * noise[1, s]
            state.target = state.target + target_speed * np.exp(1j * target_heading) * self.step
            state.advance(self.step)
            for name in self._TABLES:
                getattr(self, name)[:, s + 1] = getattr(state, name)
        self.max_duration_s = steps * self.step

    def index(self, seconds: np.ndarray) -> np.ndarray:
        """Grid index of a time into the tracks (nearest step; exact for node times of whole units)."""
        return np.clip(np.rint(seconds / self.step).astype(np.intp), 0, self.x.shape[1] - 1)


class _PursuitState:
    """The robot and its target in the FollowTracks integration, one entry per track."""

    def __init__(self, profile: RobotProfile, tracks: int):
        self.profile = profile
        self.target = np.full(tracks, profile.follow_standoff, dtype=complex)
        self.target_depth = np.zeros(tracks)
        self.robot = np.zeros(tracks, dtype=complex)
        self.last_seen = self.target.copy()
        self.last_seen_depth = np.zeros(tracks)
        for name in FollowTracks._TABLES:
            setattr(self, name, np.zeros(tracks))

    def advance(self, dt: float) -> None:
        """One step of tracking: see (or lose) the target, steer, set speed and heave, move."""
        p = self.profile
        offset = self.target - self.robot
        depth_offset = self.target_depth - self.depth_change
        distance = np.sqrt(np.abs(offset) ** 2 + depth_offset**2)
        bearing = np.angle(offset * np.exp(-1j * self.heading_change))
        seen = (distance <= p.tracker_range) & (np.abs(bearing) <= p.camera_half_fov)
        self.last_seen = np.where(seen, self.target, self.last_seen)
        self.last_seen_depth = np.where(seen, self.target_depth, self.last_seen_depth)
        to_goal = self.last_seen - self.robot  # the target itself while seen
        arrived = ~seen & (np.abs(to_goal) <= p.follow_standoff)
        # Lost and at the last sighting: search by yawing in place; else steer toward the goal.
        turn = np.where(arrived, p.max_yaw_rate * dt, np.angle(to_goal * np.exp(-1j * self.heading_change)))
        self.heading_change = self.heading_change + np.clip(turn, -p.max_yaw_rate * dt, p.max_yaw_rate * dt)
        gap = np.where(seen, distance - p.follow_standoff, np.abs(to_goal))
        command = np.where(arrived, 0.0, np.clip(p.pursuit_gain * gap, 0.0, p.max_speed))
        self.speed = self.speed + (command - self.speed) * (dt / p.surge_time_constant)
        self.robot = self.robot + self.speed * np.exp(1j * self.heading_change) * dt
        heave = np.clip(p.pursuit_gain * (self.last_seen_depth - self.depth_change), -p.heave_rate, p.heave_rate)
        self.depth_change = self.depth_change + heave * dt
        self.horizontal_distance = self.horizontal_distance + self.speed * dt
        self.vertical_distance = self.vertical_distance + np.abs(heave) * dt
        self.lost_time = self.lost_time + np.where(seen, 0.0, dt)
        self.x, self.y = self.robot.real, self.robot.imag


@dataclass(frozen=True)
class Trace:
    """Per row (a program, or one FOLLOW realisation of it) and per command k: the segment summary.

    Arrays are (rows, K) unless noted; K is the longest program of the batch, padded with NOOP.
    Row layout: one row per plain program (in `plain_programs` order), then `samples` consecutive
    rows for each program with FOLLOW (in `followed_programs` order).
    """

    row_program: np.ndarray  # (rows,) index of the program in the batch
    row_sample: np.ndarray  # (rows,) FOLLOW realisation, 0 for programs without FOLLOW
    plain_programs: np.ndarray
    followed_programs: np.ndarray
    samples: int
    ids: np.ndarray  # instruction ids
    duration: np.ndarray
    end_time: np.ndarray
    end_x: np.ndarray
    end_y: np.ndarray
    end_depth: np.ndarray
    end_heading: np.ndarray
    end_speed: np.ndarray
    horizontal_distance: np.ndarray  # travelled during the command
    vertical_distance: np.ndarray
    max_range: np.ndarray  # largest 3-D distance from the operator during the command (at the nodes)
    range_time_integral: np.ndarray  # integral of that distance over the command, m s
    max_depth: np.ndarray
    surfaced_range: np.ndarray  # largest horizontal distance from the operator while surfaced, else 0
    surface_time: np.ndarray  # seconds of the command spent at the surface
    node_x: np.ndarray | None  # (nodes+1, rows, K), kept on request only
    node_y: np.ndarray | None
    node_depth: np.ndarray | None
    start_depth: float
    max_units: int

    @property
    def rows(self) -> int:
        return int(self.ids.shape[0])

    @property
    def codes(self) -> np.ndarray:
        """(rows, K) command codes (0 = padding)."""
        return self.ids // (self.max_units + 1)

    def states(self) -> np.ndarray:
        """(rows, K, 6) state after each command: x, y, z (depth), heading, speed, time."""
        return np.stack([self.end_x, self.end_y, self.end_depth, self.end_heading, self.end_speed, self.end_time], axis=-1)


class Simulator:
    """The kinematic model of one robot profile for one language; stateless between batches."""

    def __init__(self, profile: RobotProfile, language: Language):
        missing = sorted(set(language.commands) - set(EFFECTS))
        if missing:
            raise ModelError(f"the language has commands without a simulated effect: {missing}")
        self.profile = profile
        self.language = language
        self.command_codes = {name: code for code, name in enumerate(language.commands, start=1)}
        self.command_names = ("",) + tuple(language.commands)
        self.max_units = max(language.numbers.values())
        self._build_tables()

    # -- tables indexed by instruction id = code * (max_units + 1) + units --------------------------------
    def _build_tables(self) -> None:
        p = self.profile
        tau, nodes = p.surge_time_constant, p.nodes_per_command
        width = self.max_units + 1
        size = (len(self.command_codes) + 1) * width
        names = ("surge", "heave", "ascends", "duration", "yaw", "turn", "cos_turn", "sin_turn", "cos_step", "sin_step",
                 "inv_a_re", "inv_a_im", "c1_gain", "b_gain")
        t = {name: np.zeros(size) for name in names}
        t["cos_turn"][:] = t["cos_step"][:] = 1.0
        t["inv_a_re"][:] = -tau  # 1 / (i omega - 1/tau) at omega = 0
        stops = np.zeros(size, dtype=bool)
        follows = np.zeros(size, dtype=bool)
        speeds = {"cruise": p.cruise_speed, "turn": p.turn_speed, "circle": p.cruise_speed, "hold": 0.0, "follow": 0.0}
        durations = {"picture": p.picture_s, "gps_bearing": p.gps_bearing_s, "tune_tracker": p.tune_tracker_s,
                     "stop": p.stop_s, "ascent": 0.0, "ascent+gps_fix": p.gps_fix_s}
        for name, code in self.command_codes.items():
            effect = EFFECTS[name]
            for units in range(width):
                i = code * width + units
                surge = speeds[effect.surge]
                if effect.duration in ("argument", "circle"):
                    duration = units * self.language.seconds_per_unit
                else:
                    duration = durations[effect.duration]
                yaw = effect.yaw * p.yaw_rate
                if effect.surge == "circle":
                    # One lap in the commanded time, unless that needs more than the yaw-rate limit allows.
                    duration = max(duration, 2.0 * math.pi / p.max_yaw_rate)
                    yaw = p.circle_sign * 2.0 * math.pi / duration
                t["surge"][i] = surge
                t["heave"][i] = effect.heave * p.heave_rate
                t["ascends"][i] = 1.0 if effect.duration.startswith("ascent") else 0.0
                t["duration"][i] = duration
                t["yaw"][i] = yaw
                t["turn"][i] = yaw * duration
                t["cos_turn"][i], t["sin_turn"][i] = math.cos(yaw * duration), math.sin(yaw * duration)
                t["cos_step"][i], t["sin_step"][i] = math.cos(yaw * duration / nodes), math.sin(yaw * duration / nodes)
                inv_a = 1.0 / complex(-1.0 / tau, yaw)
                t["inv_a_re"][i], t["inv_a_im"][i] = inv_a.real, inv_a.imag
                t["c1_gain"][i] = surge / yaw if yaw else 0.0
                t["b_gain"][i] = 0.0 if yaw else surge
                stops[i] = effect.stops
                follows[i] = effect.surge == "follow"
        self._tables = t
        self._stops = stops
        self._follows = follows
        longest = self.max_units * self.language.seconds_per_unit
        self.follow_tracks = FollowTracks(p, longest) if "FOLLOW" in self.command_codes else None

    # -- encoding -------------------------------------------------------------------------------------
    def encode(self, programs: Sequence[Program]) -> EncodedBatch:
        """Pack programs into a padded array of instruction ids (NOOP = 0 after each program's end)."""
        lengths = np.fromiter((len(p.instructions) for p in programs), dtype=np.intp, count=len(programs))
        instructions = list(chain.from_iterable(p.instructions for p in programs))
        count = len(instructions)
        try:
            codes_flat = np.fromiter(map(self.command_codes.__getitem__, map(attrgetter("command"), instructions)), dtype=np.intp, count=count)
        except KeyError as exc:
            raise _unknown_command(exc.args[0]) from None
        units_flat = self._units(instructions)
        if count and (units_flat.min() < 0 or units_flat.max() > self.max_units):
            raise self._units_outside()
        return self.pack(codes_flat * (self.max_units + 1) + units_flat, lengths)

    def _units(self, instructions: Sequence[Instruction]) -> np.ndarray:
        seconds = np.fromiter(map(attrgetter("seconds"), instructions), dtype=float, count=len(instructions))
        return np.rint(seconds / self.language.seconds_per_unit).astype(np.intp)

    def _units_outside(self) -> ModelError:
        return ModelError(f"an argument is outside 0..{self.max_units} units")

    @staticmethod
    def pack(flat_ids: np.ndarray, lengths: np.ndarray) -> EncodedBatch:
        """An EncodedBatch of programs given as their instruction ids one after another and their lengths."""
        width = int(lengths.max()) if len(lengths) else 0
        ids = np.zeros((len(lengths), width), dtype=np.intp)  # intp: take() is several times faster than with int32
        ids[np.arange(width) < lengths[:, None]] = flat_ids
        return EncodedBatch(ids, lengths)

    def instruction_table(self, instructions: Sequence[Instruction]) -> "InstructionTable":
        """The ids of a fixed list of Instructions (a parser's table), mapped once: see InstructionTable."""
        return InstructionTable(self, instructions)

    def follow_mask(self, ids: np.ndarray) -> np.ndarray:
        """Where the instruction ids are FOLLOW (those rows are expanded into target tracks)."""
        return self._follows[ids]

    # -- simulation -----------------------------------------------------------------------------------
    def simulate(self, batch: EncodedBatch, keep_nodes: bool = False) -> Trace:
        """Simulate every program; a program with FOLLOW becomes one row per target track.

        keep_nodes keeps the sampled positions of every segment (needed for trajectories only).
        """
        return _BatchRun(self, batch).trace(keep_nodes)

    def trajectories(self, trace: Trace, rows: np.ndarray, points: int | None = None) -> np.ndarray:
        """(len(rows), points, 3) positions x, y, z evenly spaced in time from start to end.

        Needs a trace simulated with keep_nodes=True; positions between nodes are interpolated.
        """
        if trace.node_x is None or trace.node_y is None or trace.node_depth is None:
            raise ValueError("trajectories need a trace simulated with keep_nodes=True")
        points = max(2, points or self.profile.trajectory_points)  # both ends, at least
        rows = np.asarray(rows, dtype=np.intp)
        nodes = self.profile.nodes_per_command
        end_time = trace.end_time[rows]
        duration = trace.duration[rows]
        total = end_time[:, -1]
        times = total[:, None] * (np.arange(points) / (points - 1))
        # The segment holding each time: the first whose end is past it (the last one at the very end).
        segment = np.minimum((end_time[:, None, :] <= times[:, :, None] - 1e-12).sum(axis=-1), end_time.shape[1] - 1)
        start = np.take_along_axis(end_time - duration, segment, axis=1)
        length = np.take_along_axis(duration, segment, axis=1)
        position_in = np.clip(np.where(length > 0, (times - start) / np.where(length > 0, length, 1.0), 1.0), 0.0, 1.0) * nodes
        lower = np.minimum(np.floor(position_in).astype(np.intp), nodes - 1)
        weight = position_in - lower
        row_index = rows[:, None]
        out = []
        for array in (trace.node_x, trace.node_y, trace.node_depth):
            v0 = array[lower, row_index, segment]
            v1 = array[lower + 1, row_index, segment]
            out.append(v0 + (v1 - v0) * weight)
        return np.stack(out, axis=-1)


def _unknown_command(command: str) -> ModelError:
    return ModelError(f"command {command!r} is not in the simulator's language")


class InstructionTable:
    """Simulator ids of a fixed list of Instructions, computed once as Simulator.encode computes them,
    so that a batch given as indices into the list is encoded without its Instruction objects, with
    encode's ids and its ModelErrors (an entry whose command or units the simulator lacks raises only
    when a batch uses it)."""

    def __init__(self, simulator: Simulator, instructions: Sequence[Instruction]):
        self.simulator = simulator
        self.commands = tuple(instruction.command for instruction in instructions)
        codes = np.fromiter((simulator.command_codes.get(command, -1) for command in self.commands), dtype=np.intp, count=len(self.commands))
        units = simulator._units(instructions)
        self.unknown = codes < 0
        self.outside = (units < 0) | (units > simulator.max_units)
        self.ids = codes * (simulator.max_units + 1) + units  # valid where neither unknown nor outside

    def encode(self, index: np.ndarray, lengths: np.ndarray) -> EncodedBatch:
        """Simulator.encode of the programs whose instructions are index (into the list), row after row."""
        if self.unknown[index].any():
            raise _unknown_command(self.commands[int(index[np.argmax(self.unknown[index])])])
        if self.outside[index].any():
            raise self.simulator._units_outside()
        return self.simulator.pack(self.ids[index], lengths)


class _FollowSlots:
    """The (row, command) slots of FOLLOW in the rows of a batch, and the target track each one reads."""

    def __init__(self, tracks: FollowTracks, follow_mask: np.ndarray, row_sample: np.ndarray, duration: np.ndarray):
        self.tracks = tracks
        self.rows, self.columns = np.nonzero(follow_mask)
        # A program's n-th FOLLOW reads the tracks in the n-th order, so its FOLLOWs do not repeat one path.
        occurrence = np.cumsum(follow_mask, axis=1)[self.rows, self.columns] - 1
        self.track = tracks.permutations[occurrence % _FOLLOW_PERMUTATIONS, row_sample[self.rows]]
        self.seconds = duration[self.rows, self.columns]
        self.end = tracks.index(self.seconds)

    @property
    def at(self) -> tuple[np.ndarray, np.ndarray]:
        """Index of the FOLLOW slots into a (rows, K) array."""
        return self.rows, self.columns

    def at_end(self, table: np.ndarray) -> np.ndarray:
        """A track table (x, speed, heading_change, ...) read at the end of each FOLLOW."""
        return table[self.track, self.end]


class _BatchRun:
    """One Simulator.simulate call: the (rows, K) segment arrays of a batch, filled in pass by pass.

    The passes run in order (depth, then speed and heading, then displacements, then distances); each
    reads what the earlier ones computed, and FOLLOW slots are overwritten from the target tracks.
    """

    def __init__(self, simulator: "Simulator", batch: EncodedBatch):
        self.profile = simulator.profile
        self.max_units = simulator.max_units
        self.tables = simulator._tables
        self._expand_follow_rows(simulator, batch.ids)
        self.surge = self.lookup("surge")
        self.heave = self.lookup("heave")
        self.duration = self.lookup("duration")
        self.turn = self.lookup("turn")
        self.stops = simulator._stops.take(self.ids)
        self.cos_turn, self.sin_turn = self.lookup("cos_turn"), self.lookup("sin_turn")
        self.follow: _FollowSlots | None = None
        if self.follow_mask.any():
            self.follow = _FollowSlots(simulator.follow_tracks, self.follow_mask, self.row_sample, self.duration)
            at = self.follow.at
            self.turn[at] = self.follow.at_end(self.follow.tracks.heading_change)
            self.cos_turn[at] = np.cos(self.turn[at])
            self.sin_turn[at] = np.sin(self.turn[at])
        self._integrate_depth()
        self._integrate_speed_and_heading()
        self._displacements()
        self._distances()

    def lookup(self, name: str) -> np.ndarray:
        """The (rows, K) values of one instruction table for this batch."""
        return self.tables[name].take(self.ids)

    def _expand_follow_rows(self, simulator: "Simulator", ids: np.ndarray) -> None:
        """Rows: one per plain program, then `samples` consecutive rows per program with FOLLOW."""
        n = ids.shape[0]
        follow_mask = simulator._follows[ids]
        has_follow = follow_mask.any(axis=1)
        if has_follow.any():
            samples = simulator.follow_tracks.samples
            plain = np.flatnonzero(~has_follow)
            followed = np.flatnonzero(has_follow)
            row_program = np.concatenate([plain, np.repeat(followed, samples)])
            row_sample = np.concatenate([np.zeros(len(plain), dtype=np.intp), np.tile(np.arange(samples), len(followed))])
            ids, follow_mask = ids[row_program], follow_mask[row_program]
        else:
            row_program = np.arange(n)
            row_sample = np.zeros(n, dtype=np.intp)
            plain, followed, samples = row_program, np.zeros(0, dtype=np.intp), 1
        self.ids, self.follow_mask = ids, follow_mask
        self.row_program, self.row_sample = row_program, row_sample
        self.plain_programs, self.followed_programs, self.samples = plain, followed, samples

    def _integrate_depth(self) -> None:
        """Depth at the start and end of each command, in sequence over the commands.

        SURFACE and GPSFIX last as long as the ascent from the depth they start at.
        """
        p = self.profile
        duration, heave = self.duration, self.heave
        rows, width = shape = duration.shape
        self.start_depth = start_depth = np.empty(shape)
        self.end_depth = end_depth = np.empty(shape)
        z = np.full(rows, p.start_depth)
        ascends = self.lookup("ascends")
        any_ascent = bool(ascends.any())
        if self.follow is not None:
            follow_depth_change = np.zeros(shape)
            follow_depth_change[self.follow.at] = self.follow.at_end(self.follow.tracks.depth_change)
            follow_float = self.follow_mask.astype(float)
        for k in range(width):
            start_depth[:, k] = z
            if any_ascent:
                duration[:, k] += ascends[:, k] * z * (1.0 / p.heave_rate)
            step = heave[:, k] * duration[:, k]
            if self.follow is not None:
                step += follow_depth_change[:, k] * follow_float[:, k]
            z = np.clip(z + step, 0.0, p.rated_depth)
            end_depth[:, k] = z

    def _integrate_speed_and_heading(self) -> None:
        """Speed at the start and end of each command, the heading at its start, and the end times."""
        rows, width = shape = self.duration.shape
        self.decay = np.exp(self.duration * (-1.0 / self.profile.surge_time_constant))
        # u' = gain u + offset: the first-order relaxation, reset by STOP and by the end of FOLLOW.
        gain = np.where(self.stops, 0.0, self.decay)
        offset = np.where(self.stops, 0.0, self.surge * (1.0 - self.decay))
        if self.follow is not None:
            gain[self.follow.at] = 0.0
            offset[self.follow.at] = self.follow.at_end(self.follow.tracks.speed)
        cos_turn, sin_turn = self.cos_turn, self.sin_turn
        self.start_speed = start_speed = np.empty(shape)
        self.end_speed = end_speed = np.empty(shape)
        self.heading_x = heading_x = np.empty(shape)
        self.heading_y = heading_y = np.empty(shape)
        u = np.zeros(rows)
        hx = np.ones(rows)
        hy = np.zeros(rows)
        for k in range(width):
            start_speed[:, k] = u
            u = gain[:, k] * u + offset[:, k]
            end_speed[:, k] = u
            heading_x[:, k] = hx
            heading_y[:, k] = hy
            hx, hy = hx * cos_turn[:, k] - hy * sin_turn[:, k], hx * sin_turn[:, k] + hy * cos_turn[:, k]
        self.end_heading = np.cumsum(self.turn, axis=1)
        self.end_time = np.cumsum(self.duration, axis=1)

    def _displacements(self) -> None:
        """Per-segment constants of the closed form and the end position of every command.

        D(t) = B t + C1 (r(t) - 1) + C2 (q(t) - 1), r = exp(i omega t), q = exp(-t/tau) r, in the
        world frame (B for straight segments, C1 for turning ones).
        """
        heading_x, heading_y, duration = self.heading_x, self.heading_y, self.duration
        cos_turn, sin_turn, decay = self.cos_turn, self.sin_turn, self.decay
        c1_gain = self.lookup("c1_gain")
        self.c1x, self.c1y = c1x, c1y = heading_y * c1_gain, -heading_x * c1_gain  # h U / (i omega)
        b_gain = self.lookup("b_gain")
        self.bx, self.by = heading_x * b_gain, heading_y * b_gain
        inv_re, inv_im = self.lookup("inv_a_re"), self.lookup("inv_a_im")
        self.slip = slip = self.start_speed - self.surge
        self.c2x = c2x = slip * (heading_x * inv_re - heading_y * inv_im)
        self.c2y = c2y = slip * (heading_x * inv_im + heading_y * inv_re)
        dx = self.bx * duration + c1x * (cos_turn - 1.0) - c1y * sin_turn + c2x * (decay * cos_turn - 1.0) - c2y * (decay * sin_turn)
        dy = self.by * duration + c1x * sin_turn + c1y * (cos_turn - 1.0) + c2x * (decay * sin_turn) + c2y * (decay * cos_turn - 1.0)
        if self.follow is not None:
            at, tracks = self.follow.at, self.follow.tracks
            hfx, hfy = heading_x[at], heading_y[at]
            tx, ty = self.follow.at_end(tracks.x), self.follow.at_end(tracks.y)
            dx[at] = hfx * tx - hfy * ty
            dy[at] = hfx * ty + hfy * tx
        self.dx, self.dy = dx, dy
        self.end_x = np.cumsum(dx, axis=1)
        self.end_y = np.cumsum(dy, axis=1)
        self.base_x = self.end_x - dx - c1x - c2x
        self.base_y = self.end_y - dy - c1y - c2y

    def _distances(self) -> None:
        """Distance travelled in each command, horizontally and vertically, and the deepest point."""
        tau = self.profile.surge_time_constant
        self.horizontal_distance = self.surge * self.duration + self.slip * (tau * (1.0 - self.decay))
        self.vertical_distance = np.abs(self.end_depth - self.start_depth)
        self.max_depth = np.maximum(self.start_depth, self.end_depth)  # depth is monotone inside a closed-form segment
        self.surface_time = self._surface_time()
        if self.follow is not None:
            at, tracks = self.follow.at, self.follow.tracks
            self.horizontal_distance[at] = self.follow.at_end(tracks.horizontal_distance)
            self.vertical_distance[at] = np.maximum(self.follow.at_end(tracks.vertical_distance), self.vertical_distance[at])

    def _surface_time(self) -> np.ndarray:
        """Seconds at the surface in each closed-form segment: depth is z0 + w t, clipped at 0.

        At the surface and not diving: the whole command; ascending: what is left after reaching it
        (SURFACE: nothing, GPSFIX: the fix); diving or below the surface and not rising: nothing."""
        z0, w, duration = self.start_depth, self.heave, self.duration
        at_surface = z0 <= SURFACE_EPSILON_M
        reach = np.divide(z0, -w, out=np.full_like(z0, np.inf), where=w < 0)
        rising = np.where(w < 0, np.maximum(duration - reach, 0.0), 0.0)
        return np.where(at_surface, np.where(w <= 0, duration, 0.0), rising)

    def trace(self, keep_nodes: bool) -> Trace:
        """Sample the nodes of every segment and gather the per-command summary."""
        nodes = _NodeSampler(self, keep_nodes)
        nodes.sample()
        if self.follow is not None:
            self.max_depth[self.follow.at] = nodes.follow_max_depth
            # A FOLLOW's depth is the target's: its time at the surface is counted at the nodes.
            self.surface_time[self.follow.at] = nodes.follow_surfaced_fraction * self.duration[self.follow.at]
        return Trace(
            row_program=self.row_program,
            row_sample=self.row_sample,
            plain_programs=self.plain_programs,
            followed_programs=self.followed_programs,
            samples=self.samples,
            ids=self.ids,
            duration=self.duration,
            end_time=self.end_time,
            end_x=self.end_x,
            end_y=self.end_y,
            end_depth=self.end_depth,
            end_heading=self.end_heading,
            end_speed=self.end_speed,
            horizontal_distance=self.horizontal_distance,
            vertical_distance=self.vertical_distance,
            max_range=nodes.max_range.astype(float),
            range_time_integral=nodes.range_integral.astype(float) * (self.duration * (1.0 / (3.0 * nodes.nodes))),
            max_depth=self.max_depth,
            surfaced_range=np.sqrt(nodes.surfaced2.astype(float)),
            surface_time=self.surface_time,
            node_x=nodes.node_x,
            node_y=nodes.node_y,
            node_depth=nodes.node_depth,
            start_depth=self.profile.start_depth,
            max_units=self.max_units,
        )


class _NodeSampler:
    """Range from the operator at `nodes` equal intervals of every segment of a run, in float32.

    Positions advance by powers of the one-interval rotation and decay (multiplications only: no
    trigonometry per node).  The loop runs in float32: it is memory-bound, and 1e-7 relative error
    (micrometres) is immaterial.  The range integral uses Simpson's weights over the nodes.
    """

    def __init__(self, run: _BatchRun, keep_nodes: bool):
        f32 = NODE_DTYPE
        p = run.profile
        self.run, self.keep_nodes = run, keep_nodes
        self.nodes = nodes = p.nodes_per_command
        shape = run.duration.shape
        self.cos_step, self.sin_step = run.lookup("cos_step").astype(f32), run.lookup("sin_step").astype(f32)
        self.step_decay = np.exp(run.duration * (-1.0 / (p.surge_time_constant * nodes))).astype(f32)
        self.step_x = (run.bx * run.duration * (1.0 / nodes)).astype(f32)
        self.step_y = (run.by * run.duration * (1.0 / nodes)).astype(f32)
        self.step_z = (run.heave * run.duration * (1.0 / nodes)).astype(f32)
        self.c1x, self.c1y, self.c2x, self.c2y = (a.astype(f32) for a in (run.c1x, run.c1y, run.c2x, run.c2y))
        self.base_x, self.base_y = run.base_x.astype(f32), run.base_y.astype(f32)
        self.rx = np.ones(shape, dtype=f32)
        self.ry = np.zeros(shape, dtype=f32)
        self.d = np.ones(shape, dtype=f32)
        self.depth = run.start_depth.astype(f32)
        # The last node takes the exact end depth: eight float32 steps of an ascent that ends at the
        # surface land a few ulps (~1e-6 m) below it, and then the robot would never count as surfaced
        # there, so surfacing_distance depended on whether a padding column followed (the batch width).
        self.segment_end_depth = run.end_depth.astype(f32)
        self.max_range = np.zeros(shape, dtype=f32)
        self.range_integral = np.zeros(shape, dtype=f32)
        self.surfaced2 = np.zeros(shape, dtype=f32)
        self.may_surface = run.follow is not None or bool((run.end_depth <= SURFACE_EPSILON_M).any())
        if run.follow is not None:
            at = run.follow.at
            self.follow_x0, self.follow_y0 = run.end_x[at] - run.dx[at], run.end_y[at] - run.dy[at]
            self.follow_z0 = run.start_depth[at]
            self.follow_max_depth = self.follow_z0.copy()
            self.follow_surfaced_fraction = np.zeros_like(self.follow_z0)
            self.follow_hx, self.follow_hy = run.heading_x[at], run.heading_y[at]
        self.node_x = np.empty((nodes + 1,) + shape) if keep_nodes else None
        self.node_y = np.empty((nodes + 1,) + shape) if keep_nodes else None
        self.node_depth = np.empty((nodes + 1,) + shape) if keep_nodes else None
        self.gx, self.gy, self.px, self.py, self.z, self.work, self.horizontal2 = (np.empty(shape, dtype=f32) for _ in range(7))
        self.rated_depth, self.start_z = f32(p.rated_depth), f32(p.start_depth)

    def sample(self) -> None:
        """Visit the nodes 0..nodes of every segment at once, accumulating the range summaries."""
        for j in range(self.nodes + 1):
            if j:
                self._advance(last=j == self.nodes)
            self._position()
            if self.run.follow is not None:
                self._follow_position(j)
            self._accumulate(j)

    def _advance(self, last: bool) -> None:
        """One interval on: rotate, decay and translate the closed form; the depth steps linearly."""
        work = self.work
        np.multiply(self.rx, self.sin_step, out=work)
        self.rx *= self.cos_step
        self.rx -= self.ry * self.sin_step
        self.ry *= self.cos_step
        self.ry += work
        self.d *= self.step_decay
        self.base_x += self.step_x
        self.base_y += self.step_y
        if last:
            self.depth = self.segment_end_depth
        else:
            self.depth += self.step_z

    def _position(self) -> None:
        """px, py, z at the current node from the closed form (in the preallocated buffers)."""
        gx, gy, px, py, z = self.gx, self.gy, self.px, self.py, self.z
        np.multiply(self.c2x, self.d, out=gx)
        gx += self.c1x
        np.multiply(self.c2y, self.d, out=gy)
        gy += self.c1y
        np.multiply(gx, self.rx, out=px)
        px -= gy * self.ry
        px += self.base_x
        np.multiply(gx, self.ry, out=py)
        py += gy * self.rx
        py += self.base_y
        np.maximum(self.depth, 0.0, out=z)
        np.minimum(z, self.rated_depth, out=z)

    def _follow_position(self, j: int) -> None:
        """Overwrite the FOLLOW slots with the target tracks at node j, rotated into the world frame."""
        follow = self.run.follow
        tracks, at, track = follow.tracks, follow.at, follow.track
        index = tracks.index(follow.seconds * (j / self.nodes))
        tx, ty = tracks.x[track, index], tracks.y[track, index]
        hfx, hfy = self.follow_hx, self.follow_hy
        self.px[at] = self.follow_x0 + hfx * tx - hfy * ty
        self.py[at] = self.follow_y0 + hfx * ty + hfy * tx
        zf = np.clip(self.follow_z0 + tracks.depth_change[track, index], 0.0, self.run.profile.rated_depth)
        self.z[at] = zf
        np.maximum(self.follow_max_depth, zf, out=self.follow_max_depth)
        weight = (0.5 if j in (0, self.nodes) else 1.0) / self.nodes  # trapezoid rule over the nodes
        self.follow_surfaced_fraction += weight * (zf <= SURFACE_EPSILON_M)

    def _accumulate(self, j: int) -> None:
        """Fold the range from the operator at node j into the maximum, the integral and the surfaced range."""
        px, py, z, work, horizontal2 = self.px, self.py, self.z, self.work, self.horizontal2
        np.multiply(px, px, out=horizontal2)
        horizontal2 += py * py
        np.subtract(z, self.start_z, out=work)
        work *= work
        work += horizontal2
        distance = np.sqrt(work, out=work)
        np.maximum(self.max_range, distance, out=self.max_range)
        if j in (0, self.nodes):
            self.range_integral += distance
        else:
            self.range_integral += NODE_DTYPE(4.0 if j % 2 else 2.0) * distance
        if self.may_surface:
            horizontal2 *= z <= SURFACE_EPSILON_M
            np.maximum(self.surfaced2, horizontal2, out=self.surfaced2)
        if self.keep_nodes:
            self.node_x[j], self.node_y[j], self.node_depth[j] = px, py, z


def random_programs(
    language: Language,
    count: int,
    rng: np.random.Generator,
    min_commands: int = 1,
    max_commands: int = 12,
    allow_follow: bool = True,
) -> list[Program]:
    """Random consistent programs: commands uniform over the language, arguments uniform over the numbers.

    A FOLLOW drawn before any TUNETRACKER gets one inserted in front of it, so every program parses.
    """
    commands = [c for c in language.commands if allow_follow or c != "FOLLOW"]
    numbers = list(language.numbers)
    programs: list[Program] = []
    lengths = rng.integers(min_commands, max_commands + 1, size=count)
    for length in lengths:
        picks = rng.integers(0, len(commands), size=length)
        arguments = rng.integers(0, len(numbers), size=length)
        with_argument = rng.random(length) < 0.5
        tokens: list[str] = []
        seen: set[str] = set()
        for pick, argument, optional_given in zip(picks, arguments, with_argument):
            command = commands[pick]
            spec = language.commands[command]
            for needed in spec.requires_earlier:
                if needed not in seen:
                    tokens.append(needed)
                    seen.add(needed)
            tokens.append(command)
            seen.add(command)
            if spec.argument.value == "required" or (spec.argument.value == "optional" and optional_given):
                tokens.append(numbers[argument])
        tokens.append(language.execute)
        programs.append(language.parse(tokens))
    return programs


__all__ = [
    "EFFECTS",
    "Effect",
    "EncodedBatch",
    "FollowTracks",
    "InstructionTable",
    "ModelError",
    "Simulator",
    "Trace",
    "random_programs",
    "SURFACE_EPSILON_M",
]
