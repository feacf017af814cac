"""Driving a robot that knows its pose (:class:`Driver`): goals in order, an A* route to the first,
DWA along it at the speed the filter's uncertainty allows (:func:`._ekf.allowed_speed`).

A route is planned once per goal (again after a search or a restart forgets it); a goal that cannot
be reached is said once and the robot brakes. A searching robot's exploratory motion
(:class:`._hypotheses.Exploration`) is not planned here, but the driver holds it as the last
command, so that braking afterwards starts from the speed the robot has.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from fleet.mapdb import Occupancy

from ._ekf import DelayedEkf, allowed_speed
from ._navigation import DwaPlanner, Limits, NoPath, astar

log = logging.getLogger(__name__)

GOAL_REACHED_M = 0.3


class Driver:
    """Goals, route and velocity of one robot.

    Args:
        occupancy: the map's drivable space.
        robot_id: its name, for what it says.
        on_route: ``on_route(time_s, goal)``: a route to ``goal`` ``(x, y)`` was just planned (the log's ``/nav/goal``).
    """

    def __init__(self, occupancy: Occupancy, *, robot_id: str, on_route: Callable[[float, tuple], None]):
        self.occupancy, self.robot_id, self.on_route = occupancy, robot_id, on_route
        self.limits = Limits()
        self.planner = DwaPlanner(occupancy, self.limits)
        self.route: np.ndarray | None = None
        self._no_path = ""  # the last route that could not be planned, said once
        self.goals: list[tuple[float, float]] = []
        self.velocity = np.zeros(3)

    def set_goals(self, goals: list[tuple[float, float]]) -> None:
        self.goals = list(goals)
        self.route = None

    def hold(self, velocity: np.ndarray) -> np.ndarray:
        """``velocity`` commanded by someone else (a search's exploration) is the robot's now."""
        self.velocity = velocity
        return self.velocity

    def command(self, time_s: float, ekf: DelayedEkf) -> np.ndarray:
        """The body velocity toward the goals from ``ekf``'s pose; braking when there are none or no route."""
        if not self.goals:
            return self.hold(self.planner.brake(self.velocity))
        pose = ekf.pose
        if np.linalg.norm(pose[:2] - np.asarray(self.goals[0])) < GOAL_REACHED_M:
            self.goals.pop(0)
            self.route = None
            if not self.goals:
                return self.hold(self.planner.brake(self.velocity))
        if self.route is None:
            try:
                self.route = astar(self.occupancy, pose[:2], self.goals[0])
            except NoPath as error:
                if str(error) != self._no_path:  # once, not at every control step
                    log.warning("%s: %s", self.robot_id, error)
                self._no_path = str(error)
                return self.hold(self.planner.brake(self.velocity))
            self.on_route(time_s, self.goals[0])
        speed = allowed_speed(ekf, self.limits.max_speed)
        return self.hold(self.planner.command(pose, self.velocity, self.route, speed_limit=speed))
