"""Clutter that is not in the map: people and carts walking the drivable floor on their own seeded paths.

Each mover starts on a random drivable cell and walks straight legs to random
goals it can see along drivable cells (2-12 m away), pausing between legs. The
path is a deterministic function of ``(occupancy, seed)``: :meth:`Clutter.at`
gives every mover's pose at any time (legs are drawn lazily as time goes on,
always in the same order), so frames rendered at time ``t`` and the ground truth
reported for ``t`` agree. The shapes are analytic (a vertical cylinder for a
person, a yawed box for a cart) so the camera's shading kernel intersects them
directly (:mod:`sim_fleet._camera`); they occlude the building in the frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fleet.mapdb import Occupancy

CYLINDER, BOX = 1, 2  # shape codes shared with the camera kernel (0: no shape)


@dataclass(frozen=True)
class MoverKind:
    """What one kind of mover looks like and how fast it goes."""

    name: str
    shape: int  # CYLINDER (size[0] is the radius) or BOX (size[:2] are half extents along and across its heading)
    size: tuple[float, float, float]  # metres: radius or half length, half width, height
    speed_m_s: tuple[float, float]  # drawn uniformly per mover
    pause_s: tuple[float, float]  # at each goal
    albedo: tuple[float, float]  # range of the lower and the upper part's albedo
    split_m: float  # height where the lower part (trousers, a cart's base) ends


PERSON = MoverKind("person", CYLINDER, (0.25, 0.25, 1.7), (0.6, 1.4), (0.0, 4.0), (0.08, 0.7), 0.85)
CART = MoverKind("cart", BOX, (0.45, 0.28, 1.0), (0.4, 0.9), (1.0, 8.0), (0.15, 0.85), 0.25)

# The renderer's shape record (one per mover per frame); matches sim_fleet._shading.Shape.
SHAPE_DTYPE = np.dtype([("centre", "<f4", 3), ("size", "<f4", 3), ("axis", "<f4", 2), ("kind", "<i4"),
                        ("albedo", "<f4", 3)])


class _Path:
    """One mover's legs: times ``t[i]`` at ``xy[i]``; between two equal points it pauses."""

    def __init__(self, occupancy: Occupancy, cells: np.ndarray, kind: MoverKind, rng: np.random.Generator):
        self.occupancy, self.cells, self.kind, self.rng = occupancy, cells, kind, rng
        self.speed = float(rng.uniform(*kind.speed_m_s))
        start = self._random_point()
        self.t = [0.0]
        self.xy = [start]
        self.heading = [float(rng.uniform(-math.pi, math.pi))]

    def _random_point(self) -> np.ndarray:
        cell = self.cells[self.rng.integers(len(self.cells))]
        return self.occupancy.cell2world(cell)[0] + self.rng.uniform(-0.4, 0.4, 2) * self.occupancy.resolution_m

    def _clear(self, a: np.ndarray, b: np.ndarray) -> bool:
        steps = max(2, int(np.linalg.norm(b - a) / (0.5 * self.occupancy.resolution_m)) + 1)
        points = a + np.linspace(0.0, 1.0, steps)[:, None] * (b - a)
        return bool(np.all(self.occupancy.code_at(points) == Occupancy.DRIVABLE))

    def _extend(self) -> None:
        here = self.xy[-1]
        goal = None
        for _ in range(40):
            angle = self.rng.uniform(-math.pi, math.pi)
            length = self.rng.uniform(2.0, 12.0)
            candidate = here + length * np.array([math.cos(angle), math.sin(angle)])
            # Shorten the leg to the last drivable point along it.
            for scale in (1.0, 0.6, 0.35):
                end = here + scale * (candidate - here)
                if self._clear(here, end):
                    goal = end
                    break
            if goal is not None and np.linalg.norm(goal - here) > 0.5:
                break
            goal = None
        if goal is None:  # boxed in: stand still for a while
            self.t.append(self.t[-1] + 5.0)
            self.xy.append(here)
            self.heading.append(self.heading[-1])
            return
        heading = math.atan2(goal[1] - here[1], goal[0] - here[0])
        arrive = self.t[-1] + float(np.linalg.norm(goal - here)) / self.speed
        self.t += [arrive, arrive + float(self.rng.uniform(*self.kind.pause_s))]
        self.xy += [goal, goal]
        self.heading += [heading, heading]

    def at(self, t: float) -> tuple[float, float, float, float, float]:
        """``(x, y, heading, vx, vy)`` at time ``t`` (s, >= 0)."""
        while self.t[-1] <= t:
            self._extend()
        i = int(np.searchsorted(self.t, t, side="right")) - 1
        t0, t1 = self.t[i], self.t[i + 1]
        a, b = self.xy[i], self.xy[i + 1]
        s = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
        x, y = a + s * (b - a)
        velocity = (b - a) / (t1 - t0) if t1 > t0 else np.zeros(2)
        return float(x), float(y), self.heading[i + 1], float(velocity[0]), float(velocity[1])


