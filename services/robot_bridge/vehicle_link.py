"""The bridge's end of the command link to the vehicle process (services/robot_bridge/vehicle.py).

The bridge starts the vehicle as a process of its own (its own session: no signal meant for the
bridge reaches it), sends it orders and a feed at least every feed period, and keeps the newest
state it reported. Nothing here blocks the bridge's loop: orders are single writes to a
non-blocking pipe, the vehicle's lines are read by a thread into a queue.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

VEHICLE_COMMAND = (sys.executable, "-m", "services.robot_bridge.vehicle")
HALTED_STATE = {"stop": "stopped", "hold": "holding", "surface": "surfacing"}
CLOSE_WAIT_S = 1.0  # at the bridge's stop: the vehicle's failsafe and record take milliseconds
MAX_VEHICLE_STARTS = 4  # a vehicle that keeps ending is left down: every order then fails


class VehicleError(RuntimeError):
    """The vehicle did not take an order."""


@dataclass(frozen=True)
class VehicleSettings:
    record: Path  # the vehicle's record: its last state and the failsafe it performed by itself
    time_scale: float
    failsafe: str
    link_timeout_s: float
    feed_period_s: float


@dataclass
class VehicleLink:
    """The vehicle as the bridge sees it: state, command, progress, position and last event, from
    its newest status (or from the bridge's last order, until a status about that order arrives)."""

    settings: VehicleSettings
    state: str = "idle"
    command_id: str | None = None
    progress: float = 0.0
    where: tuple[float, float, float] = (0.0, 0.0, 0.0)
    detail: str = ""
    previous: dict | None = None  # what the previous vehicle recorded, once this one said hello
    hello: bool = False
    seq: int = 0
    exits: list[int] = field(default_factory=list)
    _lines: queue.Queue = field(default_factory=queue.Queue)
    _fed_at: float = float("-inf")

    def __post_init__(self) -> None:
        self._start()

    def _start(self) -> None:
        # Its own session and no parent-death signal: a bridge killed by SIGKILL leaves it running,
        # and its end of file on the pipe is what makes it perform the failsafe.
        self.process = subprocess.Popen(VEHICLE_COMMAND, stdin=subprocess.PIPE, stdout=subprocess.PIPE, start_new_session=True)
        self._input = self.process.stdin.fileno()
        os.set_blocking(self._input, False)
        threading.Thread(target=self._read, args=(self.process,), name="vehicle-reader", daemon=True).start()
        settings = self.settings
        self._send({"record": str(settings.record.resolve()), "time_scale": settings.time_scale, "failsafe": settings.failsafe, "link_timeout_s": settings.link_timeout_s})

    def _read(self, process: subprocess.Popen) -> None:
        for line in process.stdout:
            try:
                self._lines.put(json.loads(line))
            except ValueError:
                continue
        self._lines.put(None)  # end of file: the vehicle process ended

    def _send(self, order: dict) -> None:
        if self.down:
            raise VehicleError(f"the vehicle process is down: it ended {len(self.exits)} times (codes {self.exits})")
        try:
            os.write(self._input, (json.dumps(order) + "\n").encode())  # one line, under PIPE_BUF: whole or not at all
        except BlockingIOError:
            raise VehicleError("the vehicle takes no orders: its input is full") from None
        except BrokenPipeError:
            raise VehicleError("the vehicle process has ended") from None

    def execute(self, command_id: str, program: tuple[str, ...] | list[str]) -> None:
        self.seq += 1
        self._send({"op": "execute", "seq": self.seq, "command_id": command_id, "program": list(program)})
        self.state, self.command_id, self.progress = "executing", command_id, 0.0

    def halt(self, action: str, why: str) -> bool:
        """stop, hold or surface; False when the vehicle did not take the order (an ended vehicle
        is not moving; one that takes no input performs its own failsafe)."""
        self.seq += 1
        self.state = HALTED_STATE[action]
        try:
            self._send({"op": "halt", "seq": self.seq, "action": action, "why": why})
        except VehicleError:
            return False
        return True

    def feed(self, now: float) -> None:
        """The link's sign of life, at least every feed period: its silence is the vehicle's failsafe."""
        if now - self._fed_at >= self.settings.feed_period_s:
            self._fed_at = now
            try:
                self._send({"op": "feed"})
            except VehicleError:
                pass  # an ended vehicle is noticed by poll(), a full pipe by the vehicle itself

    def poll(self) -> list[dict]:
        """The statuses that arrived; an ended vehicle is started again (it resumes from its
        record) and reported as {"ended": returncode}."""
        statuses: list[dict] = []
        while True:
            try:
                status = self._lines.get_nowait()
            except queue.Empty:
                return statuses
            if status is None:
                statuses.append({"ended": self._restart()})
                continue
            self._follow(status)
            statuses.append(status)

    def _follow(self, status: dict) -> None:
        if "hello" in status:
            self.hello, self.previous = True, status["hello"].get("previous")
        if int(status.get("seq", -1)) < self.seq:
            return  # about the state before the last order: the order's effect is not in it yet
        self.state, self.command_id, self.progress = status["state"], status["command_id"], float(status["progress"])
        self.where, self.detail = tuple(status["position"]), status["detail"]

    def _restart(self) -> int:
        returncode = self.process.wait()
        self.exits.append(returncode)
        self.seq, self.state, self.command_id, self.hello = 0, "idle", None, False
        if not self.down:
            self._start()
        return returncode

    @property
    def down(self) -> bool:
        return len(self.exits) >= MAX_VEHICLE_STARTS

    def position(self, now: float) -> tuple[float, float, float]:
        return self.where

    def close(self) -> None:
        """End the link as a stopping bridge does: the vehicle performs its failsafe if it was
        executing, records its state and exits."""
        try:
            self.process.stdin.close()
            self.process.wait(timeout=CLOSE_WAIT_S)
        except (OSError, subprocess.TimeoutExpired):
            pass  # it ends by itself once it has recorded the failsafe
