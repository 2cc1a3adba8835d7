"""Build the pybullet bodies of a pile scene: table, objects, pusher, obstacles, goal markers.

Facts behind the choices (measured; ``docs/design.md``): a thick box table rather than a
plane (cubes sink into planes), all objects of a pile in one batched ``createMultiBody`` with
maximal coordinates, and a 1 kg floating pusher held by a fixed constraint that the caller
moves with ``changeConstraint`` every step (a teleported mass-0 body lets cubes through).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb
from pybullet_utils.bullet_client import BulletClient

TABLE_HALF_EXTENTS = (1.0, 1.0, 0.05)
TABLE_MARGIN = 0.8  # least table beyond each workspace side (m): the 2 m table round 0.4 m
PUSHER_HEIGHT = 0.04  # tall enough that a pile never climbs over the blade
PUSHER_CLEARANCE = 0.001  # blade bottom above the table
PUSHER_MASS = 1.0
PUSHER_MAX_FORCE = 50.0
DISK_HEIGHT = 0.01
# beans: capsules lying flat, width over length as a kidney bean's; rolling and spinning
# friction (m: the lever of the resisting torque) let a bean roll a little and come to rest
BEAN_WIDTH = 0.6
BEAN_ROLLING_FRICTION = 1e-3
# objects of drawn sizes share this many shapes (sizes rounded to the nearest bin)
SIZE_BINS = 5
# colours for the RGB-D camera (sim/rgbd_camera.py); the segmentation camera sees body ids only
OBJECT_RGBA = (0.9, 0.35, 0.05, 1.0)  # orange: nfd_taichi.perception.OBJECT_HSV
TABLE_RGBA = (0.6, 0.6, 0.6, 1.0)  # grey: no hue to mistake for the objects'


@dataclass
class SceneBodies:
    """Body ids of one built world."""

    table: int
    objects: list[int]
    pusher: int
    pusher_constraint: int
    obstacles: list[int]


def connect() -> BulletClient:
    """A headless (DIRECT) pybullet client of its own, so several envs can live in one process."""
    return BulletClient(connection_mode=pb.DIRECT)


def configure_world(client: BulletClient, time_step: float, solver_iterations: int) -> None:
    """Reset the world and set the deterministic, fast physics parameters."""
    client.resetSimulation()
    client.setPhysicsEngineParameter(
        fixedTimeStep=time_step,
        numSolverIterations=solver_iterations,
        deterministicOverlappingPairs=1,
    )
    client.setGravity(0, 0, -9.81)


def table_half_extents(sides: tuple[float, float]) -> tuple[float, float, float]:
    """The table's half extents for a workspace of ``sides`` (m): the 2 m square table, or
    larger where the workspace reaches within ``TABLE_MARGIN`` of its edge (objects pushed
    past a workspace side must still lie on the table)."""
    hx, hy, hz = TABLE_HALF_EXTENTS
    return (max(hx, sides[0] / 2 + TABLE_MARGIN), max(hy, sides[1] / 2 + TABLE_MARGIN), hz)


def add_table(
    client: BulletClient,
    friction: float,
    center: tuple[float, float] = (0.5, 0.0),
    sides: tuple[float, float] = (0.4, 0.4),
) -> int:
    """The table under a workspace of ``sides`` (m) centred at ``center``, its top at z = 0."""
    hx, hy, hz = table_half_extents(sides)
    col = client.createCollisionShape(pb.GEOM_BOX, halfExtents=[hx, hy, hz])
    table = client.createMultiBody(0, col, -1, basePosition=[center[0], center[1], -hz])
    client.changeDynamics(table, -1, lateralFriction=friction)
    client.changeVisualShape(table, -1, rgbaColor=list(TABLE_RGBA))
    return table


def octahedron_vertices(size: float) -> list[list[float]]:
    """Six tips of a regular octahedron whose tip-to-tip extent is ``size``."""
    r = size / 2
    return [[r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r]]


def object_shapes(client: BulletClient, kind: str, size: float) -> tuple[int, int]:
    """(collision, visual) shape ids of one object of ``kind``; ``size`` = its largest extent."""
    if kind == "cubes":
        h = [size / 2] * 3
        return (
            client.createCollisionShape(pb.GEOM_BOX, halfExtents=h),
            client.createVisualShape(pb.GEOM_BOX, halfExtents=h, rgbaColor=OBJECT_RGBA),
        )
    if kind == "octahedra":
        verts = octahedron_vertices(size)
        # no indices -> convex hull; a small margin keeps contacts stable for tiny hulls
        col = client.createCollisionShape(pb.GEOM_MESH, vertices=verts)
        vis = client.createVisualShape(
            pb.GEOM_MESH,
            vertices=verts,
            indices=[0, 2, 4, 2, 1, 4, 1, 3, 4, 3, 0, 4, 2, 0, 5, 1, 2, 5, 3, 1, 5, 0, 3, 5],
            rgbaColor=OBJECT_RGBA,
        )
        return col, vis
    if kind == "disk":
        return (
            client.createCollisionShape(pb.GEOM_CYLINDER, radius=size / 2, height=DISK_HEIGHT),
            client.createVisualShape(
                pb.GEOM_CYLINDER, radius=size / 2, length=DISK_HEIGHT, rgbaColor=OBJECT_RGBA
            ),
        )
    if kind == "beans":
        r = BEAN_WIDTH * size / 2
        flat = client.getQuaternionFromEuler([0, np.pi / 2, 0])  # the capsule's axis along x
        return (
            client.createCollisionShape(
                pb.GEOM_CAPSULE, radius=r, height=size - 2 * r, collisionFrameOrientation=flat
            ),
            client.createVisualShape(
                pb.GEOM_CAPSULE, radius=r, length=size - 2 * r, visualFrameOrientation=flat,
                rgbaColor=OBJECT_RGBA,
            ),
        )  # fmt: skip
    raise ValueError(f"unknown object kind {kind!r}; expected one of {OBJECT_KINDS}")


OBJECT_KINDS = ("beans", "cubes", "disk", "octahedra")


def object_half_height(kind: str, size: float) -> float:
    if kind == "beans":
        return BEAN_WIDTH * size / 2
    return DISK_HEIGHT / 2 if kind == "disk" else size / 2


def footprint_radius(kind: str, size: float) -> float:
    """Radius (m) of the disc an object covers on the table seen from above, whatever its
    yaw: half a cube's face diagonal, half an octahedron's tip-to-tip extent or a bean's
    length, the disk's."""
    return size / np.sqrt(2.0) if kind == "cubes" else size / 2


