"""Object sets and scenes: each scene is rebuilt from ``(scenario, seed, index)`` alone.

Object sets (``object_set``):

* ``pybullet``: the procedurally generated objects ``random_urdfs/NNN`` shipped with
  ``pybullet_data`` (convex meshes of 1-21 cm, 0.1 kg, friction 1.0), the test ids
  ``PYBULLET_TEST_IDS`` (every tenth id, 100 objects); ``pybullet-train`` is the other 900
  (``PYBULLET_TRAIN_IDS``), so a model trained on simulated scenes of those is tested on
  unseen shapes.
* a directory of ``<name>/model.urdf`` objects, e.g. ``../shared/data/ycb_objects``.

Scenarios (``SCENARIOS``: objects per scene):

* ``isolated`` (1): one object of the set per scene, upright as modelled, at a random
  position and yaw; scene ``i`` holds object ``i % len(set)`` (trial ``i // len(set)``) so
  that any prefix of the scenes covers the objects evenly.
* ``light`` / ``moderate`` / ``heavy`` (5 / 10 / 20, the paper's clutter levels): objects at
  random orientations dropped one by one over the table centre and left to settle.
* ``packed`` (5): objects upright at random yaws, placed side by side in rows 1 cm apart.
* ``pile`` (10): objects dropped together into a 20 x 20 cm box that is then removed.

An object that fails to load is skipped and counted; one that ends outside the workspace
(``WORKSPACE_HALF_M`` about the table centre, what the camera's crop sees, less a margin) is
removed and counted as lost. The table top is the plane z = 0.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

SCENARIOS = {"isolated": 1, "light": 5, "moderate": 10, "heavy": 20, "packed": 5, "pile": 10}
# Stable integer codes: a scene's random stream is keyed by its scenario's code.
SCENARIO_CODES = {name: i for i, name in enumerate(SCENARIOS)}
# Half side of the square of drop positions per clutter scenario, metres.
SPREAD_M = {"light": 0.09, "moderate": 0.11, "heavy": 0.13}

PYBULLET_TEST_IDS = tuple(range(0, 1000, 10))
PYBULLET_TRAIN_IDS = tuple(i for i in range(1000) if i % 10)
OBJECT_SETS = ("pybullet", "pybullet-train")

WORKSPACE_HALF_M = 0.2  # objects beyond |x| or |y| of this are off the table (lost)
TIME_STEP = 1.0 / 240.0  # s, pybullet's default step
TABLE_FRICTION = 1.0


@dataclasses.dataclass(frozen=True)
class ObjectSpec:
    name: str
    urdf: str  # absolute path


class ObjectLoadError(RuntimeError):
    pass


def object_set(
    objects: str = "pybullet", objects_dir: str | Path | None = None
) -> list[ObjectSpec]:
    """The objects of ``--objects NAME`` or, if given, ``--objects-dir DIR``.

    Raises FileNotFoundError for a missing directory and ValueError for one that holds no
    ``<name>/model.urdf``, naming it.
    """
    if objects_dir is not None:
        root = Path(objects_dir).expanduser()
        if not root.is_dir():
            raise FileNotFoundError(f"--objects-dir {objects_dir}: no such directory")
        specs = [
            ObjectSpec(d.name, str((d / "model.urdf").absolute()))
            for d in sorted(root.iterdir())
            if (d / "model.urdf").is_file()
        ]
        if not specs:
            raise ValueError(f"--objects-dir {objects_dir}: no <name>/model.urdf inside")
        return specs
    if objects not in OBJECT_SETS:
        raise ValueError(f"--objects {objects!r}: choose from {OBJECT_SETS} or pass --objects-dir")
    import pybullet_data

    base = Path(pybullet_data.getDataPath()) / "random_urdfs"
    ids = PYBULLET_TEST_IDS if objects == "pybullet" else PYBULLET_TRAIN_IDS
    return [ObjectSpec(f"random_{i:03d}", str(base / f"{i:03d}" / f"{i:03d}.urdf")) for i in ids]


@dataclasses.dataclass
class SceneState:
    """The objects of a scene, kept up to date while it is cleared."""

    bodies: dict[int, str]  # pybullet body id -> object name, objects still on the table
    placed: list[str]  # names of the objects on the table after settling
    skipped: list[dict]  # {"object", "reason"}: failed to load
    lost: list[str]  # fell off or was pushed out of the workspace
    settle_s: float = 0.0  # simulated time spent settling, s


def scene_rng(scenario: str, seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """The random stream ``stream`` of scene ``index``: independent of any other scene."""
    return np.random.default_rng((seed, SCENARIO_CODES[scenario], index, stream))


def reset_world(client: int) -> int:
    """Empties the world; gravity, time step and the table (a static box, top at z = 0)."""
    import pybullet as p

    p.resetSimulation(physicsClientId=client)
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    p.setTimeStep(TIME_STEP, physicsClientId=client)
    table = _box(client, (0.6, 0.6, 0.02), (0, 0, -0.02), (0.62, 0.52, 0.42, 1.0))
    p.changeDynamics(table, -1, lateralFriction=TABLE_FRICTION, physicsClientId=client)
    return table


def _box(client, half_extents, position, rgba=None) -> int:
    import pybullet as p

    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_extents, physicsClientId=client)
    vis = -1
    if rgba is not None:
        vis = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half_extents, rgbaColor=rgba, physicsClientId=client
        )
    return p.createMultiBody(0, col, vis, list(position), physicsClientId=client)


def random_quaternion(rng) -> list[float]:
    """Uniform over rotations (Shoemake), as pybullet's (x, y, z, w)."""
    u1, u2, u3 = rng.random(3)
    a, b = math.sqrt(1 - u1), math.sqrt(u1)
    return [
        a * math.sin(2 * math.pi * u2),
        a * math.cos(2 * math.pi * u2),
        b * math.sin(2 * math.pi * u3),
        b * math.cos(2 * math.pi * u3),
    ]


