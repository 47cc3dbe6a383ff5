"""The cell's geometry: one world frame for demonstrations, simulation and services.

World frame (right-handed, metres):

* origin on the floor, below the centre of the table top;
* ``+x`` points from the robot towards the person (the robot stands on the far side
  of the table, the person faces it across the table);
* ``+y`` runs along the table, from the person's right to their left, so a covering
  motion that sweeps the cloth across the box is monotone in ``y`` (the paper's
  ``Fdim``, Algorithm 1);
* ``+z`` points up.

Everything a demonstration, the simulated world or a service needs to agree on about
where things are lives here, so no other module spells a position.  The layout follows
the paper's cell (Qian et al., Fig. 19 and Fig. 23): the UR5 on the table edge, the
obstacle box in the middle, tools at their places on the robot's side, the person's
hand working from the near side.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Box",
    "CELL",
    "CellGeometry",
    "OBSTACLE_GRID",
    "obstacle_box",
]


@dataclass(frozen=True)
class Box:
    """An axis-aligned box (or one turned by ``yaw`` about +z) standing on the table.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Centre of the box in the world frame (m).
    size : ndarray, shape (3,)
        Extent along the box's own x, y, z axes: length ``l``, width ``w``, height ``h`` (m).
    yaw : float
        Rotation about +z (rad).
    """

    center: np.ndarray
    size: np.ndarray
    yaw: float = 0.0

    @property
    def top_z(self) -> float:
        return float(self.center[2] + self.size[2] / 2.0)

    def contains_xy(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Mask of the points whose (x, y) lies over the box footprint grown by ``margin``."""
        p = np.atleast_2d(np.asarray(points, dtype=float))[:, :2] - self.center[:2]
        c, s = np.cos(-self.yaw), np.sin(-self.yaw)
        local = p @ np.array([[c, s], [-s, c]])
        half = self.size[:2] / 2.0 + margin
        return np.all(np.abs(local) <= half, axis=1)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance from each point to the box (0 inside)."""
        p = np.atleast_2d(np.asarray(points, dtype=float)) - self.center
        c, s = np.cos(-self.yaw), np.sin(-self.yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        local = p @ rot.T
        excess = np.maximum(np.abs(local) - self.size / 2.0, 0.0)
        return np.linalg.norm(excess, axis=1)


@dataclass(frozen=True)
class CellGeometry:
    """Fixed layout of the collaborative cell (metres, world frame)."""

    table_size: tuple[float, float, float] = (1.00, 1.40, 0.74)
    """Table top length (x), width (y) and the height of its top surface above the floor."""
    robot_base_xy: tuple[float, float] = (-0.42, 0.0)
    """UR5 base centre on the table top, on the far side from the person."""
    person_xy: tuple[float, float] = (0.85, 0.0)
    """Where the person stands (their sternum's projection on the floor)."""
    obstacle_xy: tuple[float, float] = (0.10, 0.0)
    """Centre of the obstacle box's footprint."""
    obstacle_length: float = 0.30
    """The box's extent along x (fixed; the paper varies width and height only)."""
    screwdriver_xy: tuple[float, float] = (-0.12, 0.32)
    screw_box_xy: tuple[float, float] = (-0.12, -0.32)
    tool_return_xy: tuple[float, float] = (-0.20, 0.45)
    """Where a fetched screwdriver is put down."""
    hand_rest_xy: tuple[float, float] = (0.42, -0.20)
    """The person's hand resting on the table edge before a motion starts."""
    handover_xyz: tuple[float, float, float] = (0.30, 0.02, 0.98)
    """Typical point in front of the person where a tool changes hands."""
    covering_hand_x: float = 0.20
    """The person's hand sweeps the cloth along y at this x, over the box."""
    covering_robot_offset: tuple[float, float, float] = (-0.26, 0.0, 0.0)
    """The robot holds the cloth's far edge: its gripper is the hand shifted by this (§5.3)."""
    handover_robot_offset: tuple[float, float, float] = (0.0, 0.0, 0.055)
    """A hand-over presents the tool over the person's open palm: the gripper goes to the
    hand (the palm's centre) shifted by this.  The palm is 3 cm thick and lies flat; the
    2F-85's pads reach 2.1 cm under the TCP (closed), so they keep 1.9 cm above the palm,
    and the screw box (6 cm tall, its centre 0.7 cm under the TCP) comes down to 3 mm above
    it.  At the hand itself the pads went 9-37 mm into the glove in every hand-over of a
    40-run series (bc63e09, :mod:`pickassist.evaluation.glove`)."""
    covering_y_span: tuple[float, float] = (-0.36, 0.36)
    """Shared start and end of the covering sweep in y (the paper's Assumption 2)."""
    covering_rest_height: float = 0.05
    """Height of the hand above the table at the start and end of the sweep."""

    @property
    def table_top_z(self) -> float:
        return self.table_size[2]

    @property
    def robot_base(self) -> np.ndarray:
        return np.array([*self.robot_base_xy, self.table_top_z])

    def on_table(self, xy: tuple[float, float], height: float = 0.0) -> np.ndarray:
        """World point ``height`` above the table top at ``xy``."""
        return np.array([xy[0], xy[1], self.table_top_z + height])

    @property
    def covering_start(self) -> np.ndarray:
        return np.array([self.covering_hand_x, self.covering_y_span[0],
                         self.table_top_z + self.covering_rest_height])

    @property
    def covering_end(self) -> np.ndarray:
        return np.array([self.covering_hand_x, self.covering_y_span[1],
                         self.table_top_z + self.covering_rest_height])


CELL = CellGeometry()
"""The cell everything in this project uses."""

OBSTACLE_GRID: tuple[tuple[float, float], ...] = tuple(
    (w, h) for w in (0.070, 0.140, 0.210) for h in (0.117, 0.185, 0.259)
)
"""The paper's Table 1: obstacle (width, height) in metres, env1 … env9 in this order."""


def obstacle_box(width: float, height: float, cell: CellGeometry = CELL) -> Box:
    """The obstacle box of the given width (along y) and height, standing on the table."""
    if not (width > 0 and height > 0):
        raise ValueError(f"obstacle width and height must be positive, got {width}, {height}")
    return Box(
        center=np.array([cell.obstacle_xy[0], cell.obstacle_xy[1],
                         cell.table_top_z + height / 2.0]),
        size=np.array([cell.obstacle_length, width, height]),
    )
