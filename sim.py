"""sim.py: the paper's benchmark in miniature (Section IV-A, CALVIN), the bottom layer (it imports no project file): the
PyBullet Franka scene, tasks, oracle, chains, the scripted expert, the one subtask loop, demonstrations, atomic_write.

    python train.py --stage dtm --scenes=A,B,C --data=data/demos_abc.npz   # collects the expert's demonstrations
    python evaluate.py --policy expert --chains 20   # the expert's CALVIN table
    python sim.py [docs/scenes.png]                  # scenes A, B, C, D side by side from the static camera

World frame: the robot base at the origin on the table top (z = 0), x away from the robot, y to its left. The static
camera faces the robot, so "left" and "right" in task names are as its image shows them (as CALVIN's): left is -y.
"""
import collections
import concurrent.futures
import dataclasses
import functools
import math
import multiprocessing
import os
import pathlib
import tempfile
import time
import zipfile
import zlib

import numpy as np
import pybullet as p
import pybullet_data

# 1. constants -------------------------------------------------------------------------------------------
PHYSICS_HZ, CONTROL_HZ = 240, 20    # PyBullet's default time step, CALVIN's control rate
SUBSTEPS = PHYSICS_HZ // CONTROL_HZ  # 12 physics steps per action
POS_STEP_M, ROT_STEP_RAD = 0.02, 0.05  # action units: xyz in metres, Euler in radians (CALVIN's relative actions)
ARM_FORCE_N, ARM_POSITION_GAIN = 240.0, 0.3  # a force above the URDF's efforts: the wrist sags under gravity otherwise
FINGER_OPEN_M, FINGER_FORCE_N = 0.04, 20.0   # per finger: 0.08 m between the fingers when open (Panda)
WORKSPACE_LOW = np.array([0.15, -0.45, 0.01])    # grasp-point targets are clamped into this box (m):
WORKSPACE_HIGH = np.array([0.80, 0.45, 0.40])    # the fingertips, 9 mm below, stay off the table
SCENES = ("A", "B", "C", "D")
EVAL_SEED_OFFSET = 1_000_000        # evaluation chain i uses seed EVAL_SEED_OFFSET + i
VALIDATION_SEED_OFFSET = 800_000    # validation chain i (the chains settings are chosen on) uses seed 800,000 + i
FORMAT_VERSION = 5                  # of the demonstration file; bump when its keys or the expert change
DEMO_KEYS = ("format_version", "image_size", "gripper_size", "task_names", "rgb_static", "rgb_gripper", "state", "action",
             "ee_xyz", "seg_start", "seg_end", "seg_task", "seg_instruction", "seg_scene", "seg_chain", "intrinsics", "extrinsics")
STEP_BUDGET = 160                   # control steps per subtask in evaluation: ~2x the expert's longest
FOLLOW_THROUGH = 5                  # steps a demonstration goes on past the oracle's success, as the expert's motion does
DEMO_TASKS = 6                      # subtasks a demonstration chain plays: an evaluation chain's 5, then the category left out
# Geometry (m): the blocks. The fixtures' shapes, joints and travels are the table FIXTURES (section 3).
BLOCK_HALF = 0.025                  # 5 cm cubes: fit the 8 cm gripper opening at any yaw
BLOCK_ROWS_X = (0.37, 0.47, 0.57)   # blocks stand in three rows so a push along y never hits another block
BLOCK_Y_RANGE = 0.07                # |y| of a block's sampled position
BLOCK_YAW_RAD = math.radians(15)    # small yaw range: the gripper grasps without turning
BUTTON_TRIGGER = 0.009              # the LED toggles when the button goes deeper than this
# Oracle thresholds (m), CALVIN-like (CALVIN: 0.12 m on its drawer, 0.15 m on its slider, a lift of 0.05 m).
DRAWER_SUCCESS, SLIDER_SUCCESS, PUSH_SUCCESS, LIFT_SUCCESS = 0.08, 0.15, 0.06, 0.05
SCENE_LAYOUTS = {  # scenes differ as CALVIN's do: the table's colour, where the fixtures stand (each base's xy)
    "A": dict(table=(0.78, 0.64, 0.47, 1), drawer=(0.54, -0.40), slider=(0.80, 0.00), button=(0.38, 0.37), switch=(0.60, 0.37)),
    "B": dict(table=(0.55, 0.42, 0.30, 1), drawer=(0.54, 0.40), slider=(0.80, 0.00), button=(0.38, -0.37), switch=(0.60, -0.37)),
    "C": dict(table=(0.70, 0.70, 0.72, 1), drawer=(0.50, -0.40), slider=(0.80, 0.06), button=(0.60, 0.37), switch=(0.38, 0.37)),
    "D": dict(table=(0.42, 0.45, 0.52, 1), drawer=(0.50, 0.40), slider=(0.80, -0.06), button=(0.60, -0.37), switch=(0.38, -0.37)),
}
BLOCK_COLOURS = {"red": (0.85, 0.15, 0.15, 1), "blue": (0.15, 0.3, 0.85, 1), "pink": (0.95, 0.5, 0.75, 1)}
WOOD, GREY, DARK, WHITE = (0.55, 0.38, 0.22, 1), (0.6, 0.6, 0.62, 1), (0.2, 0.2, 0.22, 1), (0.92, 0.92, 0.92, 1)


class FileError(ValueError):
    """A missing, corrupt, stale or foreign data or checkpoint file: the tools print its message without a traceback."""