def load_object(client: int, spec: ObjectSpec, orientation) -> int:
    """Loads ``spec`` far above the table; raises ObjectLoadError with pybullet's reason."""
    import pybullet as p

    if not Path(spec.urdf).is_file():
        raise ObjectLoadError(f"{spec.urdf}: no such file")
    try:
        body = p.loadURDF(spec.urdf, [0, 0, 5.0], list(orientation), physicsClientId=client)
    except p.error as e:
        raise ObjectLoadError(f"{spec.urdf}: {e}") from None
    return body


def place_on(client: int, body: int, x: float, y: float, z_bottom: float, orientation) -> None:
    """Moves ``body`` so that its lowest point is at ``z_bottom`` above (x, y)."""
    import pybullet as p

    pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=client)
    lo, hi = p.getAABB(body, physicsClientId=client)
    cx, cy = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2
    new = [pos[0] + x - cx, pos[1] + y - cy, pos[2] + z_bottom - lo[2]]
    p.resetBasePositionAndOrientation(body, new, list(orientation), physicsClientId=client)


def settle(client: int, bodies, max_s: float = 3.0, min_s: float = 0.25) -> float:
    """Steps until every body is at rest (or ``max_s``); -> simulated seconds."""
    import pybullet as p

    steps, max_steps = 0, int(max_s / TIME_STEP)
    min_steps = int(min_s / TIME_STEP)
    while steps < max_steps:
        for _ in range(24):
            p.stepSimulation(physicsClientId=client)
        steps += 24
        if steps < min_steps:
            continue
        speeds = [
            max(np.abs(v).max(), 0.1 * np.abs(w).max())
            for v, w in (p.getBaseVelocity(b, physicsClientId=client) for b in bodies)
        ]
        if not speeds or max(speeds) < 5e-3:
            break
    return steps * TIME_STEP


def in_workspace(client: int, body: int) -> bool:
    import pybullet as p

    (x, y, z), _ = p.getBasePositionAndOrientation(body, physicsClientId=client)
    return abs(x) <= WORKSPACE_HALF_M and abs(y) <= WORKSPACE_HALF_M and z > -0.05


def poses(client: int, bodies) -> dict[int, np.ndarray]:
    """Each body's base position (3,) metres."""
    import pybullet as p

    return {
        b: np.asarray(p.getBasePositionAndOrientation(b, physicsClientId=client)[0]) for b in bodies
    }


def moved(client: int, before: dict[int, np.ndarray], bodies) -> float:
    """The largest displacement (m) of the bodies of ``before`` since, ``bodies`` those still
    in the scene; inf if one of ``before`` is gone (lifted or lost)."""
    if set(before) - set(bodies):
        return math.inf
    now = poses(client, before)
    return max((float(np.linalg.norm(now[b] - pos)) for b, pos in before.items()), default=0.0)


def remove_lost(client: int, state: SceneState) -> list[str]:
    """Removes objects outside the workspace; -> their names (also added to ``state.lost``)."""
    import pybullet as p

    gone = [b for b in state.bodies if not in_workspace(client, b)]
    names = []
    for b in gone:
        names.append(state.bodies.pop(b))
        p.removeBody(b, physicsClientId=client)
    state.lost.extend(names)
    return names


def scene_objects(scenario: str, objects: list[ObjectSpec], index: int, rng, count: int | None):
    """Which objects scene ``index`` holds: isolated cycles through the set; the others draw
    ``count`` without replacement (with replacement where the set is smaller)."""
    if scenario == "isolated":
        return [objects[index % len(objects)]]
    n = SCENARIOS[scenario] if count is None else count
    pick = rng.choice(len(objects), size=n, replace=n > len(objects))
    return [objects[i] for i in pick]