def object_top_height(kind: str, size: float) -> float:
    """Height of an object's top above the table when it rests flat: a cube's edge, the
    disk's thickness, an octahedron's face-to-face distance (size / √3), a bean's width."""
    if kind == "octahedra":
        return size / np.sqrt(3.0)
    if kind == "beans":
        return BEAN_WIDTH * size
    return DISK_HEIGHT if kind == "disk" else size


def size_bins(sizes: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``sizes`` rounded to the nearest of ``SIZE_BINS`` sizes spanning [lo, hi] (one shape
    each keeps the batched body call)."""
    if hi <= lo:
        return np.full(len(sizes), float(hi))
    bins = np.linspace(lo, hi, SIZE_BINS)
    return bins[np.abs(np.asarray(sizes)[:, None] - bins[None]).argmin(1)]


def add_objects(
    client: BulletClient,
    kind: str,
    size: float | np.ndarray,
    mass: float | np.ndarray,
    friction: float,
    positions: np.ndarray,
    orientations: np.ndarray,
) -> list[int]:
    """All objects of one size in one batched body call (fast), then each body's dynamics
    set; ``size`` and ``mass`` one for all or one per object (sizes of a few distinct values:
    ``size_bins``). Bodies come in ``positions``' order."""
    k = len(positions)
    sizes = np.broadcast_to(np.asarray(size, dtype=np.float64), (k,))
    masses = np.broadcast_to(np.asarray(mass, dtype=np.float64), (k,))
    distinct = np.unique(sizes)
    if len(distinct) > 1:
        ids = np.empty(k, dtype=np.int64)
        for s in distinct:
            i = np.flatnonzero(sizes == s)
            ids[i] = add_objects(client, kind, float(s), masses[i], friction, positions[i],
                                 orientations[i])  # fmt: skip
        return ids.tolist()
    col, vis = object_shapes(client, kind, float(distinct[0]))
    if len(positions) == 1:
        ids = [
            client.createMultiBody(
                float(masses[0]),
                col,
                vis,
                basePosition=positions[0].tolist(),
                baseOrientation=orientations[0].tolist(),
                useMaximalCoordinates=True,
            )
        ]
    else:
        ids = list(
            client.createMultiBody(
                float(masses[0]),
                col,
                vis,
                batchPositions=positions.tolist(),
                useMaximalCoordinates=True,
            )
        )
        for body, orn in zip(ids, orientations, strict=True):
            client.resetBasePositionAndOrientation(
                body, client.getBasePositionAndOrientation(body)[0], orn.tolist()
            )
    for body, m in zip(ids, masses, strict=True):
        # with maximal coordinates the mass must be passed again (design.md)
        client.changeDynamics(body, -1, mass=float(m), lateralFriction=friction)
        if kind == "octahedra":
            client.changeDynamics(body, -1, collisionMargin=0.0005)
        if kind == "beans":
            client.changeDynamics(body, -1, rollingFriction=BEAN_ROLLING_FRICTION,
                                  spinningFriction=BEAN_ROLLING_FRICTION)  # fmt: skip
    return ids


def pusher_center_z() -> float:
    return PUSHER_CLEARANCE + PUSHER_HEIGHT / 2


def add_pusher(
    client: BulletClient, length: float, thickness: float, friction: float, pose_z: float
) -> tuple[int, int]:
    """Blade box: local x = thickness (the push normal), local y = length. Returns (body, cid)."""
    half = [thickness / 2, length / 2, PUSHER_HEIGHT / 2]
    col = client.createCollisionShape(pb.GEOM_BOX, halfExtents=half)
    vis = client.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.2, 0.2, 0.8, 1])
    start = [0.5, 0.0, pose_z]
    body = client.createMultiBody(PUSHER_MASS, col, vis, basePosition=start)
    client.changeDynamics(body, -1, lateralFriction=friction)
    cid = client.createConstraint(
        body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], start, [0, 0, 0, 1]
    )
    client.changeConstraint(cid, start, maxForce=PUSHER_MAX_FORCE)
    return body, cid