def atomic_write(path, write):
    """Write `path` atomically: write(tmp) fills a file beside it with its extension (savefig, np.savez read it)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{os.getpid()}{ext}"
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        pathlib.Path(tmp).unlink(missing_ok=True)
    return path


# 2. tasks and chains (CALVIN's symbolic conditions and effects) ------------------------------------------
# A task: name, category (led: the button, lightbulb: the switch), >= 3 phrasings (a-z and spaces), condition, effect.
Task = collections.namedtuple("Task", ["name", "category", "instructions", "condition", "effect"])


def _make_tasks():
    tasks = [
        Task("open_drawer", "drawer", ("open the drawer", "pull the drawer open", "pull the handle of the drawer"),
             {"drawer": "closed"}, {"drawer": "open"}),
        Task("close_drawer", "drawer", ("close the drawer", "push the drawer shut", "push the handle of the drawer in"),
             {"drawer": "open"}, {"drawer": "closed"}),
        Task("move_slider_left", "slider", ("move the sliding door to the left", "slide the door left", "push the slider to the left"),
             {"slider": "right"}, {"slider": "left"}),
        Task("move_slider_right", "slider", ("move the sliding door to the right", "slide the door right", "push the slider to the right"),
             {"slider": "left"}, {"slider": "right"}),
        Task("turn_on_led", "led", ("turn on the led", "press the button to turn the led on", "switch on the green light"),
             {"led": 0}, {"led": 1}),
        Task("turn_off_led", "led", ("turn off the led", "press the button to turn the led off", "switch off the green light"),
             {"led": 1}, {"led": 0}),
        Task("turn_on_lightbulb", "lightbulb", ("turn on the light bulb", "push the switch to light the bulb", "switch the yellow lamp on"),
             {"lightbulb": 0}, {"lightbulb": 1}),
        Task("turn_off_lightbulb", "lightbulb", ("turn off the light bulb", "pull the switch to turn the bulb off", "switch the yellow lamp off"),
             {"lightbulb": 1}, {"lightbulb": 0})]
    for c in BLOCK_COLOURS:
        for side in ("left", "right"):
            tasks.append(Task(f"push_{c}_block_{side}", "push",
                              (f"push the {c} block to the {side}", f"slide the {c} block {side}", f"nudge the {c} block towards the {side}"),
                              {f"{c}_block": "table"}, {}))
        tasks.append(Task(f"lift_{c}_block_table", "lift", (f"lift the {c} block", f"pick up the {c} block",
                          f"grasp the {c} block and lift it"), {f"{c}_block": "table"}, {f"{c}_block": "lifted"}))
    return {t.name: t for t in tasks}


TASKS = _make_tasks()
TASK_NAMES = sorted(TASKS)
CATEGORIES = sorted({t.category for t in TASKS.values()})
Chain = collections.namedtuple("Chain", ["initial_state", "tasks"])  # a symbolic state (dict), 5 task names (list)


def apply_effect(sym, task):
    """The state after `task`, lifted blocks back on the table: the expert puts them down (CALVIN has a place task)."""
    return {k: ("table" if v == "lifted" else v) for k, v in sym.items()} | TASKS[task].effect


def sample_chain(seed, n_tasks=5):
    """A random symbolic initial state, then n_tasks (CALVIN: 5; demonstrations: all 6) tasks of distinct categories whose
    preconditions hold in sequence (get_sequences); drawing the category first makes each as frequent (CALVIN's: blocks)."""
    rng = np.random.default_rng(seed)
    sym = {"drawer": str(rng.choice(["open", "closed"])), "slider": str(rng.choice(["left", "right"])),
           "led": int(rng.integers(2)), "lightbulb": int(rng.integers(2)),
           **{f"{c}_block": "table" for c in BLOCK_COLOURS},
           "block_rows": tuple(str(c) for c in rng.permutation(list(BLOCK_COLOURS)))}  # front row to back
    initial, names, unused = dict(sym), [], list(CATEGORIES)
    for _ in range(n_tasks):
        category = unused.pop(int(rng.integers(len(unused))))
        valid = [n for n in TASK_NAMES if TASKS[n].category == category and all(sym[k] == v for k, v in TASKS[n].condition.items())]
        names.append(valid[int(rng.integers(len(valid)))])
        sym = apply_effect(sym, names[-1])
    return Chain(initial, names)


def instruction_for(task, rng):
    """A random phrasing of `task`; rng is a numpy Generator."""
    return TASKS[task].instructions[int(rng.integers(len(TASKS[task].instructions)))]


def task_success(name, start, now):
    """The oracle: did task `name` happen between the scene states `start` and `now` (from env.scene_state())?"""
    if name.endswith("_drawer") or name.startswith("move_slider"):  # the joint moved far enough up or down
        key, threshold = ("drawer", DRAWER_SUCCESS) if name.endswith("_drawer") else ("slider", SLIDER_SUCCESS)
        d = now[key] - start[key]
        return d > threshold if name in ("open_drawer", "move_slider_left") else d < -threshold
    if name.startswith("turn_"):  # turn_on_led, turn_off_lightbulb, ...: the state key is the last word
        key, want = name.split("_")[-1], 1 if name.startswith("turn_on") else 0
        return start[key] != want and now[key] == want
    colour = name.split("_")[1]
    b0, b1 = start["blocks"][colour], now["blocks"][colour]
    dx, dy, dz = np.subtract(b1["pos"], b0["pos"])
    if name.startswith("lift"):
        return dz > LIFT_SUCCESS and b1["grasped"]
    on_table = abs(dz) < 0.01 and not b1["grasped"]
    return on_table and (dy < -PUSH_SUCCESS if name.endswith("left") else dy > PUSH_SUCCESS)


# 3. the scene -------------------------------------------------------------------------------------------
def _boxes(client, parts):
    """One compound shape from (half_extents, centre, rgba) boxes; returns (collision id, visual id)."""
    half, centre, rgba = map(list, zip(*parts))
    kinds = [p.GEOM_BOX] * len(parts)
    col = p.createCollisionShapeArray(kinds, halfExtents=half, collisionFramePositions=centre, physicsClientId=client)
    vis = p.createVisualShapeArray(kinds, halfExtents=half, visualFramePositions=centre, rgbaColors=rgba, physicsClientId=client)
    return col, vis


@dataclasses.dataclass(frozen=True, kw_only=True)
class Fixture:
    """A static base and one prismatic link at joint position q (m) in 0..travel, as CALVIN's drawer, door, button and
    switch. Parts are (half extents, centre, rgba) boxes (m) from the base's xy in SCENE_LAYOUTS or from the joint."""
    base: list            # the static parts
    link: list = ()       # the moving parts but the handle, built before it
    handle: tuple         # the moving part the expert pushes
    origin: tuple = (0, 0, 0)  # the joint, from the base (m)
    axis: tuple           # the way the link moves as q grows, in the world too: no fixture turns
    travel: float         # the upper joint limit (m)
    motor: float          # N: joint friction, a weak velocity motor towards 0 (the button: its spring, a position motor)
    mass: float = 0.3     # of the link (kg)


FIXTURES = {  # built in this order
    "drawer": Fixture(base=[((0.08, 0.09, 0.05), (0, 0, 0.05), GREY)],                      # the cabinet
                      link=[((0.08, 0.08, 0.035), (-0.01, 0, 0.045), WOOD),                   # the drawer, 1 cm proud of it
                            ((0.0275, 0.006, 0.006), (-0.09 - 0.0275, -0.045, 0.065), DARK),  # two 5.5 cm posts on its front
                            ((0.0275, 0.006, 0.006), (-0.09 - 0.0275, 0.045, 0.065), DARK)],
                      handle=((0.0075, 0.06, 0.0075), (-0.08 - 0.01 - 0.055 - 0.0075, 0, 0.065), DARK),  # the 1.5 cm bar on them
                      axis=(-1, 0, 0), travel=0.12, motor=3.0),                               # opens towards the robot
    "slider": Fixture(base=[((0.03, 0.22, 0.055), (0, 0, 0.055), GREY)],                    # the cabinet
                      link=[((0.01, 0.10, 0.045), (-0.03 - 0.002 - 0.01, 0, 0.055), WOOD)],  # the 2 cm door, 2 mm before it
                      handle=((0.03, 0.01, 0.015), (-0.03 - 0.002 - 0.01 - 0.01 - 0.03, 0, 0.06), DARK),  # a post, 6 cm out
                      origin=(0, 0.10, 0), axis=(0, -1, 0), travel=0.20, motor=3.0),          # q = 0: right; opens to the left
    "button": Fixture(base=[((0.04, 0.04, 0.015), (0, 0, 0.015), GREY)], handle=((0.02, 0.02, 0.01), (0, 0, 0.04), (0.1, 0.6, 0.1, 1)),
                      axis=(0, 0, -1), travel=0.015, motor=3.0, mass=0.05),                   # pressed down
    "switch": Fixture(base=[((0.05, 0.025, 0.01), (0, 0, 0.01), GREY)], handle=((0.012, 0.015, 0.025), (-0.03, 0, 0.045), (0.9, 0.8, 0.2, 1)),
                      axis=(1, 0, 0), travel=0.06, motor=1.0, mass=0.05),                     # the knob slides away from the robot
}


def build_fixtures(client, layout):
    """The FIXTURES at their xy in `layout`, the LED beside the button, the bulb beside the switch. Returns {name: body id}."""
    ids = {}
    for name, f in FIXTURES.items():
        (bcol, bvis), (lcol, lvis) = _boxes(client, f.base), _boxes(client, [*f.link, f.handle])
        ids[name] = p.createMultiBody(
            0, bcol, bvis, basePosition=[*layout[name], 0.0], linkMasses=[f.mass], linkCollisionShapeIndices=[lcol],
            linkVisualShapeIndices=[lvis], linkPositions=[f.origin], linkOrientations=[[0, 0, 0, 1]],
            linkInertialFramePositions=[[0, 0, 0]], linkInertialFrameOrientations=[[0, 0, 0, 1]], linkParentIndices=[0],
            linkJointTypes=[p.JOINT_PRISMATIC], linkJointAxis=[f.axis], physicsClientId=client)
    for name, f in FIXTURES.items():  # limits once all are built: set between builds, they change PyBullet's results
        p.changeDynamics(ids[name], 0, jointLowerLimit=0.0, jointUpperLimit=f.travel, physicsClientId=client)
        mode = p.POSITION_CONTROL if name == "button" else p.VELOCITY_CONTROL  # the button's motor is its spring
        p.setJointMotorControl2(ids[name], 0, mode, targetPosition=0, targetVelocity=0, force=f.motor, physicsClientId=client)
    (bx, by), (sx, sy) = layout["button"], layout["switch"]  # LED and bulb: visual only, nothing bumps into them
    bulb_x, bulb_y = sx + 0.02, sy + np.sign(sy) * 0.07  # on a post beside the switch, on the table's outer side
    for name, xyz, radius in (("led", (bx + 0.07, by, 0.02), 0.018), ("bulb", (bulb_x, bulb_y, 0.12), 0.03)):
        vis = p.createVisualShape(p.GEOM_SPHERE, radius=radius, physicsClientId=client)
        ids[name] = p.createMultiBody(0, -1, vis, basePosition=xyz, physicsClientId=client)
    post = p.createVisualShape(p.GEOM_CYLINDER, radius=0.006, length=0.09, rgbaColor=GREY, physicsClientId=client)
    p.createMultiBody(0, -1, post, basePosition=(bulb_x, bulb_y, 0.045), physicsClientId=client)
    return ids


@dataclasses.dataclass
class Camera:
    """A pinhole camera (by default the static one): intrinsics (3x3), extrinsics (4x4 world -> camera, OpenCV axes: x
    right, y down, z ahead); point (u, v) is drawn in rgb[int(v), int(u)]. GRIPPER_CAMERA rides on render's `pose`."""
    image_size: int
    eye: tuple = (1.00, 0.0, 1.20)
    target: tuple = (0.50, 0.0, 0.0)
    up: tuple = (-1.0, 0.0, 0.0)
    fov_deg: float = 45.0  # vertical field of view
    near: float = 0.05  # near clipping plane (m)

    def __post_init__(self):
        self.view = p.computeViewMatrix(self.eye, self.target, self.up)
        self.proj = p.computeProjectionMatrixFOV(self.fov_deg, 1.0, self.near, 5.0)
        gl_view = np.array(self.view).reshape(4, 4).T                     # PyBullet's matrices are column-major
        self.extrinsics = np.diag([1.0, -1.0, -1.0, 1.0]) @ gl_view       # OpenGL camera (y up, -z ahead) -> OpenCV
        f = self.image_size / (2 * math.tan(math.radians(self.fov_deg) / 2))  # the fov is vertical
        # TinyRenderer centres pixels at (col, row + 1) of the centred pinhole (measured): shift c by half a pixel.
        self.intrinsics = np.array([[f, 0, self.image_size / 2 + 0.5], [0, f, self.image_size / 2 - 0.5], [0, 0, 1.0]])

    def render(self, client, background, segmentation=False, pose=None):
        """(H, W, 3) uint8 rgb, `background` (rgb 0..1) where nothing is drawn; with `segmentation` also the (H, W)
        body-id mask. pose: None (the camera as built), or (xyz, quaternion) of the frame eye, target and up are in."""
        view = self.view
        if pose is not None:
            eye, target = (p.multiplyTransforms(*pose, v, [0, 0, 0, 1])[0] for v in (self.eye, self.target))
            view = p.computeViewMatrix(eye, target, p.multiplyTransforms([0, 0, 0], pose[1], self.up, [0, 0, 0, 1])[0])
        flags, size = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK, (self.image_size, self.image_size)
        _, _, rgb, depth, seg = p.getCameraImage(*size, view, self.proj, renderer=p.ER_TINY_RENDERER,
                                                 flags=flags, physicsClientId=client)
        rgb = np.array(np.reshape(rgb, (*size, 4))[:, :, :3], np.uint8)
        rgb[np.reshape(depth, size) >= 1.0] = np.round(np.multiply(background[:3], 255))  # the far plane: empty
        return (rgb, np.reshape(seg, size)) if segmentation else rgb


# 4. the environment -------------------------------------------------------------------------------------
ARM_JOINTS, FINGER_JOINTS = list(range(7)), [9, 10]  # the Panda URDF's joint indices
GRASP_LINK = 11                                     # panda_grasptarget: between the finger pads
Q_DOWN = p.getQuaternionFromEuler([math.pi, 0, 0])  # gripper pointing down, fingers closing along y
HOME_XYZ, HOME_Q = (0.30, 0.0, 0.18), [0.0, -0.2, 0.0, -2.3, 0.0, 2.1, math.pi / 4]  # grasp point (m), arm joints (rad)
# The hand camera (CALVIN's rgb_gripper), grasp point's frame (z along the fingers, y across): tips low, grasp centred.
GRIPPER_CAMERA = dict(eye=(0.08, 0.0, -0.06), target=(0.0, 0.0, 0.03), up=(1.0, 0.0, 0.0), fov_deg=70.0, near=0.01)


class TabletopEnv:
    """Gymnasium-style env. obs (CALVIN's names): "rgb_static" (H, W, 3) uint8, the static camera (H = W = image_size);
    "rgb_gripper" (G, G, 3) uint8, the hand's (G = gripper_size); "state" (7,) float32: grasp-point xyz (m), Euler xyz
    (rad) from pointing down (0 at rest, off the +-pi wrap), opening (m, 0..0.08). action (7,), clipped to [-1, 1]:
    relative xyz (x 0.02 m), Euler (x 0.05 rad), gripper > 0 opens (CALVIN's sign). reward 0: the oracle judges."""

    def __init__(self, scene="A", image_size=64, gripper_size=32):
        if scene not in SCENES:
            raise ValueError(f"unknown scene {scene!r}; expected one of {SCENES}")
        self.scene, self.image_size, self.gripper_size, self.layout = scene, image_size, gripper_size, SCENE_LAYOUTS[scene]
        self.client = p.connect(p.DIRECT)
        self.camera, self.gripper_camera = Camera(image_size), Camera(gripper_size, **GRIPPER_CAMERA)
        root = os.path.join(pybullet_data.getDataPath(), "franka_panda")
        self.urdf = os.path.join(tempfile.gettempdir(), f"dtp_panda_low_poly_{zlib.crc32(root.encode()):08x}.urdf")
        if not os.path.exists(self.urdf):  # written once: collision meshes as visuals, ~100k triangles fewer to draw
            text = pathlib.Path(root, "panda.urdf").read_text().replace("meshes/visual/", "meshes/collision/")
            text = text.replace("package://", f"{root}/")
            atomic_write(self.urdf, lambda tmp: pathlib.Path(tmp).write_text(text))

    def close(self):
        p.disconnect(self.client)

    def reset(self, seed=None, options=None):
        """Rebuild the scene (resetSimulation: in-place resets carry contact history, breaking determinism)
        in the symbolic state options["initial_state"] (default: sample_chain(seed)'s), blocks jittered by seed."""
        rng = np.random.default_rng(seed)
        sym = dict((options or {}).get("initial_state") or sample_chain(int(rng.integers(2**31))).initial_state)
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setTimeStep(1.0 / PHYSICS_HZ, physicsClientId=c)
        # The table is invisible (else its collision box is drawn; TinyRenderer pays per pixel): render() paints it.
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.8, 1.0, 0.02], physicsClientId=c)
        self.table = p.createMultiBody(0, col, -1, [0.4, 0, -0.02], physicsClientId=c)
        p.changeVisualShape(self.table, -1, rgbaColor=[0, 0, 0, 0], physicsClientId=c)
        p.changeDynamics(self.table, -1, lateralFriction=0.4, physicsClientId=c)  # low: a pushed cube slides, not tips
        self.robot = p.loadURDF(self.urdf, useFixedBase=True, physicsClientId=c)
        for j, q in zip(ARM_JOINTS + FINGER_JOINTS, HOME_Q + [FINGER_OPEN_M] * 2):
            p.resetJointState(self.robot, j, q, physicsClientId=c)
        for link in range(-1, 12):  # a white arm, a dark hand and fingers
            p.changeVisualShape(self.robot, link, rgbaColor=DARK if link in (8, 9, 10) else WHITE, physicsClientId=c)
        gear = p.createConstraint(self.robot, 9, self.robot, 10, p.JOINT_GEAR, [1, 0, 0], [0, 0, 0], [0, 0, 0],
                                  physicsClientId=c)  # fingers geared (PyBullet's panda demo): symmetric, firm grasps
        p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=c)
        for j in FINGER_JOINTS:  # friction multiplies across a contact: 1.5 x 1.0 holds a cube
            p.changeDynamics(self.robot, j, lateralFriction=1.5, frictionAnchor=True, physicsClientId=c)
        self.fixtures = build_fixtures(c, self.layout)
        # Bodies that rest on or hang above the table never need contacts with it, which saves physics time.
        p.setCollisionFilterPair(self.robot, self.table, -1, -1, 0, physicsClientId=c)
        for name in FIXTURES:
            p.setCollisionFilterPair(self.fixtures[name], self.table, 0, -1, 0, physicsClientId=c)
        for name, at_travel in (("drawer", sym["drawer"] == "open"), ("slider", sym["slider"] == "left"), ("switch", sym["lightbulb"])):
            p.resetJointState(self.fixtures[name], 0, FIXTURES[name].travel if at_travel else 0.0, physicsClientId=c)
        self.led, self.button_down, self.shown = int(sym["led"]), False, {}
        self._update_lights()
        self.blocks, half = {}, [BLOCK_HALF] * 3
        for colour, row_x in zip(sym["block_rows"], BLOCK_ROWS_X):
            xyz = [row_x + rng.uniform(-0.01, 0.01), rng.uniform(-BLOCK_Y_RANGE, BLOCK_Y_RANGE), BLOCK_HALF]
            quat = p.getQuaternionFromEuler([0, 0, rng.uniform(-BLOCK_YAW_RAD, BLOCK_YAW_RAD)])
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=BLOCK_COLOURS[colour], physicsClientId=c)
            self.blocks[colour] = p.createMultiBody(0.1, col, vis, xyz, quat, physicsClientId=c)
            p.changeDynamics(self.blocks[colour], -1, lateralFriction=1.0, physicsClientId=c)
        self.gripper_cmd = 1.0
        # Start at rest where the IK puts HOME_XYZ: from HOME_Q itself (the IK's seed) the first action jumps 12 cm.
        home = self._ik(np.array(HOME_XYZ), Q_DOWN)
        for j, q in zip(ARM_JOINTS, home):
            p.resetJointState(self.robot, j, q, physicsClientId=c)
        self._hold_arm(home)
        for _ in range(SUBSTEPS):
            p.stepSimulation(physicsClientId=c)
        return self._obs(), {"initial_state": sym}

    def _ik(self, xyz, quat):
        return p.calculateInverseKinematics(self.robot, GRASP_LINK, xyz.tolist(), quat, jointDamping=[0.01] * 9,
                                            physicsClientId=self.client)[:7]

    def _hold_arm(self, q):
        p.setJointMotorControlArray(self.robot, ARM_JOINTS, p.POSITION_CONTROL, targetPositions=q,
                                    forces=[ARM_FORCE_N] * 7, positionGains=[ARM_POSITION_GAIN] * 7,
                                    physicsClientId=self.client)
        finger = FINGER_OPEN_M if self.gripper_cmd > 0 else 0.0
        p.setJointMotorControlArray(self.robot, FINGER_JOINTS, p.POSITION_CONTROL, targetPositions=[finger] * 2,
                                    forces=[FINGER_FORCE_N] * 2, physicsClientId=self.client)

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 7 finite numbers, shape (7,); got shape {a.shape}: {a}")
        a = np.clip(a, -1.0, 1.0)
        xyz, euler = self.grasp_pose()  # relative actions are added to the measured pose, as in CALVIN
        target = np.clip(xyz + a[:3] * POS_STEP_M, WORKSPACE_LOW, WORKSPACE_HIGH)
        turn = p.getQuaternionFromEuler(euler + a[3:6] * ROT_STEP_RAD)
        quat = p.multiplyTransforms([0, 0, 0], Q_DOWN, [0, 0, 0], turn)[1]  # the turn is from pointing down
        self.gripper_cmd = a[6]
        self._hold_arm(self._ik(target, quat))
        for _ in range(SUBSTEPS):
            p.stepSimulation(physicsClientId=self.client)
        self._update_lights()
        return self._obs(), 0.0, False, False, {}

    def _update_lights(self):
        """A press of the button toggles the LED (once: it must rise between); the bulb is lit past half travel."""
        depth = p.getJointState(self.fixtures["button"], 0, physicsClientId=self.client)[0]
        if depth > BUTTON_TRIGGER and not self.button_down:
            self.led = 1 - self.led
        self.button_down = depth > BUTTON_TRIGGER / 2 if self.button_down else depth > BUTTON_TRIGGER
        self.bulb = int(p.getJointState(self.fixtures["switch"], 0, physicsClientId=self.client)[0] > FIXTURES["switch"].travel / 2)
        for name, on, rgba in (("led", self.led, (0.1, 1.0, 0.1, 1)), ("bulb", self.bulb, (1.0, 0.95, 0.3, 1))):
            if self.shown.get(name) != on:  # recolour only on a change
                p.changeVisualShape(self.fixtures[name], -1, rgbaColor=rgba if on else DARK, physicsClientId=self.client)
                self.shown[name] = on

    def grasp_pose(self):
        """(3,) world xyz of the grasp point (between the finger pads), (3,) its Euler angles from pointing down."""
        s = p.getLinkState(self.robot, GRASP_LINK, physicsClientId=self.client)
        rel = p.multiplyTransforms([0, 0, 0], p.invertTransform([0, 0, 0], Q_DOWN)[1], [0, 0, 0], s[5])[1]
        return np.array(s[4]), np.array(p.getEulerFromQuaternion(rel))

    def _obs(self):
        xyz, euler = self.grasp_pose()
        opening = sum(p.getJointState(self.robot, j, physicsClientId=self.client)[0] for j in FINGER_JOINTS)
        state = np.concatenate([xyz, euler, [opening]]).astype(np.float32)
        return {"rgb_static": self.render(), "rgb_gripper": self.render_gripper(), "state": state}

    def render(self):
        return self.camera.render(self.client, self.layout["table"])

    def render_gripper(self, segmentation=False):
        pose = p.getLinkState(self.robot, GRASP_LINK, physicsClientId=self.client)[4:6]
        return self.gripper_camera.render(self.client, self.layout["table"], segmentation, pose)

    def held_block(self):
        """The colour of the block touching both fingers, or None."""
        for colour, body in self.blocks.items():
            if all(p.getContactPoints(self.robot, body, j, -1, physicsClientId=self.client) for j in FINGER_JOINTS):
                return colour
        return None

    def scene_state(self):
        """A snapshot for the oracle: fixture joint positions (m), led / lightbulb (0/1), block poses."""
        joints = {name: p.getJointState(self.fixtures[name], 0, physicsClientId=self.client)[0] for name in FIXTURES}
        held, blocks = self.held_block(), {}
        for colour, body in self.blocks.items():
            pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            blocks[colour] = {"pos": list(pos), "quat": list(quat), "grasped": held == colour}
        return joints | {"led": self.led, "lightbulb": self.bulb, "blocks": blocks}


