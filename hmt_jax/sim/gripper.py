"""The Panda hand of ``pybullet_data`` as a free-floating parallel-jaw gripper.

``hand_urdf()`` writes the hand, its two fingers and its grasp-target frame out of
``franka_panda/panda.urdf`` (meshes by absolute path) with one change: each finger travels
70 mm instead of 40 mm, a 140 mm stroke like the Robotiq 2F-140 of the lab benchmark this
follows, so that objects up to 12 cm wide (most YCB objects, nearly every ``random_urdfs``
object) can be grasped top-down; the Panda's own 80 mm would rule out the meat and
coffee cans. A fixed constraint to the world moves the hand as a free body (no arm, no IK).

``Gripper.execute`` runs one top-down grasp (``GripperConfig`` holds every number):

1. the hand appears ``approach_m`` above the grasp, rotated to its yaw, the fingers open to
   the predicted opening plus ``margin_m`` (capped at the stroke);
2. it descends along the camera axis until the finger pads' centre is ``finger_depth_m``
   below the grasp's surface point (never lower than ``floor_m`` above the table); a contact
   force on the hand above ``collision_force_n`` stops it there: **collision**;
3. the fingers close under force control (``close_force_n`` each); nothing between them
   when they stop: **empty close**;
4. it lifts ``lift_m`` and holds ``hold_s``; the grasp succeeded if an object is still in
   the fingers above the table, else **slip**.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from hmt_jax.deploy.planning import HandGeometry
from hmt_jax.sim.scenes import TIME_STEP

# The hand's collision geometry about the pad centre is hmt_jax.deploy.planning.HandGeometry's
# default (meshes/collision/*.obj): a finger reaches 26 mm outwards from its inner face, 21 mm
# across, and ends 7 mm below the pad centre; the palm spans 204 x 63 mm and its underside is
# 39 mm above the pad centre.
_HAND = HandGeometry()
STROKE_M = _HAND.stroke_m  # both fingers fully open
FINGER_TRAVEL_M = STROKE_M / 2
PAD_OFFSET_M = 0.105  # hand origin -> finger pad centre (the URDF's panda_grasptarget)
PARK = (0.0, 0.0, 1.5)  # above the camera (0.75 m): out of its view
FINGER_ACROSS_M = _HAND.finger_across_m

CAUSES = ("no grasp", "collision", "empty close", "slip")


@dataclasses.dataclass(frozen=True)
class GripperConfig:
    margin_m: float = _HAND.margin_m  # opening = predicted opening + margin, capped at the stroke
    finger_depth_m: float = _HAND.finger_depth_m  # pad centre below the grasp's surface point
    floor_m: float = _HAND.floor_m  # lowest pad centre above the table (finger ends 5 mm above)
    approach_m: float = 0.15  # start of the descent above the grasp
    speed_mps: float = 0.25  # descent and lift speed
    close_force_n: float = 40.0  # per finger
    close_s: float = 0.8  # longest close
    collision_force_n: float = 10.0  # contact force on the hand that aborts the approach
    lift_m: float = 0.25
    hold_s: float = 1.0
    held_above_m: float = 0.1  # success: the object's lowest point this high after the hold
    carry_force_n: float = 300.0  # strength of the constraint that moves the hand


def hand_geometry(config: GripperConfig) -> HandGeometry:
    """The hand as the planner sees it: its dimensions, and ``config``'s opening margin and
    descent depth (what ``Gripper.execute`` will do)."""
    return dataclasses.replace(
        _HAND, margin_m=config.margin_m, finger_depth_m=config.finger_depth_m,
        floor_m=config.floor_m,
    )  # fmt: skip


@dataclasses.dataclass
class GraspOutcome:
    success: bool
    cause: str | None  # None on success, else one of CAUSES
    lifted: list[int]  # body ids held above the table at the end
    touched: list[int]  # body ids between the fingers after the close
    opening_m: float  # commanded opening
    pad_z_m: float  # pad centre height where the descent ended (a collision: where it stopped)
    sim_s: float  # simulated time
    physics_s: float  # wall time in stepSimulation
    contact: dict | None = None  # collision: {"link", "body", "xyz"} of the strongest contact
    side_view: np.ndarray | None = None  # (H, W, 3) uint8 at the end of the lift
    frames: list = dataclasses.field(default_factory=list)  # (H, W, 3) uint8 animation


@functools.cache
def hand_urdf() -> str:
    """Path of the hand-only URDF (written once per process into a temporary folder)."""
    import pybullet_data

    src = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    tree = ET.parse(src)
    root = tree.getroot()
    keep = {"panda_hand", "panda_leftfinger", "panda_rightfinger", "panda_grasptarget"}
    for el in list(root):
        if el.tag == "link" and el.get("name") not in keep:
            root.remove(el)
        elif el.tag == "joint" and not (
            el.find("child").get("link") in keep and el.find("parent").get("link") in keep
        ):
            root.remove(el)
    for mesh in root.iter("mesh"):
        mesh.set("filename", mesh.get("filename").replace("package://", f"{src.parent}/"))
    for joint in root.iter("joint"):
        if joint.get("type") == "prismatic":
            joint.find("limit").set("upper", str(FINGER_TRAVEL_M))
            mimic = joint.find("mimic")  # pybullet ignores mimic; both fingers are driven
            if mimic is not None:
                joint.remove(mimic)
    out = Path(tempfile.mkdtemp(prefix="hmt_sim_hand_")) / "panda_hand.urdf"
    tree.write(out)
    return str(out)


def hand_orientation(yaw: float) -> list[float]:
    """Pointing down, fingers closing along the world direction at angle ``yaw`` (rad).

    Roll pi turns the hand's z (the approach) down; the fingers move along the hand's y,
    which then points at yaw - pi/2, so the hand turns by yaw + pi/2.
    """
    import pybullet as p

    return list(p.getQuaternionFromEuler([math.pi, 0.0, yaw + math.pi / 2]))


class Gripper:
    """The hand in one physics client. Call ``load()`` after every world reset."""

    def __init__(self, client: int, config: GripperConfig | None = None):
        self.client = client
        self.config = config or GripperConfig()
        self.body = self.constraint = None
        self.com_offset = 0.0
        self.fingers: tuple[int, int] = (0, 1)
        self.physics_s = 0.0
        self.steps = 0
        self.on_frame = None  # callable() -> None, called every ``frame_every`` steps
        self.frame_every = 8

    # ------------------------------------------------------------------ setup

    def load(self) -> None:
        import pybullet as p

        c = self.client
        orn = hand_orientation(0.0)
        self.body = p.loadURDF(hand_urdf(), list(PARK), orn, physicsClientId=c)
        names = {
            p.getJointInfo(self.body, j, physicsClientId=c)[1].decode(): j
            for j in range(p.getNumJoints(self.body, physicsClientId=c))
        }
        self.fingers = (names["panda_finger_joint1"], names["panda_finger_joint2"])
        for link in (-1, *range(p.getNumJoints(self.body, physicsClientId=c))):
            p.changeDynamics(self.body, link, lateralFriction=1.0, physicsClientId=c)
        # pybullet poses a base by its centre of mass: the hand's sits 4 cm up its z axis.
        self.com_offset = float(p.getDynamicsInfo(self.body, -1, physicsClientId=c)[3][2])
        self.constraint = p.createConstraint(
            self.body, -1, -1, -1, p.JOINT_FIXED, jointAxis=[0, 0, 0],
            parentFramePosition=[0, 0, 0], childFramePosition=list(PARK),
            parentFrameOrientation=[0, 0, 0, 1], childFrameOrientation=orn, physicsClientId=c,
        )  # fmt: skip
        p.changeConstraint(self.constraint, maxForce=self.config.carry_force_n, physicsClientId=c)

    def _pose(self, pad_xyz, yaw) -> tuple[list[float], list[float]]:
        """Hand (centre of mass) position and orientation that put the pad centre at
        ``pad_xyz``; the hand points straight down."""
        x, y, z = pad_xyz
        return [x, y, z + PAD_OFFSET_M - self.com_offset], hand_orientation(yaw)

    def _teleport(self, pad_xyz, yaw, opening: float) -> None:
        import pybullet as p

        c = self.client
        pos, orn = self._pose(pad_xyz, yaw)
        p.resetBasePositionAndOrientation(self.body, pos, orn, physicsClientId=c)
        p.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        p.changeConstraint(self.constraint, pos, orn, self.config.carry_force_n, physicsClientId=c)
        for j in self.fingers:
            p.resetJointState(self.body, j, opening / 2, 0.0, physicsClientId=c)
        self._drive_fingers(opening / 2, force=100.0)

    def park(self) -> None:
        self._teleport(np.array(PARK) - [0, 0, PAD_OFFSET_M], 0.0, 0.0)

    def _drive_fingers(self, target: float, force: float) -> None:
        import pybullet as p

        for j in self.fingers:
            p.setJointMotorControl2(
                self.body, j, p.POSITION_CONTROL, targetPosition=target, force=force,
                maxVelocity=0.2, physicsClientId=self.client,
            )  # fmt: skip

    # ------------------------------------------------------------------ stepping

    def _step(self, n: int = 1) -> None:
        import pybullet as p

        t = time.perf_counter()
        for _ in range(n):
            p.stepSimulation(physicsClientId=self.client)
            self.steps += 1
            if self.on_frame is not None and self.steps % self.frame_every == 0:
                self.physics_s += time.perf_counter() - t
                self.on_frame()
                t = time.perf_counter()
        self.physics_s += time.perf_counter() - t

    def _move(self, start, end, yaw, abort_force: float | None = None) -> bool:
        """Moves the pad centre from ``start`` to ``end`` at the configured speed; with
        ``abort_force``, stops where the contact force on the hand first exceeds it.
        -> True if ``end`` was reached."""
        import pybullet as p

        start, end = np.asarray(start, float), np.asarray(end, float)
        n = max(1, int(np.linalg.norm(end - start) / (self.config.speed_mps * TIME_STEP)))
        for i in range(1, n + 1):
            pos, orn = self._pose(start + (end - start) * i / n, yaw)
            p.changeConstraint(
                self.constraint, pos, orn, self.config.carry_force_n, physicsClientId=self.client
            )
            self._step()
            if abort_force is not None and self.contact_force() > abort_force:
                return False
        self._step(12)  # let the hand catch up with the constraint
        return True

    # ------------------------------------------------------------------ sensing

    def contact_force(self) -> float:
        """Sum of the normal forces on the hand and fingers from other bodies, N."""
        import pybullet as p

        pts = p.getContactPoints(bodyA=self.body, physicsClientId=self.client)
        return float(sum(pt[9] for pt in pts if pt[2] != self.body))

    def strongest_contact(self) -> dict | None:
        """The contact pushing hardest on the hand: which part, which body, where (m)."""
        import pybullet as p

        pts = [pt for pt in p.getContactPoints(bodyA=self.body, physicsClientId=self.client)]
        pts = [pt for pt in pts if pt[2] != self.body]
        if not pts:
            return None
        pt = max(pts, key=lambda q: q[9])
        link = {-1: "palm", self.fingers[0]: "finger", self.fingers[1]: "finger"}.get(pt[3], "hand")
        return {"link": link, "body": int(pt[2]), "xyz": [round(float(v), 4) for v in pt[6]]}

    def between_fingers(self) -> list[int]:
        """Bodies touched by both fingers (what a closed grasp holds)."""
        import pybullet as p

        touched = []
        for j in self.fingers:
            pts = p.getContactPoints(bodyA=self.body, linkIndexA=j, physicsClientId=self.client)
            touched.append({pt[2] for pt in pts if pt[2] != self.body})
        return sorted(touched[0] & touched[1])

    def opening(self) -> float:
        import pybullet as p

        return float(
            sum(p.getJointState(self.body, j, physicsClientId=self.client)[0] for j in self.fingers)
        )

    def pad_position(self) -> np.ndarray:
        import pybullet as p

        pos, _ = p.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        return np.array(pos) - [0, 0, PAD_OFFSET_M - self.com_offset]

    # ------------------------------------------------------------------ grasp

    def execute(
        self, surface_xyz, yaw: float, opening_m: float, objects: list[int], side_view=None
    ) -> GraspOutcome:
        """One top-down grasp at the surface point ``surface_xyz`` (3,) metres, closing
        direction ``yaw`` (rad, world z), predicted opening ``opening_m``; ``objects``: the
        body ids that count as graspable. ``side_view()`` -> image, taken after the lift."""
        import pybullet as p

        cfg, c = self.config, self.client
        self.physics_s, self.steps = 0.0, 0
        opening = float(np.clip(opening_m + cfg.margin_m, 0.0, STROKE_M))
        x, y, z = (float(v) for v in surface_xyz)
        pad_z = max(z - cfg.finger_depth_m, cfg.floor_m)
        target = np.array([x, y, pad_z])
        above = target + [0, 0, cfg.approach_m]

        reached = None  # the pad centre's height where the descent ended

        def done(success, cause, lifted=(), touched=()):
            contact = self.strongest_contact() if cause == "collision" else None
            view = side_view() if side_view is not None else None
            out = GraspOutcome(
                success=success,
                cause=cause,
                lifted=list(lifted),
                touched=list(touched),
                opening_m=opening,
                pad_z_m=float(self.pad_position()[2]) if reached is None else reached,
                sim_s=self.steps * TIME_STEP,
                physics_s=self.physics_s,
                contact=contact,
                side_view=view,
            )
            self.park()
            return out

        self._teleport(above, yaw, opening)
        self._step(1)
        if self.contact_force() > 0:  # the start pose is inside something tall
            return done(False, "collision")
        if not self._move(above, target, yaw, abort_force=cfg.collision_force_n):
            return done(False, "collision")
        reached = float(self.pad_position()[2])
        self._drive_fingers(0.0, cfg.close_force_n)
        still = 0
        for _ in range(int(cfg.close_s / TIME_STEP)):
            self._step()
            v = [p.getJointState(self.body, j, physicsClientId=c)[1] for j in self.fingers]
            still = still + 1 if max(abs(v[0]), abs(v[1])) < 1e-3 else 0
            if still >= 12:
                break
        touched = [b for b in self.between_fingers() if b in objects]
        if not touched:
            return done(False, "empty close")
        top = target + [0, 0, cfg.lift_m]
        self._move(self.pad_position(), top, yaw)
        self._step(int(cfg.hold_s / TIME_STEP))
        lifted = [
            b
            for b in self.between_fingers()
            if b in objects and p.getAABB(b, physicsClientId=c)[0][2] > cfg.held_above_m
        ]
        if not lifted:
            return done(False, "slip", touched=touched)
        return done(True, None, lifted, touched)