def build_scene(
    client: int,
    scenario: str,
    objects: list[ObjectSpec],
    seed: int,
    index: int,
    num_objects: int | None = None,
) -> SceneState:
    """Resets the world and builds scene ``index`` of ``scenario`` (deterministic)."""
    import pybullet as p

    if scenario not in SCENARIOS:
        raise ValueError(f"--scenario {scenario!r}: choose from {tuple(SCENARIOS)}")
    rng = scene_rng(scenario, seed, index)
    reset_world(client)
    chosen = scene_objects(scenario, objects, index, rng, num_objects)
    state = SceneState(bodies={}, placed=[], skipped=[], lost=[])

    def load(spec, orientation):
        try:
            body = load_object(client, spec, orientation)
        except ObjectLoadError as e:
            state.skipped.append({"object": spec.name, "reason": str(e)})
            return None
        state.bodies[body] = spec.name
        return body

    def yaw_quat():
        return p.getQuaternionFromEuler([0, 0, rng.uniform(-math.pi, math.pi)])

    settle_s = 0.0
    if scenario == "isolated":
        orn = yaw_quat()
        x, y = rng.uniform(-0.08, 0.08, size=2)
        body = load(chosen[0], orn)
        if body is not None:
            place_on(client, body, x, y, 0.002, orn)
    elif scenario in SPREAD_M:
        spread = SPREAD_M[scenario]
        for spec in chosen:
            orn = random_quaternion(rng)
            x, y = rng.uniform(-spread, spread, size=2)
            body = load(spec, orn)
            if body is None:
                continue
            place_on(client, body, x, y, _top(client, state.bodies, body, x, y) + 0.02, orn)
            settle_s += settle(client, state.bodies, max_s=1.0, min_s=0.3)
    elif scenario == "packed":
        settle_s += _pack(client, chosen, rng, load, yaw_quat)
    else:  # pile
        walls = [
            _box(client, half, pos)
            for half, pos in (
                ((0.11, 0.01, 0.15), (0, 0.11, 0.15)),
                ((0.11, 0.01, 0.15), (0, -0.11, 0.15)),
                ((0.01, 0.11, 0.15), (0.11, 0, 0.15)),
                ((0.01, 0.11, 0.15), (-0.11, 0, 0.15)),
            )
        ]
        for spec in chosen:
            orn = random_quaternion(rng)
            x, y = rng.uniform(-0.04, 0.04, size=2)
            body = load(spec, orn)
            if body is not None:
                place_on(client, body, x, y, _top(client, state.bodies, body, x, y) + 0.01, orn)
        settle_s += settle(client, state.bodies, max_s=3.0)
        for w in walls:
            p.removeBody(w, physicsClientId=client)
    settle_s += settle(client, state.bodies, max_s=3.0)
    remove_lost(client, state)
    state.placed = list(state.bodies.values())
    state.settle_s = settle_s
    return state


def _top(client, bodies, body, x: float, y: float) -> float:
    """Highest point (0: the table), metres, of the bodies already placed whose bounding box
    overlaps ``body``'s footprint centred at (x, y): where it can be dropped from without
    starting inside one of them, and from no higher."""
    import pybullet as p

    lo, hi = p.getAABB(body, physicsClientId=client)
    hx, hy = (hi[0] - lo[0]) / 2, (hi[1] - lo[1]) / 2
    top = 0.0
    for b in bodies:
        if b == body:
            continue
        blo, bhi = p.getAABB(b, physicsClientId=client)
        if blo[0] < x + hx and bhi[0] > x - hx and blo[1] < y + hy and bhi[1] > y - hy:
            top = max(top, bhi[2])
    return top


def _pack(client, chosen, rng, load, yaw_quat) -> float:
    """Upright objects in rows 1 cm apart, the whole block centred on the table."""
    import pybullet as p

    gap, row_limit = 0.01, 0.3
    items = []
    for spec in chosen:
        orn = yaw_quat()
        body = load(spec, orn)
        if body is None:
            continue
        lo, hi = p.getAABB(body, physicsClientId=client)
        items.append((body, orn, hi[0] - lo[0], hi[1] - lo[1]))
    rows, row, width = [], [], 0.0
    for item in items:
        if row and width + item[2] > row_limit:
            rows.append(row)
            row, width = [], 0.0
        row.append(item)
        width += item[2] + gap
    if row:
        rows.append(row)
    depths = [max(it[3] for it in r) for r in rows]
    y = (sum(depths) + gap * (len(rows) - 1)) / 2
    for r, depth in zip(rows, depths, strict=True):
        x = -(sum(it[2] for it in r) + gap * (len(r) - 1)) / 2
        for body, orn, dx, _ in r:
            place_on(client, body, x + dx / 2, y - depth / 2, 0.002, orn)
            x += dx + gap
        y -= depth + gap
    return 0.0