# 5. the scripted expert ---------------------------------------------------------------------------------
TRAVEL_Z = 0.14          # the grasp point travels at this height between fixtures (m)
EXPERT_SPEED = 0.7       # action units per step: 1.4 cm per step, 28 cm/s, in straight lines
WAYPOINT_M = 0.004       # the expert counts a waypoint as reached within this distance
GRASP_HOLD = 2           # steps held after a grasp or release: fingers settle in one; a longer pause is unobservable
OPEN, CLOSE = 1.0, -1.0
# Where the grasp point, between the closed fingers, goes (m).
FINGER_HALF_X, FINGER_HALF_Y = 0.0135, 0.025  # closed fingers' half extents in x, y (y's AABB, 0.030, is ~4 mm over)
FINGER_TIP_BELOW = 0.009 # fingertips sit this far below the grasp point (measured on the button)
PUSH_GAP, STOP_SHORT = 0.015, 0.005  # a handle is pushed from this far off it to this far short of its joint's limit
HOOK_BEHIND, BAR_BELOW = 0.0275, 0.005  # the drawer's bar: opened from behind it, halfway along the posts; met below its centre
POST_IN, POST_UP = 0.01, 0.005  # and the door's post this far from its centre towards its tip, and above it
KNOB_Z = 0.05            # and the switch's knob at this height, 5 mm above its centre
HOVER, PRESS, RELEASE = 0.01, 0.014, 0.03  # fingertips above, into (past BUTTON_TRIGGER) and above the button's top
PRESS_HOLD = 4           # steps the button is held in
GRASP_Z, LIFT_Z = BLOCK_HALF + 0.003, 0.13  # a lift closes the fingers 3 mm above the cube's centre, then rises to 13 cm
PUT_DOWN_Z = BLOCK_HALF + 0.004  # a lifted cube is let go from here: ~1 mm above the table
BLOCK_GAP, PUSH_Z = 0.012, 0.022  # a push starts with the fingers 12 mm from the cube, fingertips 13 mm up: it must not tip
BLOCK_REACH = BLOCK_HALF * (math.cos(BLOCK_YAW_RAD) + math.sin(BLOCK_YAW_RAD))  # a yawed cube's half extent
PUSH_DISTANCE = 0.09     # how far the expert pushes a block (success at PUSH_SUCCESS)