@dataclass(frozen=True)
class MoverState:
    """Ground truth of one mover at one time."""

    id: str
    kind: str
    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    size: tuple[float, float, float]

    def as_dict(self) -> dict:
        return {"id": self.id, "kind": self.kind, "x": self.x, "y": self.y, "yaw": self.yaw, "vx": self.vx,
                "vy": self.vy, "size": list(self.size)}


class Clutter:
    """People and carts moving on the drivable floor of ``occupancy``; deterministic per ``seed``.

    Args:
        occupancy: the map's floor grid (movers walk on its DRIVABLE cells).
        people, carts: how many of each.
        seed: their start points, speeds, looks and paths.
        floor_z: the storey floor (their base).
    """

    def __init__(self, occupancy: Occupancy, *, people: int = 8, carts: int = 2, seed: int = 0,
                 floor_z: float = 0.0):
        cells = np.argwhere(occupancy.codes == Occupancy.DRIVABLE)
        if len(cells) == 0 and people + carts:
            raise ValueError("the map has no drivable cells for clutter to walk on")
        self.floor_z = float(floor_z)
        self.kinds = [PERSON] * people + [CART] * carts
        self.ids = [f"person-{i}" for i in range(people)] + [f"cart-{i}" for i in range(carts)]
        rngs = [np.random.default_rng([seed, i]) for i in range(len(self.kinds))]
        self.albedo = np.array([[rng.uniform(*k.albedo), rng.uniform(*k.albedo)] for k, rng in zip(self.kinds, rngs)],
                               np.float32).reshape(-1, 2)
        self.paths = [_Path(occupancy, cells, k, rng) for k, rng in zip(self.kinds, rngs)]

    def __len__(self) -> int:
        return len(self.kinds)

    def at(self, t: float) -> list[MoverState]:
        """Every mover's ground truth at time ``t`` (seconds since the start)."""
        if t < 0:
            raise ValueError(f"clutter time must be >= 0, got {t}")
        states = []
        for mover_id, kind, path in zip(self.ids, self.kinds, self.paths):
            x, y, yaw, vx, vy = path.at(float(t))
            states.append(MoverState(mover_id, kind.name, x, y, yaw, vx, vy, kind.size))
        return states

    def shapes(self, t: float) -> np.ndarray:
        """(N,) :data:`SHAPE_DTYPE` records of every mover at ``t``, in world coordinates."""
        return shape_records(self.at(t), self.kinds, self.albedo, floor_z=self.floor_z)


def shape_records(states: list[MoverState], kinds: list[MoverKind], albedo: np.ndarray, *,
                  floor_z: float) -> np.ndarray:
    """The renderer's records of movers: world centre of the base, size, heading, shape code, albedo."""
    out = np.zeros(len(states), SHAPE_DTYPE)
    for i, (state, kind) in enumerate(zip(states, kinds)):
        out[i]["centre"] = (state.x, state.y, floor_z)
        out[i]["size"] = kind.size
        out[i]["axis"] = (math.cos(state.yaw), math.sin(state.yaw))
        out[i]["kind"] = kind.shape
        out[i]["albedo"] = (albedo[i, 0], albedo[i, 1], kind.split_m)
    return out


def robot_shapes(poses: np.ndarray, *, radius_m: float = 0.3, height_m: float = 1.0, albedo: float = 0.3,
                 floor_z: float = 0.0) -> np.ndarray:
    """(N,) records of robots at ``poses`` (N, 3), so robots see each other (a box of the robot's size).

    A camera inside a shape does not see it, so a robot's own box may stay in the list.
    """
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    out = np.zeros(len(poses), SHAPE_DTYPE)
    out["centre"] = np.column_stack([poses[:, :2], np.full(len(poses), floor_z)])
    out["size"] = (radius_m, radius_m, height_m)
    out["axis"] = np.column_stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])])
    out["kind"] = BOX
    out["albedo"] = (albedo, albedo * 1.6, height_m * 0.4)
    return out