def add_obstacle(client: BulletClient, obstacle: dict) -> int:
    """Fixed cylinder (``{"shape": "cylinder", "center", "radius", "height"}``) or box
    (``{"shape": "box", "center", "half_size", "yaw", "height"}``)."""
    shape = obstacle.get("shape")
    height = float(obstacle.get("height", 0.1))
    cx, cy = (float(v) for v in obstacle["center"])
    if shape == "cylinder":
        r = float(obstacle["radius"])
        col = client.createCollisionShape(pb.GEOM_CYLINDER, radius=r, height=height)
        vis = client.createVisualShape(pb.GEOM_CYLINDER, radius=r, length=height)
        orn = [0, 0, 0, 1]
    elif shape == "box":
        hx, hy = (float(v) for v in obstacle["half_size"])
        col = client.createCollisionShape(pb.GEOM_BOX, halfExtents=[hx, hy, height / 2])
        vis = client.createVisualShape(pb.GEOM_BOX, halfExtents=[hx, hy, height / 2])
        orn = client.getQuaternionFromEuler([0, 0, float(obstacle.get("yaw", 0.0))])
    else:
        raise ValueError(f"obstacle shape must be 'cylinder' or 'box', got {shape!r}")
    return client.createMultiBody(
        0, col, vis, basePosition=[cx, cy, height / 2], baseOrientation=orn
    )


def add_goal_marker(client: BulletClient, goal: dict) -> int:
    """Visual-only flat square on the table (no collision shape)."""
    hx, hy = (float(v) for v in goal["half_size"])
    vis = client.createVisualShape(
        pb.GEOM_BOX, halfExtents=[hx, hy, 0.0002], rgbaColor=[0.1, 0.8, 0.1, 0.5]
    )
    cx, cy = (float(v) for v in goal["center"])
    return client.createMultiBody(0, -1, vis, basePosition=[cx, cy, 0.0002])