class Expert:
    """IK + position control through env.step, the actions a policy gives. At each subtask it plans waypoints from the
    scene state: (put down a lifted block,) rise, travel at TRAVEL_Z, descend, act; in straight lines, pointing down."""

    def __init__(self, env):
        self.env = env

    def reset(self, task, instruction=None):
        self.task = TASKS[task]
        self.grip = OPEN if self.task.name.startswith("lift") else CLOSE  # a lift descends with open fingers
        # plan: [(xyz, gripper, hold steps)]: put down a block lifted last subtask (fingers open), rise to TRAVEL_Z
        e, held = self.env.grasp_pose()[0], self.env.held_block() is not None
        down = np.array([e[0], e[1], PUT_DOWN_Z])
        self.plan = [(down, CLOSE, 0), (down, OPEN, GRASP_HOLD)] if held else []
        self.plan.append((np.array([e[0], e[1], TRAVEL_Z]), OPEN if held else self.grip, 0))
        self.looked, self.i, self.waited = False, 0, 0  # the task's own waypoints are planned once the gripper is clear

    def act(self, obs):
        xyz, euler = self.env.grasp_pose()
        target, grip, hold = self.plan[self.i]
        if np.linalg.norm(target - xyz) < WAYPOINT_M and self.waited >= hold:
            if self.i == len(self.plan) - 1 and not self.looked:
                # Plan from the scene as it is now, a block pushed a moment ago at rest: travel above, descend, act.
                approach, task_steps = self._approach_and_act(self.task.name, self.env.scene_state())
                above = np.array([approach[0], approach[1], TRAVEL_Z])
                self.plan += [(above, self.grip, 0), (np.array(approach), self.grip, 0)] + task_steps
                self.looked = True
            if self.i < len(self.plan) - 1:
                self.i, self.waited = self.i + 1, 0
                target, grip, hold = self.plan[self.i]
        elif np.linalg.norm(target - xyz) < WAYPOINT_M:
            self.waited += 1
        move = (target - xyz) / POS_STEP_M
        move *= min(1.0, EXPERT_SPEED / max(np.linalg.norm(move), 1e-9))
        turn = np.clip(-euler / ROT_STEP_RAD, -1, 1)  # undo any drift back to pointing down
        return np.concatenate([move, turn, [grip]]).astype(np.float32)

    def _approach_and_act(self, name, s):
        """Where to descend to, then the waypoints that do the task; a handle is pushed from the side it leaves."""
        L, far = self.env.layout, lambda fixture: FIXTURES[fixture].travel - STOP_SHORT   # near the upper limit
        if name.endswith("_drawer"):
            (half, _, _), (bar_x, _, bar_z), _ = FIXTURES["drawer"].handle
            bar = lambda q: L["drawer"][0] - q + bar_x   # the bar's centre x at drawer position q
            y, z = L["drawer"][1], bar_z - BAR_BELOW
            if name == "open_drawer":  # hook the bar from behind, pull towards the robot
                start, end = bar(s["drawer"]) + half + HOOK_BEHIND, bar(far("drawer")) + half + FINGER_HALF_X
            else:                       # push the bar from the robot's side
                start, end = bar(s["drawer"]) - half - FINGER_HALF_X - PUSH_GAP, bar(STOP_SHORT) - half - FINGER_HALF_X
            return (start, y, z), [(np.array([end, y, z]), CLOSE, 0)]
        if name.startswith("move_slider"):
            (_, half, _), (post_x, _, post_z), _ = FIXTURES["slider"].handle
            post = lambda q: L["slider"][1] + FIXTURES["slider"].origin[1] - q   # the post's centre y at door position q
            x, z, side = L["slider"][0] + post_x - POST_IN, post_z + POST_UP, half + FINGER_HALF_Y
            sign, goal = (1.0, far("slider")) if name.endswith("left") else (-1.0, STOP_SHORT)   # left is -y: from the +y side
            start, end = post(s["slider"]) + sign * side + sign * PUSH_GAP, post(goal) + sign * side
            return (x, start, z), [(np.array([x, end, z]), CLOSE, 0)]
        if name.endswith("_led"):       # press the button, hold it PRESS_HOLD steps, let it go
            (_, _, half), (_, _, centre), _ = FIXTURES["button"].handle
            (bx, by), top = L["button"], centre + half + FINGER_TIP_BELOW   # the grasp point with the fingertips on the top
            return (bx, by, top + HOVER), [(np.array([bx, by, top - PRESS]), CLOSE, PRESS_HOLD),
                                          (np.array([bx, by, top + RELEASE]), CLOSE, 0)]
        if name.endswith("_lightbulb"):
            (half, _, _), (knob_x, _, _), _ = FIXTURES["switch"].handle
            knob = lambda q: L["switch"][0] + q + knob_x   # the knob's centre x at switch position q
            y, side = L["switch"][1], half + FINGER_HALF_X
            sign, goal = (-1.0, far("switch")) if name.startswith("turn_on") else (1.0, STOP_SHORT)   # on is +x: from the -x side
            start, end = knob(s["switch"]) + sign * side + sign * PUSH_GAP, knob(goal) + sign * side
            return (start, y, KNOB_Z), [(np.array([end, y, KNOB_Z]), CLOSE, 0)]
        colour = name.split("_")[1]
        bx, by, _ = s["blocks"][colour]["pos"]
        if name.startswith("lift"):
            grasp = np.array([bx, by, GRASP_Z])
            return grasp, [(grasp, CLOSE, GRASP_HOLD), (np.array([bx, by, LIFT_Z]), CLOSE, 0)]
        side, sign = BLOCK_REACH + FINGER_HALF_Y, 1.0 if name.endswith("left") else -1.0  # left is -y: from the +y side
        start, end = by + sign * (side + BLOCK_GAP), by - sign * (PUSH_DISTANCE - side)
        return (bx, start, PUSH_Z), [(np.array([bx, end, PUSH_Z]), CLOSE, 0)]


# 6. the subtask loop, demonstrations --------------------------------------------------------------------
def run_subtask(env, agent, task, instruction, obs, *, step_budget=STEP_BUDGET, record=None, follow_through=0):
    """`agent` (reset(task, instruction), act(obs) -> action) plays a subtask to the oracle's success or budget, then
    `follow_through` steps more; each step appends to each list of `record` its key's value from obs, "action" or
    "ee_xyz" -> (success, steps, obs)."""
    start, done = env.scene_state(), 0  # done: the step after which the oracle said success; 0 before
    agent.reset(task, instruction)
    for step in range(1, step_budget + follow_through + 1):
        action = agent.act(obs)
        if record is not None:
            frame = {**obs, "action": action, "ee_xyz": env.grasp_pose()[0] if "ee_xyz" in record else None}
            for key, values in record.items():
                values.append(frame[key])
        obs, *_ = env.step(action)
        done = done or (step if task_success(task, start, env.scene_state()) else 0)
        if (done and step - done >= follow_through) or (not done and step == step_budget):
            break
    return bool(done), done or step_budget, obs


def run_chain(env, chain, agent, *, seed, step_budget=STEP_BUDGET, record=None, follow_through=0):
    """CALVIN's protocol: one reset into the chain's initial state, no reset between subtasks, a failure ends the chain;
    phrasings from `seed` (evaluation asks as demonstrations do). -> [{"task", "instruction", "success", "steps"}]."""
    obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
    rng, subtasks = np.random.default_rng(seed), []
    for task in chain.tasks:
        instruction = instruction_for(task, rng)
        ok, steps, obs = run_subtask(env, agent, task, instruction, obs, step_budget=step_budget, record=record, follow_through=follow_through)
        subtasks.append({"task": task, "instruction": instruction, "success": ok, "steps": steps})
        if not ok:
            break
    return subtasks


def play_chains(first, n_chains, scenes, image_size, gripper_size, seed, progress):
    """The expert plays chains first..first+n_chains-1 (seed seed + i, scene scenes[i % len(scenes)]) -> {key: array},
    seg_ frames from this block's first. A chain depends only on its seed: blocks join into what one process plays."""
    frames = {k: [] for k in ("rgb_static", "rgb_gripper", "state", "action", "ee_xyz")}
    segs = {k: [] for k in ("start", "end", "task", "instruction", "scene", "chain")}
    envs = {s: TabletopEnv(s, image_size, gripper_size) for s in scenes}
    t0 = time.perf_counter()
    for j, i in enumerate(range(first, first + n_chains)):
        env, start = envs[scenes[i % len(scenes)]], len(frames["state"])
        for sub in run_chain(env, sample_chain(seed + i, DEMO_TASKS), Expert(env), seed=seed + i, record=frames, follow_through=FOLLOW_THROUGH):
            if not sub["success"]:  # drop the failed subtask's frames; the chain stopped there
                for values in frames.values():
                    del values[start:]
                break
            end = start + sub["steps"] + FOLLOW_THROUGH
            for key, value in (("start", start), ("end", end), ("task", TASK_NAMES.index(sub["task"])),
                               ("instruction", sub["instruction"]), ("scene", env.scene), ("chain", seed + i)):
                segs[key].append(value)
            start = end
        if progress and ((j + 1) % 10 == 0 or j + 1 == n_chains):
            dt = time.perf_counter() - t0
            print(f"collect: chains {first}..{first + n_chains - 1}: {j + 1}/{n_chains} played, {len(frames['state'])} frames, "
                  f"{len(frames['state']) / dt:.0f} frames/s, ETA {dt / (j + 1) * (n_chains - j - 1):.0f} s", flush=True)
    for env in envs.values():
        env.close()
    shapes = dict(rgb_static=(image_size, image_size, 3), rgb_gripper=(gripper_size, gripper_size, 3), state=(7,), action=(7,), ee_xyz=(3,))
    frames = {k: np.array(v, np.uint8 if k.startswith("rgb") else np.float32).reshape(-1, *shapes[k]) for k, v in frames.items()}
    return frames | {f"seg_{k}": np.array(v, str if k in ("instruction", "scene") else np.int64) for k, v in segs.items()}


def collect_demonstrations(path, *, n_chains, scenes=("A",), image_size=64, gripper_size=32, seed=0, progress=True, workers=None):
    """The expert's chains, seeds seed.. (below EVAL_SEED_OFFSET), `scenes` in turn: a segment is the steps to success
    and FOLLOW_THROUGH more, a failure ends its chain. Any number of `workers` writes the same file. -> path"""
    if seed + n_chains > EVAL_SEED_OFFSET:
        raise ValueError("demonstration seeds must stay below EVAL_SEED_OFFSET (those are the evaluation chains)")
    workers = max(1, min(workers or min(os.cpu_count() or 1, n_chains // 10), n_chains))
    bounds = np.linspace(0, n_chains, workers + 1).round().astype(int).tolist()  # block k: chains bounds[k]..bounds[k+1]-1
    play = functools.partial(play_chains, scenes=tuple(scenes), image_size=image_size, gripper_size=gripper_size,
                             seed=seed, progress=progress)
    if workers == 1:
        blocks = [play(0, n_chains)]
    else:  # PyBullet is single-threaded: one process per core ("spawn": no PyBullet state is inherited)
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            blocks = list(pool.map(play, bounds[:-1], np.diff(bounds).tolist()))
    arrays = {k: np.concatenate([block[k] for block in blocks]) for k in blocks[0]}
    length = arrays["seg_end"] - arrays["seg_start"]  # (S,) segments tile each block's frames, so they tile the file's
    arrays["seg_start"], arrays["seg_end"] = np.cumsum(length) - length, np.cumsum(length)
    camera = Camera(image_size)  # every scene's static camera is the same
    data = dict(format_version=np.array(FORMAT_VERSION), image_size=np.array(image_size), gripper_size=np.array(gripper_size),
                task_names=np.array(TASK_NAMES), intrinsics=camera.intrinsics, extrinsics=camera.extrinsics, **arrays)
    return atomic_write(path, lambda tmp: np.savez_compressed(tmp, **data))


def load_demonstrations(path):
    """The arrays of a file written by collect_demonstrations, checked; a FileError if missing, stale, truncated."""
    again = "delete it and collect again (python train.py --stage dtm collects what is missing)"
    if not os.path.exists(path):
        raise FileError(f"{path} does not exist: python train.py --stage dtm collects it")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
        version = int(data["format_version"]) if "format_version" in data else "none"
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, TypeError, AttributeError) as e:
        raise FileError(f"{path} is truncated, corrupt or not a demonstrations file ({type(e).__name__}); {again}") from None
    if version != FORMAT_VERSION:
        raise FileError(f"{path} has format version {version}, this sim.py writes {FORMAT_VERSION}: it is stale, {again}")
    if missing := [k for k in DEMO_KEYS if k not in data]:
        raise FileError(f"{path} lacks keys {missing}; {again}")
    T = len(data["rgb_static"])
    if {len(data[k]) for k in ("rgb_gripper", "state", "action", "ee_xyz")} != {T} or (len(data["seg_end"]) and data["seg_end"][-1] != T):
        raise FileError(f"{path} is inconsistent (frames and segments disagree); {again}")
    return data


if __name__ == "__main__":  # the four scenes from the static camera, one initial state (the policy's views: --gif)
    import sys

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(SCENES), figsize=(3 * len(SCENES), 3.2))
    for ax, scene in zip(axes, SCENES):
        env = TabletopEnv(scene, 200)  # 200 px: larger than the policy's camera, to show the scene
        env.reset(seed=0)
        ax.imshow(env.render())
        ax.set_title(f"scene {scene}")
        ax.axis("off")
        env.close()
    fig.tight_layout()
    print(atomic_write(sys.argv[1] if len(sys.argv) > 1 else "docs/scenes.png", lambda tmp: fig.savefig(tmp, dpi=100)))
