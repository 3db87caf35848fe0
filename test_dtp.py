"""Tests for dtp: each checks the code against a reference outside it (PyBullet's renderer, the DDPM
closed forms, CALVIN's metric definition, hand-made cases).   Run: python -m pytest -q test_dtp.py
"""
import itertools
import os

import numpy as np
import pytest
import torch

# One thread: the suite's time and its numbers do not depend on the host's cores or on what else runs there.
torch.set_num_threads(1)
os.environ["OMP_NUM_THREADS"] = "1"  # and in the subprocesses the tests start


# ==== sim ====
import pybullet  # noqa: E402
import sim  # noqa: E402
from dtm import project_points  # noqa: E402


def symbolic_state(s):
    """The symbolic state (as in a sim.Chain) that a scene state from env.scene_state() is in."""
    sym = {"drawer": "open" if s["drawer"] > sim.FIXTURES["drawer"].travel / 2 else "closed",
           "slider": "left" if s["slider"] > sim.FIXTURES["slider"].travel / 2 else "right", "led": s["led"], "lightbulb": s["lightbulb"]}
    for colour, b in s["blocks"].items():
        sym[f"{colour}_block"] = "lifted" if b["grasped"] and b["pos"][2] > sim.BLOCK_HALF + sim.LIFT_SUCCESS / 2 else "table"
    return sym


def _state_for_sequence(sequence, seed):
    """A chain's initial state, changed so that each task's precondition holds when its turn comes."""
    state, changed = dict(sim.sample_chain(seed).initial_state), set()
    for task in sequence:
        state.update({key: value for key, value in sim.TASKS[task].condition.items() if key not in changed})
        changed |= sim.TASKS[task].effect.keys()
    return state


# Short sequences in which every task is played once from a reset and once right after another task, as in a chain
# (no reset between): the fixtures' tasks after their inverses, each block's pushes and lift after one another. A chain
# never closes the drawer it opened (one task per category): the expert's open drawer stands just past DRAWER_SUCCESS,
# too little travel to close it by as much, so here close_drawer follows the LED.
EXPERT_SEQUENCES = [("close_drawer", "open_drawer"), ("open_drawer",), ("turn_on_led", "turn_off_led", "close_drawer"),
                    ("turn_off_led", "turn_on_led")]
EXPERT_SEQUENCES += [(task, inverse) for a, b in (("move_slider_left", "move_slider_right"),
                     ("turn_on_lightbulb", "turn_off_lightbulb")) for task, inverse in ((a, b), (b, a))]
EXPERT_SEQUENCES += [seq for c in sim.BLOCK_COLOURS for seq in ((f"push_{c}_block_left", f"push_{c}_block_right",
                     f"lift_{c}_block_table"), (f"push_{c}_block_right", f"push_{c}_block_left"), (f"lift_{c}_block_table",))]


@pytest.fixture(scope="module")
def expert_runs():
    """The expert on every task from two states (scene, block positions, fixtures, robot start differ): a fresh
    reset, and right after it has done another task. [(task, ok, start, now, after a reset)]"""
    runs = []
    for k, sequence in enumerate(EXPERT_SEQUENCES):
        env = sim.TabletopEnv(sim.SCENES[k % len(sim.SCENES)])
        expert = sim.Expert(env)
        obs, _ = env.reset(seed=100 + k, options={"initial_state": _state_for_sequence(sequence, k)})
        for i, task in enumerate(sequence):
            start = env.scene_state()
            ok, _, obs = sim.run_subtask(env, expert, task, "", obs)
            runs.append((task, ok, start, env.scene_state(), i == 0))
            if not ok:
                break
        env.close()
    return runs


def test_expert_solves_every_task_from_different_states(expert_runs):
    failed = [task for task, ok, *_ in expert_runs if not ok]
    assert not failed, f"expert failed {failed}"
    for fresh in (True, False):  # every task once from a reset, once after another task
        assert sorted(task for task, *_, first in expert_runs if first == fresh) == sim.TASK_NAMES


def test_oracle_says_no_when_another_task_was_done(expert_runs):
    for task, ok, start, now, _ in expert_runs:
        assert sim.task_success(task, start, now)
        wrong = [other for other in sim.TASK_NAMES if other != task and sim.task_success(other, start, now)]
        assert not wrong, f"after {task} the oracle also accepts {wrong}"
        assert symbolic_state(now)[next(iter(sim.TASKS[task].condition))] == \
            sim.apply_effect(symbolic_state(start), task)[next(iter(sim.TASKS[task].condition))]


def test_tasks_and_chains_follow_calvins_rules():
    assert len(sim.TASKS) >= 10 and len(sim.CATEGORIES) >= 5 and sim.TASK_NAMES == sorted(sim.TASKS)
    for task in sim.TASKS.values():
        assert len(task.instructions) >= 3
        assert all(text.replace(" ", "").isalpha() and text == text.lower() for text in task.instructions)
    for seed in list(range(100)) + [sim.EVAL_SEED_OFFSET + i for i in range(100)]:
        chain, demo = sim.sample_chain(seed), sim.sample_chain(seed, n_tasks=sim.DEMO_TASKS)
        assert len(chain.tasks) == 5 and demo.initial_state == chain.initial_state and demo.tasks[:5] == chain.tasks
        assert len({sim.TASKS[t].category for t in demo.tasks}) == len(demo.tasks) == 6, demo.tasks  # + the one left out
        state = demo.initial_state
        for task in demo.tasks:
            assert all(state[k] == v for k, v in sim.TASKS[task].condition.items()), (seed, demo.tasks, task, state)
            state = sim.apply_effect(state, task)
    assert sim.sample_chain(3).tasks == sim.sample_chain(3).tasks
    # reset builds the chain's symbolic initial state
    env = sim.TabletopEnv("B")
    for seed in range(4):
        chain = sim.sample_chain(seed)
        env.reset(seed=seed, options={"initial_state": chain.initial_state})
        sym = symbolic_state(env.scene_state())
        assert all(chain.initial_state[k] == v for k, v in sym.items()), (sym, chain.initial_state)
    env.close()


@pytest.mark.parametrize("image_size", [64, 200])
def test_projection_matches_where_the_renderer_draws_a_sphere(image_size):
    """project_points against the centroid of a small sphere in PyBullet's segmentation mask (same camera)."""
    camera = sim.Camera(image_size)
    client = pybullet.connect(pybullet.DIRECT)
    radius = 0.04 if image_size == 64 else 0.015  # a few pixels across
    vis = pybullet.createVisualShape(pybullet.GEOM_SPHERE, radius=radius, physicsClientId=client)
    ball = pybullet.createMultiBody(0, -1, vis, [0, 0, 0], physicsClientId=client)
    rng = np.random.default_rng(image_size)
    errors = []
    for _ in range(24):
        xyz = rng.uniform([0.25, -0.4, 0.0], [0.8, 0.4, 0.3])  # the workspace
        pybullet.resetBasePositionAndOrientation(ball, xyz, [0, 0, 0, 1], physicsClientId=client)
        _, seg = camera.render(client, (0, 0, 0), segmentation=True)
        rows, cols = np.nonzero(seg == ball)
        assert len(rows) >= 4, "sphere not visible"
        centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])  # pixel i covers [i, i + 1)
        errors.append(np.linalg.norm(project_points(xyz, camera.intrinsics, camera.extrinsics) - centroid))
    pybullet.disconnect(client)
    assert np.mean(errors) < 0.5 and np.max(errors) < 1.0, errors


def test_same_seed_and_actions_give_identical_observations():
    actions = np.random.default_rng(0).uniform(-1, 1, (40, 7))
    envs = [sim.TabletopEnv("C"), sim.TabletopEnv("C")]
    runs = []
    for env in envs + envs[:1]:  # two clients, and one env reset a second time
        obs, _ = env.reset(seed=7)
        frames = [obs]
        for a in actions:
            frames.append(env.step(a)[0])
        runs.append(frames)
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            for key in ("rgb_static", "rgb_gripper", "state"):
                np.testing.assert_array_equal(a[key], b[key])
    for key in ("rgb_static", "rgb_gripper"):
        assert not np.array_equal(runs[0][0][key], runs[0][-1][key])  # the robot did move
    for env in envs:
        env.close()


def test_gripper_camera_sees_the_block_between_the_fingers_at_the_grasp():
    """At the expert's grasp (its first close command) in a lift, PyBullet's segmentation mask of the gripper camera
    shows the named block over the whole centre of the image."""
    env = sim.TabletopEnv("A")
    for seed in range(3):
        chain = next(c for c in map(sim.sample_chain, itertools.count(500 + 10 * seed)) if c.tasks[0].startswith("lift"))
        obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
        expert, colour = sim.Expert(env), chain.tasks[0].split("_")[1]
        expert.reset(chain.tasks[0])
        while (action := expert.act(obs))[6] > 0:
            obs = env.step(action)[0]
        _, seg = env.render_gripper(segmentation=True)
        G = env.gripper_size
        centre = seg[G // 2 - 3: G // 2 + 3, G // 2 - 3: G // 2 + 3]  # the central 6 x 6 pixels
        assert (centre == env.blocks[colour]).all(), (seed, np.unique(centre))
    env.close()


def test_gripper_image_follows_the_hand():
    env = sim.TabletopEnv("B")
    start = env.reset(seed=4)[0]
    again = env.reset(seed=4)[0]
    np.testing.assert_array_equal(start["rgb_gripper"], again["rgb_gripper"])  # the same pose: the same image
    moved = env.step([1.0, -1.0, 0, 0, 0, 0, 1])[0]  # the hand 2 cm away and 2 cm to the right
    assert np.abs(moved["state"][:3] - start["state"][:3]).max() > 0.01
    assert (np.abs(moved["rgb_gripper"].astype(int) - start["rgb_gripper"]).max(-1) > 0).mean() > 0.05  # > 5 % of pixels
    env.close()


def test_bad_actions_raise_value_error():
    env = sim.TabletopEnv("A")
    env.reset(seed=0)
    for bad in (np.zeros(6), np.zeros((1, 7)), [0, 0, 0, 0, 0, 0, np.nan], [np.inf] + [0] * 6):
        with pytest.raises(ValueError):
            env.step(bad)
    obs, *_ = env.step(np.full(7, 5.0))  # out of range is clipped, not an error
    assert obs["rgb_static"].shape == (64, 64, 3) and obs["rgb_static"].dtype == np.uint8
    assert obs["rgb_gripper"].shape == (32, 32, 3) and obs["rgb_gripper"].dtype == np.uint8
    assert obs["state"].dtype == np.float32
    env.close()


def test_demonstrations_replay_and_bad_files_are_reported(tiny_runs, tmp_path):
    path = str(tiny_runs / "data" / "demos_tiny.npz")  # 3 chains from seed 0
    d = sim.load_demonstrations(path)
    T = len(d["rgb_static"])
    assert d["rgb_gripper"].shape == (T, 32, 32, 3)
    assert T > 0 and d["seg_start"][0] == 0 and d["seg_end"][-1] == T
    np.testing.assert_array_equal(d["seg_start"][1:], d["seg_end"][:-1])  # every frame in one segment
    np.testing.assert_allclose(d["ee_xyz"], d["state"][:, :3], atol=1e-6)
    # replaying the first chain's recorded actions from the same seed reproduces its recorded frames
    env = sim.TabletopEnv("A")
    obs, _ = env.reset(seed=0, options={"initial_state": sim.sample_chain(0).initial_state})
    for t in range(d["seg_end"][d["seg_chain"] == 0].max()):
        for key in ("rgb_static", "rgb_gripper"):
            np.testing.assert_array_equal(obs[key], d[key][t])
        obs = env.step(d["action"][t])[0]
    env.close()
    with pytest.raises(sim.FileError, match="does not exist"):
        sim.load_demonstrations(str(tmp_path / "missing.npz"))
    raw = open(path, "rb").read()
    open(tmp_path / "cut.npz", "wb").write(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="truncated"):
        sim.load_demonstrations(str(tmp_path / "cut.npz"))
    # format 2, before the gripper camera (one "rgb" per frame, no "rgb_gripper"), and 3, whose segments stop at success
    old = {k: v for k, v in d.items() if k not in ("rgb_static", "rgb_gripper", "gripper_size")}
    np.savez(tmp_path / "old2.npz", **{**old, "rgb": d["rgb_static"], "format_version": np.array(2)})
    np.savez(tmp_path / "old3.npz", **{**d, "format_version": np.array(3)})
    for version in (2, 3):
        with pytest.raises(sim.FileError, match=f"format version {version}, this sim.py writes {sim.FORMAT_VERSION}: it is stale"):
            sim.load_demonstrations(str(tmp_path / f"old{version}.npz"))
    np.savez(tmp_path / "word.npz", **{**d, "format_version": np.array("two")})  # a version that is no number
    with open(tmp_path / "array.npz", "wb") as f:  # one array, not a demonstrations archive
        np.save(f, np.zeros(3))
    for name in ("word.npz", "array.npz"):
        with pytest.raises(sim.FileError, match="not a demonstrations file"):
            sim.load_demonstrations(str(tmp_path / name))


def test_chains_played_in_two_processes_give_the_file_one_process_writes(tiny_runs, tmp_path):
    """collect_demonstrations splits the chains over processes; a chain depends only on its seed, so the file must be
    the same array for array (segment starts and ends shifted into one frame count). tiny_runs' 3 chains from seed 0
    were played in one process (fewer than 10 chains a worker)."""
    two = str(tmp_path / "two.npz")
    sim.collect_demonstrations(two, n_chains=3, seed=0, progress=False, workers=2)
    a, b = sim.load_demonstrations(str(tiny_runs / "data" / "demos_tiny.npz")), sim.load_demonstrations(two)
    assert sorted(a) == sorted(b) and len(set(b["seg_chain"])) == 3 and len(b["seg_chain"]) == 3 * sim.DEMO_TASKS
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


# ==== dtm ====
import dtm  # noqa: E402  (each section imports what it tests)


def test_project_points_hand_computed():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    E = np.eye(4)
    E[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # world -> camera: a 90 degree turn about z
    E[:3, 3] = [0.1, 0.0, 2.0]
    # camera xyz = R (0.2, 0.3, 0.5) + t = (-0.2, 0.2, 2.5);  u = 100 * -0.2 / 2.5 + 32 = 24,  v = 100 * 0.2 / 2.5 + 24 = 32
    uv = dtm.project_points(np.array([0.2, 0.3, 0.5]), K, E)
    np.testing.assert_allclose(uv, [24.0, 32.0], atol=1e-9)
    batch = dtm.project_points(np.tile([0.2, 0.3, 0.5], (2, 3, 1)), K, E)  # any leading shape
    assert batch.shape == (2, 3, 2)
    np.testing.assert_allclose(batch, 24 + np.array([0.0, 8.0]) + np.zeros((2, 3, 2)), atol=1e-9)


def test_labels_of_a_straight_motion_are_straight_and_ordered():
    K = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])
    E = np.eye(4)
    E[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # looking down from z = 1
    E[2, 3] = 1.0
    a, b = np.array([-0.2, -0.1, 0.3]), np.array([0.25, 0.15, 0.1])  # a straight 3D segment, varying depth
    s = np.linspace(0, 1, 30) ** 2  # accelerating along it
    ee = np.concatenate([a + s[:, None] * (b - a), np.tile(b, (10, 1))])  # 30 frames of motion, then 10 still
    labels = dtm.make_labels(ee, np.array([0, 30]), np.array([30, 40]), K, E, 64, n_points=8)
    assert labels.shape == (40, 8, 3) and labels.dtype == np.float32
    uv = dtm.denormalise_pixels(labels.astype(np.float64), 64)
    height = (labels[..., 2].astype(np.float64) + 1.0) * dtm.HEIGHT_RANGE / 2  # h_n back to metres
    pa, pb = dtm.project_points(a, K, E), dtm.project_points(b, K, E)
    direction = (pb - pa) / np.linalg.norm(pb - pa)
    for t in range(29):
        np.testing.assert_allclose(uv[t, 0], dtm.project_points(ee[t], K, E), atol=1e-4)  # starts at the current pixel
        np.testing.assert_allclose(uv[t, -1], pb, atol=1e-4)  # ends at the segment's end, not beyond
        off_line = (uv[t] - pa) @ np.array([-direction[1], direction[0]])  # (N,) distance from the image line
        assert np.abs(off_line).max() < 1e-3
        assert np.all(np.diff((uv[t] - pa) @ direction) > 0)  # ordered from the current pixel to the end
        np.testing.assert_allclose(height[t, [0, -1]], [ee[t, 2], b[2]], atol=1e-6)  # the grasp point's own heights
        assert np.all(np.diff(height[t]) < 0)  # a descending segment: its heights fall along the path
    np.testing.assert_allclose(uv[30:], np.broadcast_to(pb, (10, 8, 2)), atol=1e-4)  # still segment: one point


def test_handover_samples_ask_the_next_subtask_at_the_previous_ones_success():
    """train.handover_samples, by hand: the follow-through frames of a segment the next one of its chain continues carry
    that next segment, labelled with the recorded path from the frame to that segment's end."""
    import train
    K = np.array([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])
    E = np.eye(4)
    E[:3, :3] = [[1, 0, 0], [0, -1, 0], [0, 0, -1]]  # looking down from z = 1
    E[2, 3] = 1.0
    ee = np.stack([np.linspace(-0.3, 0.3, 70), np.linspace(0.2, -0.2, 70) ** 2, np.full(70, 0.1)], -1)  # (70, 3) a curve
    demos = {"seg_start": np.array([0, 10, 25, 35, 50, 62]), "seg_end": np.array([10, 25, 35, 50, 60, 70]),
             "seg_chain": np.array([0, 0, 1, 1, 2, 2]), "ee_xyz": ee, "intrinsics": K, "extrinsics": E}
    frame, seg, ntraj = train.handover_samples(demos, 64, n_points=8)
    ft = sim.FOLLOW_THROUGH
    # segment 2 starts another chain, and segment 5 does not start where segment 4 ends: neither is handed over
    np.testing.assert_array_equal(frame, [*range(10 - ft, 10), *range(35 - ft, 35)])
    np.testing.assert_array_equal(seg, [1] * ft + [3] * ft)
    assert ntraj.shape == (2 * ft, 8, 3) and ntraj.dtype == np.float32
    uv = dtm.denormalise_pixels(ntraj.astype(np.float64), 64)
    for i, (f, s) in enumerate(zip(frame, seg)):
        end = demos["seg_end"][s]
        np.testing.assert_allclose(uv[i, 0], dtm.project_points(ee[f], K, E), atol=1e-4)  # from the frame's own pixel
        np.testing.assert_allclose(uv[i, -1], dtm.project_points(ee[end - 1], K, E), atol=1e-4)  # to the next one's end
        np.testing.assert_allclose(ntraj[i], dtm.make_labels(ee, [f], [end], K, E, 64, 8)[f], atol=1e-6)  # one segment
    empty = train.handover_samples({**demos, "seg_chain": np.arange(6)}, 64, n_points=8)  # one segment per chain
    assert [len(x) for x in empty] == [0, 0, 0] and empty[2].shape == (0, 8, 3)


def test_text_encoder_never_attends_to_padding():
    torch.manual_seed(0)
    enc = dtm.TextEncoder(vocab_size=10, dim=16, max_len=5, heads=2)
    tokens = torch.tensor([[3, 4, 5, 0, 0]])
    words, keep = enc.words(tokens)
    with torch.no_grad():
        enc.word.weight[0] += 5.0  # whatever the padding embeds as
    words2, _ = enc.words(tokens)
    assert keep.tolist() == [[True, True, True, False, False]]
    assert torch.allclose(words[:, :3], words2[:, :3], atol=1e-6) and not torch.allclose(words[:, 3:], words2[:, 3:])


def test_vocabulary_pads_and_rejects_unknown_words():
    vocab = dtm.Vocabulary.build(["open the drawer", "push the red block left"])
    tokens = vocab.encode("open the drawer")
    assert tokens.shape == (vocab.max_len,) == (5,) and tokens[3:].tolist() == [0, 0]
    assert dtm.Vocabulary(**vocab.to_dict()).encode("push the red block left").tolist() == \
        vocab.encode("push the red block left").tolist()
    with pytest.raises(ValueError, match=r"unknown word.*'door'.*vocabulary is .*'drawer'"):
        vocab.encode("open the door")


def test_add_noise_agrees_with_iterated_single_steps():
    sched = dtm.NoiseScheduler(100)
    x0 = torch.tensor([0.7, -0.4]).repeat(40000, 1)  # (M, 2) many samples of one x^0
    torch.manual_seed(0)
    x = x0.clone()
    for k in range(sched.K):
        # one forward step of Ho et al.: q(x^k | x^{k-1}) = N(sqrt(1 - beta_k) x^{k-1}, beta_k I)
        x = (1 - sched.betas[k]).sqrt() * x + sched.betas[k].sqrt() * torch.randn_like(x)
        if k in (0, 9, 49, 99):
            closed = sched.add_noise(x0, torch.randn_like(x0), torch.full((len(x0),), k))
            np.testing.assert_allclose(closed.mean(0), x.mean(0), atol=0.02)
            np.testing.assert_allclose(closed.var(0), x.var(0), rtol=0.05, atol=2e-5)
    # squaredcos_cap_v2: alpha-bar telescopes to f((k + 1) / K) / f(0), f(s) = cos^2((s + 0.008) / 1.008 pi / 2), until the cap
    f = lambda s: np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
    k = np.arange(90)
    np.testing.assert_allclose(sched.alphas_cumprod[:90].numpy(), f((k + 1) / 100) / f(0), rtol=1e-4)


def test_reverse_step_is_the_ddpm_posterior():
    sched = dtm.NoiseScheduler(100)
    betas = sched.betas.double().numpy()
    alphas = 1 - betas
    abar = np.cumprod(alphas)
    abar_prev = np.append(1.0, abar[:-1])
    # Ho et al. (2020), Eq. (7): mu~ = sqrt(abar_{k-1}) beta_k / (1 - abar_k) x^0 + sqrt(alpha_k) (1 - abar_{k-1}) / (1 - abar_k) x^k,
    # beta~_k = (1 - abar_{k-1}) / (1 - abar_k) beta_k
    c0 = np.sqrt(abar_prev) * betas / (1 - abar)
    ck = np.sqrt(alphas) * (1 - abar_prev) / (1 - abar)
    var = (1 - abar_prev) / (1 - abar) * betas
    np.testing.assert_allclose(sched.sigma.double().numpy() ** 2, var, rtol=1e-4, atol=1e-10)
    torch.manual_seed(0)
    k = torch.arange(100)  # every step at once
    x0, eps, z = torch.rand(100, 16, 2) * 2 - 1, torch.randn(100, 16, 2), torch.randn(100, 16, 2)
    x_k = sched.add_noise(x0, eps, k)
    expected = (torch.tensor(c0)[:, None, None] * x0 + torch.tensor(ck)[:, None, None] * x_k +
                torch.tensor(np.sqrt(var))[:, None, None] * z)
    np.testing.assert_allclose(sched.step(eps, k, x_k, noise=z), expected.float(), atol=2e-4)


class OracleDenoiser(torch.nn.Module):
    """eps_theta that knows x^0: returns the true noise of x^k, (x^k - sqrt(abar_k) x^0) / sqrt(1 - abar_k)."""

    def __init__(self, x0, sched):
        super().__init__()
        self.x0, self.abar = x0, sched.alphas_cumprod

    def forward(self, nx_k, k, cond, cond_mask):
        abar = self.abar[k][:, None, None]
        return (nx_k - abar.sqrt() * self.x0) / (1 - abar).sqrt()


def small_dtm(**kw):
    args = dict(image_size=16, vocab_size=10, max_len=4, n_points=8, dim=32, layers=2, heads=2, K=50, prediction="epsilon")
    return dtm.DiffusionTrajectoryModel(**{**args, **kw})


class OracleSample(torch.nn.Module):
    """A denoiser of prediction "sample" that knows x^0."""

    def __init__(self, x0):
        super().__init__()
        self.x0 = x0

    def forward(self, nx_k, k, cond, cond_mask):
        return self.x0


@pytest.mark.parametrize("prediction", ["epsilon", "sample"])
def test_oracle_eps_makes_both_samplers_return_x0(prediction):
    torch.manual_seed(0)
    model = small_dtm(prediction=prediction).eval()
    x0 = torch.rand(3, 8, 3) * 1.8 - 0.9  # (B, N, 3) inside [-1, 1]
    model.denoiser = OracleDenoiser(x0, model.scheduler) if prediction == "epsilon" else OracleSample(x0)
    rgb, tokens = torch.rand(3, 3, 16, 16), torch.ones(3, 4, dtype=torch.long)
    np.testing.assert_allclose(model.sample(rgb, tokens, method="ddpm"), x0, atol=1e-4)  # K stochastic steps
    for steps in (1, 10, 50):
        # float32: the first DDIM step divides by sqrt(abar_{K-1}) ~ 1e-3, so 1e-7 rounding becomes ~1e-4
        np.testing.assert_allclose(model.sample(rgb, tokens, method="ddim", steps=steps), x0, atol=1e-3)
    with pytest.raises(ValueError, match="ddim"):
        model.sample(rgb, tokens, method="ddpm", steps=10)


def test_inpainting_fixes_the_first_point_and_keeps_the_rest():
    torch.manual_seed(0)
    model = small_dtm().eval()
    x0 = torch.rand(3, 8, 3) * 1.8 - 0.9  # (B, N, 3)
    model.denoiser = OracleDenoiser(x0, model.scheduler)
    rgb, tokens = torch.rand(3, 3, 16, 16), torch.ones(3, 4, dtype=torch.long)
    start = torch.tensor([[0.5, -0.5, 0.3], [0.0, 0.0, 0.0], [-0.7, 0.2, -0.6]])  # not x0's first points
    for method, steps in (("ddpm", None), ("ddim", 10)):
        out = model.sample(rgb, tokens, method=method, steps=steps, start=start)
        np.testing.assert_allclose(out[:, 0], start, atol=1e-6)  # exactly the known p_t
        np.testing.assert_allclose(out[:, 1:], x0[:, 1:], atol=1e-3)  # the oracle's other points are untouched
    with pytest.raises(ValueError, match="start"):
        model.sample(rgb, tokens, steps=4, start=torch.zeros(3, 2))  # a pixel without its height


def test_inpainted_start_is_the_first_label_point():
    # evaluate.PolicyAgent makes obs["state"][:3] a point; make_labels does it with env.grasp_pose()[0]: the same point.
    env = sim.TabletopEnv("A", image_size=64)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step(np.array([0.5, -0.3, -0.4, 0, 0, 0, 1.0]))
    labels = dtm.make_labels(env.grasp_pose()[0][None], np.array([0]), np.array([1]), env.camera.intrinsics,
                             env.camera.extrinsics, 64, n_points=4)
    uv = dtm.project_points(obs["state"][:3].astype(np.float64), env.camera.intrinsics, env.camera.extrinsics)
    np.testing.assert_allclose(dtm.normalise_pixels(uv, 64), labels[0, 0, :2], atol=1e-4)
    np.testing.assert_allclose(labels[0, 0, 2], 2 * obs["state"][2] / dtm.HEIGHT_RANGE - 1, atol=1e-4)
    from evaluate import PolicyAgent
    agent = PolicyAgent(None, env.camera)
    np.testing.assert_allclose(agent.gripper_point(obs), labels[0, 0], atol=1e-4)
    env.close()


def test_denoiser_is_causal_over_points():
    torch.manual_seed(0)
    den = small_dtm().denoiser.eval()
    nx, k, cond = torch.randn(2, 8, 3), torch.tensor([3, 40]), torch.randn(2, 4 + 1 + 4, 32)  # L = 4 words, g, P = 4 patches
    mask = torch.ones(2, 9, dtype=torch.bool)
    mask[:, 2:4] = False  # the last two words are padding
    j = 5
    perturbed = nx.clone()
    perturbed[:, j] += 1.0
    with torch.no_grad():
        out, out_perturbed = den(nx, k, cond, mask), den(perturbed, k, cond, mask)
        other_padding = cond.clone()
        other_padding[:, 2:4] = torch.randn(2, 2, 32)
        out_padding, out_word = den(nx, k, other_padding, mask), den(nx, k, other_padding, torch.ones_like(mask))
    np.testing.assert_allclose(out[:, :j], out_perturbed[:, :j], atol=1e-6)  # the past does not see point j
    assert (out[:, j:] - out_perturbed[:, j:]).abs().amin(-1).amin(0).gt(1e-4).all()  # point j and later do
    np.testing.assert_allclose(out_padding, out, atol=1e-6)  # padding words are never attended to
    assert (out_word - out).abs().max() > 1e-3  # ... and would change the output if they were


def test_word_grounding_is_a_soft_argmax_over_pixel_centres():
    """Hand-made: a black image with one red 2 x 2 patch, the word "red" scoring high and filtering red.
    The keypoint g must be the patch's centre (pixels i cover [i, i + 1), normalised as the labels), and
    the padding words must never be chosen."""
    torch.manual_seed(0)
    size, row, col = 16, 6, 10                                              # the patch covers pixels 6..7 x 10..11
    emb = torch.nn.Embedding(4, 8)
    grounding = dtm.WordGrounding(word_embedding=emb, image_size=size, channels=3)
    with torch.no_grad():
        emb.weight.zero_()
        emb.weight[2, 0] = 1.0                                              # word 2 ("red") = unit vector 0
        for conv in (grounding.colour, grounding.out):                      # phi = relu(2 rgb - 1 + 1 + 0) = 2 rgb
            conv.weight.copy_(torch.eye(3).view(3, 3, 1, 1))
            conv.bias.zero_()
        grounding.colour.bias.fill_(1.0)
        grounding.context[-1].weight.zero_()                                # the context adds nothing
        grounding.context[-1].bias.zero_()
        grounding.filter.weight.zero_()
        grounding.filter.bias.zero_()
        grounding.filter.weight[0, 0] = 1.0                                 # "red" filters the red channel
        grounding.score.weight.zero_()
        grounding.score.bias.zero_()
        grounding.score.weight[0, 0] = 50.0                                 # "red" is the word to find
        grounding.log_scale.fill_(4.0)
    rgb = torch.zeros(1, 3, size, size)
    rgb[0, 0, row: row + 2, col: col + 2] = 1.0
    g, heat = grounding(rgb, torch.tensor([[1, 2, 3, 0]]))
    expected = dtm.normalise_pixels(np.array([col + 1.0, row + 1.0]), size)  # the centre of the 2 x 2 patch
    np.testing.assert_allclose(g[0].detach().numpy(), expected, atol=1e-3)
    assert heat.shape == (1, size, size) and heat[0, row: row + 2, col: col + 2].sum() > 0.99
    # a padding id (0) may not be chosen, even when it would score highest and filter red
    with torch.no_grad():
        emb.weight[0, 0] = 10.0
    g_pad, _ = grounding(rgb, torch.tensor([[1, 3, 0, 0]]))                 # no "red" word: nothing points at the patch
    assert (g_pad - g).abs().max() > 0.1


def test_grounding_loss_is_minus_log_the_heat_on_the_named_block():
    """Hand-made heat maps: -log of the mass on the named pixels, averaged over the frames where the block shows;
    a frame that names none (a fixture) adds nothing."""
    heat = torch.full((3, 2, 2), 0.25)                                       # uniform over 4 pixels
    heat[1] = torch.tensor([[0.7, 0.1], [0.1, 0.1]])
    named = torch.zeros(3, 2, 2, dtype=torch.bool)
    named[0, 0, 0] = named[0, 1, 1] = True                                   # half the mass: -log 0.5
    named[1, 0, 0] = True                                                    # -log 0.7
    expected = -(np.log(0.5) + np.log(0.7)) / 2
    assert abs(dtm.grounding_loss(heat, named).item() - expected) < 1e-5
    assert dtm.grounding_loss(heat, torch.zeros_like(named)).item() == 0.0


def test_the_colour_branch_reads_colour_rgb_and_the_rest_reads_rgb():
    """DiffusionTrajectoryModel.condition(rgb, ..., colour_rgb=x) (train_dtm: x before the table's repaint): the image
    tokens are those of rgb; WordGrounding's colour branch reads x and its context branch rgb, so with the context
    branch silenced the end and heat map are condition(x)'s, with the colour branch silenced condition(rgb)'s."""
    torch.manual_seed(0)
    model = small_dtm()
    rgb, other, tokens = torch.rand(2, 3, 16, 16), torch.rand(2, 3, 16, 16), torch.randint(1, 10, (2, 4))
    L = tokens.shape[1]
    cond, _, end, _ = model.condition(rgb, tokens, colour_rgb=other)
    cond_rgb, _, end_rgb, _ = model.condition(rgb, tokens)
    cond_other, _, end_other, _ = model.condition(other, tokens)
    assert torch.equal(cond[:, L + 1:], cond_rgb[:, L + 1:])                           # the image tokens
    assert not torch.allclose(cond_rgb[:, L + 1:], cond_other[:, L + 1:])              # (which rgb changes)
    assert not torch.allclose(end, end_rgb) and not torch.allclose(end, end_other)     # both branches count
    for silenced, reference in ((model.end.grounding.context[-1], other), (model.end.grounding.colour, rgb)):
        saved = {k: v.clone() for k, v in silenced.state_dict().items()}
        with torch.no_grad():
            silenced.weight.zero_()                                                   # its biases stay: no input
        _, _, end, heat = model.condition(rgb, tokens, colour_rgb=other)
        _, _, end_ref, heat_ref = model.condition(reference, tokens)
        assert torch.allclose(end, end_ref) and torch.allclose(heat, heat_ref)
        assert heat.std() > 0                                                         # not a flat heat map
        silenced.load_state_dict(saved)


def test_fixture_masks_lie_on_the_fixture_in_pybullets_segmentation():
    """train.fixture_masks against PyBullet's segmentation mask of the static camera, in all four scenes and three
    initial states each: the anchor's pixel shows the fixture the task moves (the switch's knob and base are one
    body), every fixture task names a disc of about pi r^2 pixels around it, and a block task names none."""
    import train
    tasks = ["open_drawer", "move_slider_left", "turn_on_led", "turn_off_lightbulb", "lift_red_block_table"]
    body = {"drawer": "drawer", "slider": "slider", "led": "button", "lightbulb": "switch"}
    for scene in sim.SCENES:
        env = sim.TabletopEnv(scene)
        masks = train.fixture_masks(np.array([scene] * len(tasks)), np.arange(len(tasks)), np.array(tasks),
                                    env.camera.intrinsics, env.camera.extrinsics, env.image_size)  # (5, I, I)
        assert not masks[-1].any()                                              # a block task: nothing
        sizes = masks[:-1].flatten(1).sum(1)
        assert ((sizes >= 9) & (sizes <= 16)).all(), sizes                      # pi 2^2 = 12.6 pixels
        for seed in range(3):
            env.reset(seed=seed)
            _, segmentation = env.camera.render(env.client, env.layout["table"], segmentation=True)
            for task, mask in zip(tasks[:-1], masks):
                fixture = env.fixtures[body[sim.TASKS[task].category]]
                part, height = train.FIXTURE_ANCHORS[sim.TASKS[task].category]
                u, v = dtm.project_points([*sim.SCENE_LAYOUTS[scene][part], height], env.camera.intrinsics,
                                          env.camera.extrinsics)
                assert segmentation[int(v), int(u)] == fixture, (scene, seed, task)
                assert (segmentation[mask.numpy()] == fixture).mean() >= 0.5, (scene, seed, task)  # mostly on it
        env.close()


def test_augment_names_the_fixture_for_a_fixture_task():
    """train.augment: a fixture task's frame names its segment's fixture mask; the table is repainted."""
    import train
    env = sim.TabletopEnv("B")
    obs, _ = env.reset(seed=1)
    env.close()
    rgb = torch.from_numpy(obs["rgb_static"]).permute(2, 0, 1)[None].float() / 255
    fixture = train.fixture_masks(np.array(["B"]), np.array([0]), np.array(["turn_on_led"]), env.camera.intrinsics,
                                  env.camera.extrinsics, env.image_size)        # (1, I, I)
    colours = torch.tensor([rgba[:3] for rgba in sim.BLOCK_COLOURS.values()])
    table = torch.tensor([sim.SCENE_LAYOUTS["B"]["table"][:3]])
    out, tokens, named, own = train.augment(rgb, train.block_index(rgb, colours), torch.tensor([[7, 8, 0]]), table,
                                            fixture, colours, torch.tensor([1, 2, 3]), torch.Generator().manual_seed(0))
    assert own.shape == rgb.shape and (own != out).any(1).float().mean() > 0.5  # own: before the table's repaint
    assert torch.equal(named, fixture) and fixture.any() and tokens.tolist() == [[7, 8, 0]]
    assert (out != rgb).any(1).float().mean() > 0.5                             # the table (most pixels) repainted


def test_no_uint8_colour_is_of_two_blocks():
    """train.block_index over every uint8 colour (2^24 pixels, in chunks, made floats as train_dtm makes its frames):
    none passes the block test of two of sim.BLOCK_COLOURS, so one index per pixel holds what the per-colour tests
    say; each block's own colour, and darker shades of it, are of that block."""
    import train
    colours = torch.tensor([rgba[:3] for rgba in sim.BLOCK_COLOURS.values()])  # (C, 3)
    counts = torch.zeros(len(colours), dtype=torch.long)
    for chunk in torch.arange(2 ** 24).split(2 ** 20):
        rgb = torch.stack([chunk >> 16, (chunk >> 8) & 255, chunk & 255]).view(1, 3, 1024, 1024).float() / 255.0
        index = train.block_index(rgb, colours)                              # (1, 1024, 1024)
        alone = [train.block_index(rgb, colours[i:i + 1]) == 1 for i in range(len(colours))]  # each colour's own test
        assert (sum(m.long() for m in alone) <= 1).all()                      # no colour passes two tests
        for i, mask in enumerate(alone):
            assert torch.equal(index == i + 1, mask)
            counts[i] += mask.sum()
    assert (counts > 1000).all()                                              # thousands of shades per block
    for i, c in enumerate(colours):
        for shade in (1.0, 0.6):
            rgb = ((c * shade * 255).round() / 255.0).view(1, 3, 1, 1)
            assert train.block_index(rgb, colours).item() == i + 1


def test_recolouring_matches_pybullets_render_of_the_recoloured_scene():
    """train.recolour_blocks on a rendered frame against PyBullet's own render after changeVisualShape
    gives every block the permuted colour; the colour word is renamed alike; the named block's pixels are those
    PyBullet's segmentation mask gives that block."""
    import train
    env = sim.TabletopEnv("A")
    obs, _ = env.reset(seed=3)
    _, segmentation = env.camera.render(env.client, env.layout["table"], segmentation=True)
    names = list(sim.BLOCK_COLOURS)
    colours = torch.tensor([rgba[:3] for rgba in sim.BLOCK_COLOURS.values()])
    perm = torch.tensor([[2, 0, 1]])                                        # red -> pink, blue -> red, pink -> blue
    for i, name in enumerate(names):
        pybullet.changeVisualShape(env.blocks[name], -1, rgbaColor=sim.BLOCK_COLOURS[names[perm[0, i]]],
                                   physicsClientId=env.client)
    truth = torch.from_numpy(env.render()).permute(2, 0, 1).float()        # (3, H, W) 0..255
    env.close()
    rgb = torch.from_numpy(obs["rgb_static"]).permute(2, 0, 1)[None].float() / 255
    tokens = torch.tensor([[7, 1, 2, 3, 0]])                                # ids 1, 2, 3 = red, blue, pink
    index = train.block_index(rgb, colours)                                 # (1, H, W): 0, or 1 + the block's colour
    out, new_tokens, _ = train.recolour_blocks(rgb, index, tokens, perm, colours, torch.tensor([1, 2, 3]))
    changed = (truth - rgb[0] * 255).abs().amax(0) > 3                      # pixels PyBullet drew differently
    assert changed.sum() >= 24                                              # three blocks of a few pixels each
    assert torch.equal((out[0] - rgb[0]).abs().amax(0) > 0, changed)        # exactly those pixels repainted
    assert (out[0] * 255 - truth).abs().max() <= 4.0                        # to 4 of 255 (train.recolour_blocks)
    assert new_tokens.tolist() == [[7, 3, 1, 2, 0]]                          # red -> pink, blue -> red, pink -> blue
    for i, name in enumerate(names):                                        # "... the <name> block": its pixels
        _, _, named = train.recolour_blocks(rgb, index, torch.tensor([[7, i + 1, 0]]), perm, colours, torch.tensor([1, 2, 3]))
        truth_mask = torch.from_numpy(segmentation == env.blocks[name])
        assert truth_mask.sum() >= 8 and (named[0] & ~truth_mask).sum() == 0   # only the block's pixels
        assert (named[0] & truth_mask).sum() >= 0.8 * truth_mask.sum()         # most of them (edges are mixed)
    _, _, named = train.recolour_blocks(rgb, index, torch.tensor([[7, 9, 0]]), perm, colours, torch.tensor([1, 2, 3]))
    assert not named.any()                                                  # no colour word: no block named


def test_table_repainting_matches_pybullets_render_on_another_table():
    """train.repaint_table on one batch of rendered frames of all four scenes, each given its own paint, against
    PyBullet's own render of the same states with those table colours: the same images, exactly, and the table is
    most of each."""
    import train
    paint = torch.tensor([[64, 204, 102], [230, 51, 153], [77, 77, 217], [153, 140, 51]]) / 255  # (4, 3), whole uint8 steps
    rgb, truth = [], []
    for scene, colour in zip(sim.SCENES, paint):
        env = sim.TabletopEnv(scene)
        obs, _ = env.reset(seed=5)
        rgb.append(torch.from_numpy(obs["rgb_static"]).permute(2, 0, 1).float() / 255)
        truth.append(torch.from_numpy(env.camera.render(env.client, colour.tolist())).permute(2, 0, 1).float())
        env.close()
    rgb, truth = torch.stack(rgb), torch.stack(truth)                            # (4, 3, H, W)
    table = torch.tensor([sim.SCENE_LAYOUTS[scene]["table"][:3] for scene in sim.SCENES])
    out = train.repaint_table(rgb, table, paint)
    assert torch.equal((out * 255).round(), truth)                              # exactly PyBullet's pixels
    assert ((truth != rgb * 255).any(1).float().mean((1, 2)) > 0.5).all()       # the table top is most of each frame


def test_overfitting_one_batch():
    torch.manual_seed(0)
    model = small_dtm()
    rgb, tokens = torch.rand(8, 3, 16, 16), torch.randint(1, 10, (8, 4))
    ntraj = torch.cumsum(torch.rand(8, 8, 3) * 0.2, 1) - 0.8  # (B, N, 3) monotone paths in [-1, 1]
    optimiser = torch.optim.Adam(model.parameters(), lr=2e-3)

    def loss():
        torch.manual_seed(1)  # the same diffusion steps k and noise eps every time: one fixed batch of Eq. (6)
        return model.loss(rgb, tokens, ntraj)

    first = loss().item()
    for _ in range(50):
        optimiser.zero_grad()
        loss().backward()
        optimiser.step()
    assert loss().item() < first / 10


def test_load_dtm_rejects_missing_and_foreign_checkpoints(tmp_path):
    with pytest.raises(sim.FileError, match="train.py --stage dtm"):
        dtm.load_dtm(str(tmp_path / "none.pt"))
    (tmp_path / "truncated.pt").write_bytes(b"PK\x03\x04 not a whole file")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        dtm.load_dtm(str(tmp_path / "truncated.pt"))
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="format"):
        dtm.load_dtm(str(tmp_path / "other.pt"))
    torch.save({"format": dtm.CHECKPOINT_FORMAT, "config": {"no_such_field": 1}, "model_kwargs": {}, "model": {}},
               tmp_path / "config.pt")
    with pytest.raises(ValueError, match="another configuration"):
        dtm.load_dtm(str(tmp_path / "config.pt"))


def test_train_dtm_end_to_end_and_reload(tiny_runs, monkeypatch):
    """The README's stage-1 command in miniature (tiny_runs: collect 3 chains, train a few steps, evaluate, save):
    its files, the checkpoint reloaded, and the command's one-line errors."""
    import sim
    import train
    monkeypatch.chdir(tiny_runs)
    for name in ("data/demos_tiny.npz", "runs/dtm_labels.png", "runs/dtm_samples.png"):
        assert (tiny_runs / name).exists(), name
    model, vocab, config, data = dtm.load_dtm(str(tiny_runs / "runs" / "dtm.pt"), "cpu")
    assert data == "data/demos_tiny.npz"  # the policy stage trains on the DTM's own demonstrations
    assert (config.K, config.dim, config.steps, model.n_points) == (10, 32, 3, 16)  # the overrides, and the default
    instruction = sim.TASKS[sim.TASK_NAMES[0]].instructions[0]  # every phrasing sim.py can ask is in the vocabulary
    ntraj = model.sample(torch.rand(2, 3, 64, 64), torch.stack([vocab.encode(instruction)] * 2), steps=4)
    assert ntraj.shape == (2, 16, 3) and ntraj.abs().max() <= 1
    with pytest.raises(ValueError, match="vocabulary"):
        vocab.encode("fly to the moon")
    with pytest.raises(SystemExit, match="unknown config key"):
        train.main(["--stage", "dtm", "--no_such_key=1"])
    with pytest.raises(SystemExit, match=r"prediction must be one of \('epsilon', 'sample'\), got 'x0'"):
        train.main(["--stage", "dtm", "--prediction=x0"])  # a refused value: a one-line error, before any data
    with pytest.raises(SystemExit, match="scenes must be some of"):
        train.main(["--stage", "dtm", "--scenes=A,E"])
    with pytest.raises(SystemExit, match="n_points comes from runs/dtm.pt"):  # set from the DTM, not an option
        train.main(["--stage", "policy", "--n_points=32"])


# ==== policy ====
def _tiny_policy(use_traj=True, **overrides):
    """A very small DTPPolicy (16 px frames) and its vocabulary, in eval mode."""
    from dtm import Vocabulary
    from policy import DTPPolicy, PolicyConfig
    vocab = Vocabulary.build(["open the drawer", "lift the red block"])
    fields = dict(use_traj=use_traj, image_size=16, gripper_size=8, image_dim=16, vocab_size=len(vocab), max_len=vocab.max_len,
                  history=3, n_points=8, dim=32, n_layers=2, n_heads=2, n_img_latents=2, n_traj_latents=2,
                  n_obs_queries=4, video_size=8)
    torch.manual_seed(0)
    return DTPPolicy(PolicyConfig(**{**fields, **overrides})).eval(), vocab


def _policy_inputs(policy, vocab, B=2, seed=1):
    """Random inputs of DTPPolicy.forward: patches (B, H, P, image_dim), hand (B, H, 3, G, G), state (B, H, 7),
    tokens (B, L), ntraj (B, H, N, 3)."""
    c = policy.config
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(B, c.history, 3, c.image_size, c.image_size, generator=g)  # (B, H, 3, I, I)
    hand = torch.rand(B, c.history, 3, c.gripper_size, c.gripper_size, generator=g)  # (B, H, 3, G, G)
    tokens = torch.stack([vocab.encode("open the drawer"), vocab.encode("lift the red block")][:B])  # (B, L)
    return (policy.encode_images(rgb), hand, torch.randn(B, c.history, 7, generator=g), tokens,
            torch.rand(B, c.history, c.n_points, 3, generator=g) * 2 - 1)


def test_policy_shapes_match_the_docstrings():
    from policy import policy_loss
    for use_traj in (True, False):
        policy, vocab = _tiny_policy(use_traj)
        c = policy.config
        patches, hand, state, tokens, ntraj = _policy_inputs(policy, vocab)
        assert patches.shape == (2, c.history, (c.image_size // 8) ** 2, c.image_dim)
        out = policy(patches, hand, state, tokens, ntraj)
        assert out["arm"].shape == (2, c.history, 6) and out["arm"].abs().max() <= 1
        assert out["gripper_logit"].shape == (2, c.history)
        assert out["video"].shape == (2, c.history, 3, c.video_size, c.video_size)
        assert 0 <= out["video"].min() and out["video"].max() <= 1
        assert ("ntraj" in out) == use_traj and (not use_traj or out["ntraj"].shape == (2, c.history, c.n_points, 3))
        action = torch.cat([torch.zeros(2, c.history, 6), torch.ones(2, c.history, 1)], -1)  # (B, H, 7)
        video = torch.rand(2, c.history, 3, c.video_size, c.video_size)
        terms = policy_loss(out, action, video, ntraj, torch.ones(2, c.history, dtype=torch.bool), c)
        assert set(terms) == {"loss", "action", "arm", "gripper", "video"} | ({"traj"} if use_traj else set())
        assert all(v.dim() == 0 and torch.isfinite(v) for v in terms.values())


def test_policy_causal_mask_keeps_the_past_independent_of_the_future():
    policy, vocab = _tiny_policy()
    patches, hand, state, tokens, ntraj = _policy_inputs(policy, vocab)
    out = policy(patches, hand, state, tokens, ntraj)
    # Change every input of the last timestep: its own outputs must change, the earlier ones must not.
    patches2, hand2, state2, ntraj2 = patches.clone(), hand.clone(), state.clone(), ntraj.clone()
    patches2[:, -1] += 1.0
    hand2[:, -1] = 1.0 - hand2[:, -1]
    state2[:, -1] += 1.0
    ntraj2[:, -1] = -ntraj2[:, -1]
    out2 = policy(patches2, hand2, state2, tokens, ntraj2)
    for key in out:
        assert torch.allclose(out[key][:, :-1], out2[key][:, :-1], atol=1e-5), key
        assert not torch.allclose(out[key][:, -1], out2[key][:, -1], atol=1e-4), key


def test_policy_no_token_attends_to_the_query_tokens():
    policy, vocab = _tiny_policy()
    patches, hand, state, tokens, ntraj = _policy_inputs(policy, vocab)
    steps = policy.embed_steps(patches, hand, state, policy.text_encoder(tokens), ntraj)  # (B, H, S, D)
    hidden = policy.transformer(steps)  # (B, H, S, D)
    H, S = steps.shape[1:3]
    n_queries = policy.S - policy.n_inputs  # [TRAJ] x R, [ACT], [OBS] x Q
    assert n_queries == policy.config.n_traj_latents + 1 + policy.config.n_obs_queries
    for slot in range(policy.n_inputs, S):  # perturb one query token of the middle timestep
        perturbed = steps.clone()
        perturbed[:, 1, slot] += 3.0 * torch.randn(perturbed.shape[-1])
        hidden2 = policy.transformer(perturbed)
        changed = (hidden2 - hidden).abs().amax(dim=(0, 3))  # (H, S)
        assert changed[1, slot] > 1e-3  # the query's own output changes ...
        changed[1, slot] = 0
        assert changed.max() < 1e-5, f"slot {slot}: another token attended to it"  # ... and no other output


def test_policy_padding_at_the_segment_start_equals_a_short_history():
    # Training pads windows at the segment start (valid False); PolicyRunner runs the short history instead.
    policy, vocab = _tiny_policy()
    patches, hand, state, tokens, ntraj = _policy_inputs(policy, vocab)
    steps = policy.embed_steps(patches, hand, state, policy.text_encoder(tokens), ntraj)  # (B, H, S, D)
    valid = torch.tensor([[False, True, True], [False, True, True]])
    padded = policy.transformer(steps, valid)[:, 1:]
    padded_garbage = steps.clone()
    padded_garbage[:, 0] = 100.0  # whatever stands in the padding must not matter
    short = policy.transformer(steps[:, 1:])
    assert torch.allclose(padded, short, atol=1e-5)
    assert torch.allclose(policy.transformer(padded_garbage, valid)[:, 1:], short, atol=1e-5)


def test_baseline_ignores_the_trajectory_and_the_dtp_uses_it():
    for use_traj in (False, True):
        policy, vocab = _tiny_policy(use_traj)
        patches, hand, state, tokens, ntraj = _policy_inputs(policy, vocab)
        out_a = policy(patches, hand, state, tokens, ntraj)
        out_b = policy(patches, hand, state, tokens, -ntraj)
        same = torch.allclose(out_a["arm"], out_b["arm"], atol=1e-6)
        assert same == (not use_traj)
        assert not torch.allclose(out_a["arm"], policy(patches, 1 - hand, state, tokens, ntraj)["arm"], atol=1e-4)  # both see the hand
    baseline, _ = _tiny_policy(False)
    assert torch.allclose(baseline(patches, hand, state, tokens, None)["arm"],
                          baseline(patches, hand, state, tokens, ntraj)["arm"])
    assert not hasattr(baseline, "traj_resampler") and baseline.S == policy.S - 2 * policy.config.n_traj_latents
    with pytest.raises(ValueError, match="trajectory"):
        policy(patches, hand, state, tokens, None)


def test_policy_overfits_one_batch():
    from policy import policy_loss
    policy, vocab = _tiny_policy(n_layers=1)
    policy.train()
    c = policy.config
    patches, hand, state, tokens, ntraj = _policy_inputs(policy, vocab)
    g = torch.Generator().manual_seed(2)
    arm = torch.rand(2, c.history, 6, generator=g) * 1.6 - 0.8  # (B, H, 6) in [-0.8, 0.8]
    gripper = torch.tensor([[1.0, -1.0, 1.0], [-1.0, -1.0, 1.0]])[..., None]  # (B, H, 1)
    action = torch.cat([arm, gripper], -1)  # (B, H, 7)
    video = torch.rand(2, c.history, 3, c.video_size, c.video_size, generator=g)
    valid = torch.ones(2, c.history, dtype=torch.bool)
    optimiser = torch.optim.Adam([p for p in policy.parameters() if p.requires_grad], lr=3e-3)
    for step in range(100):
        terms = policy_loss(policy(patches, hand, state, tokens, ntraj), action, video, ntraj, valid, c)
        if step == 0:
            first = {k: v.item() for k, v in terms.items()}
        optimiser.zero_grad()
        terms["loss"].backward()
        optimiser.step()
    out = policy.eval()(patches, hand, state, tokens, ntraj)
    assert terms["arm"].item() < 0.02 * first["arm"] and terms["traj"].item() < 0.05 * first["traj"]
    assert (out["arm"] - arm).abs().max() < 0.05
    assert torch.equal(out["gripper_logit"] > 0, gripper[..., 0] > 0)


def test_policy_runner_and_checkpoint_round_trip(tmp_path):
    from policy import PolicyRunner, load_policy, make_checkpoint
    policy, vocab = _tiny_policy()
    policy.state_encoder.set_stats(np.random.default_rng(0).normal(0.3, 2.0, (50, 7)))
    path = str(tmp_path / "policy.pt")
    torch.save(make_checkpoint(policy, vocab), path)
    loaded, vocab2, config = load_policy(path)
    assert config == policy.config and vocab2.words == vocab.words
    rng = np.random.default_rng(0)
    runners = [PolicyRunner(policy, vocab), PolicyRunner(loaded, vocab2)]
    for runner in runners:
        runner.reset("open the drawer")
    c = policy.config
    traj = rng.uniform(-1, 1, (c.n_points, 3)).astype(np.float32)
    for t in range(c.history + 2):  # more steps than the history holds
        rgb = rng.integers(0, 256, (c.image_size, c.image_size, 3), dtype=np.uint8)
        hand = rng.integers(0, 256, (c.gripper_size, c.gripper_size, 3), dtype=np.uint8)
        state = rng.normal(size=7).astype(np.float32)
        a, b = (r.act(rgb, hand, state, traj if t == 0 else None) for r in runners)
        assert a.shape == (7,) and a.dtype == np.float32 and a[6] in (-1.0, 1.0)
        np.testing.assert_allclose(a, b, atol=1e-5)  # the checkpoint alone rebuilds the same policy
    assert len(runners[0].steps) == c.history
    runners[0].reset("lift the red block")
    assert len(runners[0].steps) == 0 and runners[0].ntraj is None  # GR-1: history cleared per subtask


def test_policy_errors_are_clear(tmp_path):
    from policy import PolicyRunner, load_policy, make_checkpoint, policy_loss
    policy, vocab = _tiny_policy()
    c = policy.config
    runner = PolicyRunner(policy, vocab)
    runner.reset("open the drawer")
    rgb, state = np.zeros((c.image_size, c.image_size, 3), np.uint8), np.zeros(7, np.float32)
    hand = np.zeros((c.gripper_size, c.gripper_size, 3), np.uint8)
    with pytest.raises(ValueError, match="needs a trajectory"):
        runner.act(rgb, hand, state)  # the DTP without a trajectory at the first step of a subtask
    with pytest.raises(ValueError, match="^rgb must be"):
        runner.act(np.zeros((c.image_size + 8, c.image_size, 3), np.uint8), hand, state, np.zeros((c.n_points, 3)))
    with pytest.raises(ValueError, match="^hand must be"):
        runner.act(rgb, np.zeros((c.gripper_size + 8, c.gripper_size, 3), np.uint8), state, np.zeros((c.n_points, 3)))
    with pytest.raises(ValueError, match="^hand must be .* uint8, got .* float32"):
        runner.act(rgb, hand.astype(np.float32), state, np.zeros((c.n_points, 3)))
    with pytest.raises(ValueError, match="^state must be"):
        runner.act(rgb, hand, np.zeros(6), np.zeros((c.n_points, 3)))
    with pytest.raises(ValueError, match="traj must be"):
        runner.act(rgb, hand, state, np.zeros((c.n_points, 2)))  # pixels without heights
    patches, hand, state_b, tokens, ntraj = _policy_inputs(policy, vocab)
    out = policy(patches, hand, state_b, tokens, ntraj)
    video = torch.zeros(2, c.history, 3, c.video_size, c.video_size)
    with pytest.raises(ValueError, match="action must be"):
        policy_loss(out, torch.zeros(2, c.history, 6), video, ntraj, torch.ones(2, c.history, dtype=torch.bool), c)
    with pytest.raises(sim.FileError, match="train.py --stage policy"):
        load_policy(str(tmp_path / "missing.pt"))
    ckpt = make_checkpoint(policy, vocab)
    ckpt["config"]["dim"] = 48  # weights of a 32-wide model under a 48-wide config
    torch.save(ckpt, tmp_path / "mismatch.pt")
    with pytest.raises(sim.FileError, match="another configuration"):
        load_policy(str(tmp_path / "mismatch.pt"))
    ckpt = make_checkpoint(policy, vocab)
    ckpt["config"]["no_such_field"] = 1  # a checkpoint of another version of PolicyConfig
    torch.save(ckpt, tmp_path / "old.pt")
    with pytest.raises(sim.FileError, match="another configuration"):
        load_policy(str(tmp_path / "old.pt"))
    torch.save({"model": {}}, tmp_path / "other.pt")
    with pytest.raises(sim.FileError, match="not a checkpoint of format 'dtp-policy"):
        load_policy(str(tmp_path / "other.pt"))


def test_state_normalisation_keeps_a_small_wobble_small():
    from policy import STD_FLOOR, StateEncoder, state_features
    # Hand-made data: the angles constant (a roll of pi), xyz and the gripper vary.
    rng = np.random.default_rng(0)
    states = np.zeros((200, 7), np.float32)
    states[:, :3] = rng.uniform([0.3, -0.2, 0.05], [0.6, 0.2, 0.3], (200, 3))  # stds 9, 11, 7 cm: above the floor
    states[:, 3], states[:, 6] = np.pi, rng.uniform(0, 0.08, 200)
    enc = StateEncoder(16)
    enc.set_stats(states)
    assert torch.all(enc.std[3:9] == STD_FLOOR)  # the constant angle features get the floor, not ~0
    assert torch.allclose(enc.std[:3], torch.as_tensor(states[:, :3].std(0, ddof=1)), rtol=1e-4)  # positions: their own std
    # A 0.01 rad roll wobble in closed loop moves the normalised features by < 1 sigma.
    wobbled = torch.as_tensor(states[:1]).clone()
    wobbled[0, 3] -= 0.01
    before, after = (state_features(torch.as_tensor(s)) for s in (states[:1], wobbled))
    assert ((after - before) / enc.std).abs().max() < 1.0


def test_policy_windows_stay_inside_one_segment():
    from policy import PolicyConfig
    from train import sample_windows
    # Two hand-made segments of 5 and 3 frames; frame t holds the value t everywhere.
    start = torch.tensor([0] * 5 + [5] * 3)
    end = torch.tensor([5] * 5 + [8] * 3)
    frame = torch.arange(8.0)
    data = {"patches": frame[:, None, None].expand(8, 4, 2).half(), "hand": frame[:, None, None, None].expand(8, 3, 2, 2).to(torch.uint8),
            "state": frame[:, None].expand(8, 7),
            "action": frame[:, None].expand(8, 7), "ntraj": frame[:, None, None].expand(8, 4, 2),
            "video": frame[:, None, None, None].expand(8, 3, 2, 2).to(torch.uint8), "tokens": torch.zeros(8, 3, dtype=torch.long),
            "start": start, "end": end}
    config = PolicyConfig(history=4, n_points=4, n_traj_latents=2, batch_size=64, video_ahead=3)
    b = sample_windows(data, torch.arange(8), config, torch.Generator().manual_seed(0))
    t = b["state"][:, -1, 0].long()  # (B,) the window's last frame
    steps = b["state"][..., 0]  # (B, H) frame of each step
    assert len(set(t.tolist())) == 8  # 64 windows end at every one of the 8 frames
    for i in range(len(t)):
        s, e = start[t[i]].item(), end[t[i]].item()
        n_valid = min(4, t[i].item() - s + 1)
        assert b["valid"][i].tolist() == [False] * (4 - n_valid) + [True] * n_valid  # padding at the start
        assert steps[i, -n_valid:].tolist() == list(range(t[i].item() - n_valid + 1, t[i].item() + 1))
        assert torch.equal(steps[i, :4 - n_valid], torch.full((4 - n_valid,), float(s)))  # padded with the first frame
        # every step is fed its own label p_{t:T} (Sec. III-D), which is also the L_traj target
        assert "ntraj_in" not in b and torch.equal(b["ntraj"][i, :, 0, 0], steps[i])
        assert torch.equal((b["hand"][i, :, 0, 0, 0] * 255).round(), steps[i])  # the gripper camera's frame of each step
        assert torch.equal((b["video"][i, :, 0, 0, 0] * 255).round(), torch.clamp(steps[i] + 3, max=e - 1))


# ==== evaluate ====
def test_count_success_matches_calvin_definition():
    from evaluate import count_success
    # CALVIN: SR@i = fraction of chains with at least i subtasks done. Worked by hand:
    # chains done 0, 1, 5, 3  ->  >=1: 3/4, >=2: 2/4, >=3: 2/4, >=4: 1/4, >=5: 1/4; Avg. Len. = 9/4.
    assert count_success([0, 1, 5, 3]) == [0.75, 0.5, 0.5, 0.25, 0.25]
    assert count_success([5] * 7) == [1.0] * 5
    assert count_success([0, 0]) == [0.0] * 5
    # The Avg. Len. is the mean of the results and also the sum of the SR@i (each chain counted once per level).
    results = [2, 4, 0, 1, 5, 3, 3]
    assert sum(count_success(results)) == pytest.approx(np.mean(results))
    with pytest.raises(ValueError):
        count_success([])


class _CountingEnv:
    """A hand-made environment: every task needs exactly `need[task]` steps (math.inf: impossible)."""
    scene = "A"

    def __init__(self, need):
        self.need, self.resets, self.steps = need, 0, 0

    def reset(self, seed=None, options=None):
        self.resets += 1
        return {"rgb_static": np.zeros((4, 4, 3), np.uint8), "state": np.zeros(7, np.float32)}, {}

    def step(self, action):
        self.steps += 1
        return {"rgb_static": np.zeros((4, 4, 3), np.uint8), "state": np.zeros(7, np.float32)}, 0.0, False, False, {}

    def scene_state(self):
        return {"steps": self.steps}


def test_run_chain_follows_calvin_protocol(monkeypatch):

    class Chain:
        initial_state = {}
        tasks = ["a", "b", "c", "d", "e"]

    env = _CountingEnv({"a": 3, "b": 2, "c": 10**9, "d": 1, "e": 1})
    monkeypatch.setattr(sim, "instruction_for", lambda task, rng: f"do {task}")
    monkeypatch.setattr(sim, "task_success", lambda task, start, now: now["steps"] - start["steps"] >= env.need[task])
    seen = []

    class Agent:
        def reset(self, task, instruction):
            seen.append(instruction)

        def act(self, obs):
            return np.zeros(7, np.float32)

    subtasks = sim.run_chain(env, Chain(), Agent(), seed=0, step_budget=20)
    # a (3 steps) and b (2 steps) succeed; c exhausts its 20-step budget; the chain stops there.
    assert [(s["task"], s["success"], s["steps"]) for s in subtasks] == [("a", True, 3), ("b", True, 2), ("c", False, 20)]
    assert seen == ["do a", "do b", "do c"]
    assert env.resets == 1 and env.steps == 3 + 2 + 20  # one reset per chain, none between subtasks
    # A demonstration follows through: 2 steps more after each success, counted apart from the steps to success.
    subtasks = sim.run_chain(env, Chain(), Agent(), seed=0, step_budget=20, follow_through=2)
    assert [(s["task"], s["success"], s["steps"]) for s in subtasks] == [("a", True, 3), ("b", True, 2), ("c", False, 20)]
    assert env.resets == 2 and env.steps == 25 + (3 + 2) + (2 + 2) + 20  # no follow-through after a failure
    # Success at the budget's last step still follows through, and every step is recorded.
    env.need, record = {"a": 20, "b": 1, "c": 10**9, "d": 1, "e": 1}, {"action": []}
    subtasks = sim.run_chain(env, Chain(), Agent(), seed=0, step_budget=20, record=record, follow_through=5)
    assert [(s["task"], s["success"], s["steps"]) for s in subtasks] == [("a", True, 20), ("b", True, 1), ("c", False, 20)]
    assert len(record["action"]) == (20 + 5) + (1 + 5) + 20


class _Recorder:
    """A stand-in for PolicyRunner: records the trajectory PolicyAgent feeds it at each step."""

    def reset(self, instruction):
        self.fed = []

    def act(self, rgb, hand, state, traj=None):
        self.fed.append(traj)


def _step_from(plan, progress, p_t, opening, deepest=np.inf):
    """One PlanFollower.step along `plan` from the place `progress` (a fractional index), the gripper now at p_t with
    the fingers `opening` m apart, having been down to height `deepest` since the plan was made. Returns
    (p_{t:T}, the gripper's new place)."""
    from evaluate import PlanFollower
    follower = PlanFollower(plan)
    follower.progress, follower.deepest = progress, deepest
    rest = follower.step(np.asarray(p_t), opening)
    return rest, follower.progress


def test_the_plan_follower_follows_the_gripper_forward_along_the_plan():
    from evaluate import PlanFollower
    # A straight level plan along u, 11 points 0.1 apart; the gripper, at index 1 so far, is 0.03 off it, level with
    # index 2.2. Points are (u, v, h): pixel and height.
    line = np.stack([np.linspace(-0.5, 0.5, 11), np.zeros(11), np.zeros(11)], -1)
    rest, progress = _step_from(line, 1.0, [-0.28, 0.03, 0.0], 0.0)
    assert progress == pytest.approx(2.25, abs=0.07)  # candidates are 1/8 point apart
    assert rest.shape == (11, 3) and rest.dtype == np.float32 and np.allclose(rest[0], [-0.28, 0.03, 0.0])  # p_t first
    assert np.allclose(rest[-1], [0.5, 0.0, 0.0]) and np.allclose(rest[1:, 1:], 0.0)
    assert np.all(np.diff(rest[1:, 0]) > 0)  # the rest of the plan, in order, evenly spaced in time
    assert np.allclose(np.diff(rest[1:, 0]), (0.5 - rest[1, 0]) / 9, atol=1e-6)
    # It advances at most WINDOW points a step, even when the gripper is level with a point further on.
    assert _step_from(line, 0.0, line[8], 0.0)[1] == PlanFollower.WINDOW == 2.0
    # The gripper never moves backwards along the plan, even when it is back at the start.
    _, again = _step_from(line, progress, [-0.5, 0.0, 0.0], 0.0)
    assert again == progress
    # Pressing a button: straight down (indices 0-5), then back up through the same points (5-10). Near the
    # start, the gripper is on the way down, not almost done (index 9 is as near, but out of the window).
    press = np.stack([np.zeros(11), np.zeros(11), np.r_[np.linspace(0, -0.5, 6), np.linspace(-0.4, 0, 5)]], -1)
    rest, progress = _step_from(press, 0.0, [0.0, 0.0, -0.1], 0.0)
    assert progress == pytest.approx(1.0) and np.allclose(rest[-1], 0.0)
    assert rest[:, 2].min() < -0.4  # the rest still goes down to the button (resampled, so not exactly -0.5)
    # Nearly down (h = -0.4), the nearest point in the window is on the way up (index 6): a gripper that has not been
    # down at the plan's lowest point (index 5) is held before it, and fed the rest of the press.
    rest, progress = _step_from(press, 4.5, [0.0, 0.0, -0.4], 0.0)
    assert progress <= 5.0 and rest[:, 2].min() < -0.45
    # Once it has been down there (deepest -0.5), it follows the way back up.
    assert _step_from(press, 5.0, [0.0, 0.0, -0.4], 0.0, deepest=-0.5)[1] == pytest.approx(6.0)


def test_a_gripper_that_can_go_no_lower_is_let_past_the_plans_lowest_point():
    """A slider's plan by hand (points (u, v, h)): along at h = 0 (points 0-3), down to the handle (4), a dip below it
    (5, h = -0.3: the plan is too low, as a DTM's can be), then the slide along u at the handle's -0.2
    (6-10). The gripper, closed, cannot go below -0.2. PlanFollower holds its place at the dip until it is down
    there or stalled: held there STALL_STEPS steps without going STALL_M lower."""
    from evaluate import PlanFollower, PolicyAgent
    STALL_STEPS = PlanFollower.STALL_STEPS
    u = np.linspace(-0.5, 0.5, 11)
    plan = np.stack([u, np.zeros(11), np.r_[np.zeros(4), -0.2, -0.3, np.full(5, -0.2)]], -1)  # (11, 3)
    stuck = np.array([u[5] + 0.05, 0.0, -0.2])                      # beside the dip, nearer point 6 than 5
    assert _step_from(plan, 5.0, stuck, 0.0)[1] == 5.0              # not yet down: held at the dip
    follower, places = PlanFollower(plan), []
    follower.progress = 5.0
    for _ in range(STALL_STEPS + 1):                                # stuck there, never going lower
        follower.step(stuck, 0.0)
        places.append(follower.progress)
    assert places[:STALL_STEPS] == [5.0] * STALL_STEPS              # held STALL_STEPS steps, then stalled:
    assert places[STALL_STEPS] == pytest.approx(5.75, abs=0.07)     # let past to the point nearest it
    agent = PolicyAgent(_Recorder(), sim.Camera(64), lambda *_: plan)
    agent.reset("move_slider_right", "move the slider right")
    agent.gripper_point = lambda obs: obs["point"]                  # the gripper's point, given by hand here
    places = []
    for point in list(plan[:5]) + [stuck] * (STALL_STEPS + 3):      # along the plan, then stuck at the handle
        agent.act({"point": np.array(point), "rgb_static": None, "rgb_gripper": None,
                   "state": np.array([0, 0, 0, 0, 0, 0, 0.0], np.float32)})
        places.append(agent.follower.progress)                      # the agent's follower counts the stall
    assert agent.follower.plan is plan                              # made once, at the first step
    held = [i for i, p in enumerate(places) if p >= 4.75]           # steps its place was at the dip or beyond
    first_past = next(i for i, p in enumerate(places) if p > 5.0)
    assert all(places[i] <= 5.0 for i in range(held[0], held[0] + STALL_STEPS))  # held STALL_STEPS steps
    assert first_past <= held[0] + STALL_STEPS + 1                  # then let past


def test_a_gripper_stuck_on_its_plan_gets_a_new_plan_from_where_it_is():
    """PolicyAgent plans again when the gripper has gone under STUCK_POINTS along its plan in STUCK_STEPS steps (a
    policy hovering short of a button), with new noise: a hand-made planner and a policy that holds still. A gripper
    that follows its plan is never stuck."""
    import evaluate
    from evaluate import PlanFollower

    class Still:  # a runner whose policy never moves the arm
        def reset(self, instruction):
            pass

        def act(self, *args, traj=None):
            return np.zeros(7, np.float32)

    camera = sim.Camera(64)
    line = np.stack([np.linspace(-0.5, 0.5, 16), np.zeros(16), np.zeros(16)], -1)  # (N, 3): along u
    obs = {"rgb_static": np.zeros((64, 64, 3), np.uint8), "rgb_gripper": np.zeros((32, 32, 3), np.uint8),
           "state": np.array([0.4, 0.0, 0.1, 0, 0, 0, 0.08], np.float32)}
    calls = []
    agent = evaluate.PolicyAgent(Still(), camera, lambda rgb, text, start, seed: calls.append((start, seed)) or line)
    agent.reset("open_drawer", "open the drawer")
    for _ in range(2 * PlanFollower.STUCK_STEPS + 1):
        agent.act(obs)
    assert [seed for _, seed in calls] == [1, 100_000 + PlanFollower.STUCK_STEPS, 100_000 + 2 * PlanFollower.STUCK_STEPS]
    assert all(np.allclose(start, agent.gripper_point(obs)) for start, _ in calls)  # each from where the gripper is
    follower = PlanFollower(line)  # a gripper moving along the plan, a point every 2 steps, is not stuck
    for i in range(2 * PlanFollower.STUCK_STEPS):
        follower.step(dtm.interpolate_path(line, np.array([min(i / 2, 15.0)]))[0], 0.0)  # closed
        assert not follower.stuck()


def test_an_open_gripper_is_never_handed_the_ascent_of_a_lift():
    from evaluate import PlanFollower
    # A lift by hand, points (u, v, h): across along u (points 0-6), down (6-9), held while the fingers close (9-10:
    # the same point), back up through nearly the same points (10-13, 0.01 to the side). h: 0.1 = 1.25 cm.
    u = np.r_[np.linspace(-0.6, 0.0, 7), np.zeros(4), np.full(3, 0.01)]
    h = np.r_[np.zeros(7), -0.1, -0.2, -0.3, -0.3, -0.2, -0.1, 0.0]
    lift = np.stack([u, np.zeros(14), h], -1)  # (14, 3); its lowest point, the grasp, is index 9
    follower, places = PlanFollower(lift), []
    for gripper in np.stack([np.r_[np.linspace(-0.6, 0.0, 7), np.zeros(3), np.full(3, 0.01)], np.zeros(13),  # along,
                             np.r_[np.zeros(7), -0.05, -0.1, -0.15, -0.2, -0.2, -0.2]], -1):  # down, stuck 1.25 cm above
        rest = follower.step(gripper, 0.08)  # open
        places.append(follower.progress)
        assert follower.progress <= 9.0 and rest[1:, 2].min() <= -0.29  # the rest always goes down to the grasp first
    assert places[-1] == pytest.approx(8.0, abs=0.07)  # on the descent, level with the gripper (index 8 is h = -0.2)
    # Held at the grasp (index 9), the plan point nearest that gripper is on the ascent (index 11): without the gate
    # it would be handed the ascent.
    assert _step_from(lift, 9.0, [0.01, 0.0, -0.2], 0.05, deepest=-0.3)[1] == pytest.approx(11.0, abs=0.07)
    # Fingers closed on the block (0.05 m) 1.25 cm above the plan's grasp: the grasp is done, the ascent follows. Closed
    # on nothing (0.0 m) that high, it has not been down yet: held at the grasp.
    assert _step_from(lift, 9.0, [0.01, 0.0, -0.2], 0.05)[1] == pytest.approx(11.0, abs=0.07)
    assert _step_from(lift, 9.0, [0.01, 0.0, -0.2], 0.0)[1] == 9.0
    # A plan that wiggles back along u at its start (as DTM plans do) still holds an open gripper only at the grasp.
    wiggle = lift.copy()
    wiggle[1, 0] = -0.65
    assert _step_from(wiggle, 1.0, lift[3], 0.08)[1] == pytest.approx(3.0)
    # PolicyAgent reads the gate from the observed opening: open (0.08 m) holds it, closed on a block (0.05 m) not.
    from evaluate import PolicyAgent

    for opening, most in ((0.08, 9.0), (0.05, 13.0)):
        agent = PolicyAgent(_Recorder(), sim.Camera(64), lambda *_: lift)
        agent.reset("lift_red_block_table", "lift the red block")
        agent.gripper_point = lambda obs: obs["point"]  # the gripper's point, given by hand here
        for point in lift[1:]:  # the gripper goes along the plan, a point per step
            agent.act({"point": np.array(point), "rgb_static": None, "rgb_gripper": None,
                       "state": np.array([0, 0, 0, 0, 0, 0, opening], np.float32)})
        assert agent.follower.progress <= most and (agent.follower.progress > 9.0) == (opening < 0.07)
    # Closed at the grasp, it is handed the ascent: from there on, only up.
    rest, progress = _step_from(lift, 9.0, [0.01, 0.0, -0.2], 0.05, deepest=-0.3)
    assert progress == pytest.approx(11.0, abs=0.07) and np.all(np.diff(rest[1:, 2]) >= -1e-6)


def test_the_policy_is_fed_at_test_time_what_it_was_trained_on():
    """An expert's recorded run, as the demonstrations record it: what training feeds the policy at step t (the label
    p_{t:T}, dtm.make_labels) and what PolicyAgent feeds it at test time in the same state (the plan made at the first
    step, followed by its PlanFollower) agree, for a lift (down, grasp, up), a push and a button press (down, up)."""
    from evaluate import PolicyAgent

    env = sim.TabletopEnv("A")
    # The last one starts as a chain's next subtask does: it puts the lifted block down and rises over the same pixels.
    for k, (before, task) in enumerate(((None, "lift_red_block_table"), (None, "push_blue_block_left"), (None, "turn_on_led"),
                                         ("lift_red_block_table", "push_blue_block_left"))):
        obs, _ = env.reset(seed=k, options={"initial_state": _state_for_sequence((task,), k)})
        if before:
            obs = sim.run_subtask(env, sim.Expert(env), before, "", obs, follow_through=sim.FOLLOW_THROUGH)[2]
        record = {"rgb_static": [], "rgb_gripper": [], "state": [], "ee_xyz": []}
        assert sim.run_subtask(env, sim.Expert(env), task, "", obs, record=record, follow_through=sim.FOLLOW_THROUGH)[0]
        T = len(record["state"])
        labels = dtm.make_labels(np.array(record["ee_xyz"]), [0], [T], env.camera.intrinsics, env.camera.extrinsics, 64, 16)
        agent = PolicyAgent(_Recorder(), env.camera, lambda *_: labels[0])
        agent.reset(task, "")
        for t in range(T):
            agent.act({key: values[t] for key, values in record.items()})
        fed = np.array(agent.runner.fed)  # (T, N, 3)
        px = np.linalg.norm(fed[..., :2] - labels[..., :2], axis=-1).mean(-1) * 32  # (T,) pixels apart at each step
        cm = np.abs(fed[..., 2] - labels[..., 2]).mean(-1) * dtm.HEIGHT_RANGE / 2 * 100  # (T,) heights apart, cm
        assert px.mean() < 0.25 and px.max() < 1.0, f"{task}: fed {px.mean():.2f} px (at worst {px.max():.2f}) off the label"
        assert cm.mean() < 0.5 and cm.max() < 2.0, f"{task}: fed {cm.mean():.2f} cm (at worst {cm.max():.2f}) off the label"
    env.close()


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    """The README's first two commands in miniature, run once for the tests below: collect 3 chains, train the
    DTM, the DTP and the baseline a few steps. Returns the folder (holding data/ and runs/)."""
    import train
    folder = tmp_path_factory.mktemp("pipeline")
    old = os.getcwd()
    os.chdir(folder)
    try:
        train.main(["--stage", "dtm", "--device", "cpu", "--n_chains=3", "--steps=3", "--log_every=3", "--val_every=3",
                    "--val_frames=4", "--eval_frames=4", "--K=10", "--dim=32", "--heads=2", "--batch_size=8"])
        for flag in ([], ["--no-traj"]):
            train.main(["--stage", "policy", "--device", "cpu", *flag, "--steps=3", "--log_every=3", "--val_every=3",
                        "--batch_size=8"])
    finally:
        os.chdir(old)
    return folder


def test_the_baseline_recipe_differs_from_the_dtps_only_where_the_config_says():
    """train.policy_config: the baseline's config is the DTP's but for policy.BASELINE_STEPS times the steps and the
    fields of policy.BASELINE_RECIPE, in each preset; explicit overrides set both alike."""
    import dataclasses
    import train
    from policy import BASELINE_RECIPE, BASELINE_STEPS, PRESETS
    for preset in PRESETS:
        dtp, baseline = (dataclasses.asdict(train.policy_config(preset, [], use)) for use in (True, False))
        assert {k for k in dtp if dtp[k] != baseline[k]} == {"steps", *BASELINE_RECIPE}
        assert baseline["steps"] == BASELINE_STEPS * dtp["steps"] > dtp["steps"]
        assert all(baseline[k] == v for k, v in BASELINE_RECIPE.items())
    same = ["--steps=7", "--shift_px=0", "--train_image_encoder=false"]
    assert train.policy_config("tiny", same, False) == train.policy_config("tiny", same, True)


def test_random_shift_moves_each_window_by_one_offset():
    """train.random_shift on a hand-made frame with one bright pixel: every frame of a window moves by the same
    offset, of at most pad pixels, and the pixel keeps its value."""
    import train
    x = torch.zeros(6, 3, 3, 16, 16)
    x[:, :, :, 8, 8] = 1.0                                                    # (B, H, 3, S, S)
    out = train.random_shift(x, 4, torch.Generator().manual_seed(0))
    assert not torch.equal(out, x)                                            # some window moved
    for b in range(6):
        spots = {tuple(torch.nonzero(out[b, h, 0] == 1.0)[0].tolist()) for h in range(3)}
        assert len(spots) == 1                                                # one offset per window
        (v, u), = spots
        assert abs(v - 8) <= 4 and abs(u - 8) <= 4 and out[b].sum() == 9.0


def test_a_dtm_batch_shows_a_handover_sample_its_frame_and_the_next_instruction(tiny_runs):
    """train.prepare_dtm_data + dtm_batch: a handover sample is the previous segment's frame with the next segment's
    instruction and label, trained on only where its chain is; the held-out samples are the frames' own."""
    import train
    demos = sim.load_demonstrations(str(tiny_runs / "data" / "demos_tiny.npz"))
    config = dtm.DTMConfig(n_chains=3)
    data = train.prepare_dtm_data(demos, config, torch.device("cpu"))
    T = len(demos["rgb_static"])
    frame, seg, ntraj = train.handover_samples(demos, config.image_size, config.n_points)
    assert len(frame) == sim.FOLLOW_THROUGH * (len(demos["seg_start"]) - len(np.unique(demos["seg_chain"])))
    idx = np.arange(T, T + len(frame))
    rgb, tokens, label = train.dtm_batch(data, idx)
    np.testing.assert_array_equal((rgb * 255).round().byte().permute(0, 2, 3, 1).numpy(), demos["rgb_static"][frame])
    for row, s in zip(tokens, seg):
        assert torch.equal(row, data["vocab"].encode(str(demos["seg_instruction"][s])))
    np.testing.assert_array_equal(label.numpy(), ntraj)
    held_out_chain = np.isin(demos["seg_chain"][seg], data["val_chains"])
    assert set(data["train"]) >= set(idx[~held_out_chain]) and not set(data["train"]) & set(idx[held_out_chain])
    assert data["val"].max() < T


@pytest.fixture(scope="module")
def evaluated(tiny_runs):
    """The README's third command in miniature on `tiny_runs`, run once for the two tests below: evaluate.py --gif
    for the DTP and the expert, on one chain and on two, and the baseline on one chain (without a GIF: a GIF costs
    seconds). -> {policy: the results evaluate.main returns}"""
    import evaluate
    old = os.getcwd()
    os.chdir(tiny_runs)
    try:
        return {policy: evaluate.main(["--chains", str(n), "--policy", policy, *gif])
                for policy, n, gif in (("dtp", 1, ["--gif", "runs/dtp.gif"]), ("baseline", 1, []),
                                       ("expert", 2, ["--gif", "runs/expert.gif"]))}
    finally:
        os.chdir(old)


def test_readme_pipeline_end_to_end(tiny_runs, evaluated, monkeypatch):
    """The README's commands in miniature, through the same functions the CLI uses: the DTP, the baseline and the
    expert of `tiny_runs` evaluated, their JSON files and pictures."""
    import json
    import evaluate
    tmp_path = tiny_runs
    monkeypatch.chdir(tmp_path)
    for policy, results in evaluated.items():
        with open(tmp_path / "runs" / f"eval_{policy}.json") as f:
            saved = json.load(f)
        n_done = [chain["n_done"] for chain in results["chains"]]
        assert saved["success_rates"] == evaluate.count_success(n_done)
        assert saved["avg_len"] == np.mean(n_done) and saved["n_chains"] == len(n_done)
    assert saved["avg_len"] == 5  # the expert completes its chains
    assert (tmp_path / "runs" / "eval_success.png").exists()
    assert (tmp_path / "runs" / "eval_dtp_trajectories.png").exists()  # the DTM's trajectories were drawn
    with pytest.raises(SystemExit, match="train.py --stage policy"):  # a missing checkpoint says how to make one
        evaluate.main(["--chains", "1", "--runs", "no_such_dir"])
    with pytest.raises(SystemExit, match="baseline"):  # a baseline checkpoint in the DTP's place is refused
        evaluate.main(["--chains", "1", "--runs", str(_baseline_as_dtp(tmp_path))])


def _baseline_as_dtp(tmp_path):
    """A runs folder whose policy.pt is really a baseline checkpoint: evaluate.py must refuse it."""
    import shutil
    folder = tmp_path / "mixed"
    folder.mkdir(exist_ok=True)
    shutil.copy(tmp_path / "runs" / "policy_baseline.pt", folder / "policy.pt")
    shutil.copy(tmp_path / "runs" / "dtm.pt", folder / "dtm.pt")
    return folder


def _tool(name):
    """A script of tools/ as a module (tools/ is not a package: nothing imports it but the tests)."""
    import importlib.util
    spec = importlib.util.spec_from_file_location(name, os.path.join(os.path.dirname(__file__), "tools", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _one_line_exit(fn, *args):
    """Run a command-line main; it must stop with SystemExit whose message is one line (no traceback)."""
    with pytest.raises(SystemExit) as info:
        fn(*args)
    message = str(info.value)
    assert message.startswith("error: ") and "\n" not in message, message
    return message


def test_bad_files_get_a_one_line_error_in_every_command(tiny_runs, tmp_path, monkeypatch):
    """A checkpoint or data file that is truncated, corrupt, of another format or of the other stage: every
    command line (train, evaluate, tools) names the file and says what to do, in one line."""
    import shutil
    import evaluate
    import train
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").mkdir()
    shutil.copytree(tiny_runs / "data", tmp_path / "data")
    good_dtm, good_policy = tiny_runs / "runs" / "dtm.pt", tiny_runs / "runs" / "policy.pt"
    raw = good_dtm.read_bytes()
    cases = {"truncated": raw[: len(raw) // 2], "corrupt": b"\x00not a checkpoint" * 50,
             "other stage": good_policy.read_bytes()}
    for name, content in cases.items():
        (tmp_path / "runs" / "dtm.pt").write_bytes(content)
        shutil.copy(good_policy, tmp_path / "runs" / "policy.pt")
        for command in ([train.main, ["--stage", "policy"]], [evaluate.main, ["--chains", "1"]],
                        [_tool("diagnose").main, ["--chains", "1"]],
                        [_tool("benchmark").main, ["--only", "dtm"]]):
            assert "runs/dtm.pt" in _one_line_exit(*command), name
        shutil.copy(good_dtm, tmp_path / "runs" / "dtm.pt")
        (tmp_path / "runs" / "policy.pt").write_bytes(content if name != "other stage" else raw)
        for command in ([evaluate.main, ["--chains", "1"]], [_tool("diagnose").main, ["--chains", "1"]]):
            assert "runs/policy.pt" in _one_line_exit(*command), name
    # demonstrations: truncated, and of an older format
    data = tmp_path / "data" / "demos_tiny.npz"
    demos = data.read_bytes()
    data.write_bytes(demos[: len(demos) // 3])
    assert "truncated" in _one_line_exit(train.main, ["--stage", "dtm"])
    d = dict(np.load(tiny_runs / "data" / "demos_tiny.npz"))
    np.savez(data, **{**d, "format_version": np.array(sim.FORMAT_VERSION - 1)})
    assert "stale" in _one_line_exit(train.main, ["--stage", "dtm"])
    assert "stale" in _one_line_exit(train.main, ["--stage", "policy"])  # the DTM's data, as the policy reads it


def test_a_non_finite_loss_stops_training_and_keeps_the_checkpoints(tiny_runs, tmp_path, monkeypatch):
    import shutil
    import train
    monkeypatch.chdir(tmp_path)
    shutil.copytree(tiny_runs / "data", tmp_path / "data")
    shutil.copytree(tiny_runs / "runs", tmp_path / "runs")
    before = {name: (tmp_path / "runs" / name).read_bytes() for name in ("dtm.pt", "policy.pt")}
    windows, calls = train.sample_windows, []

    def poisoned(*args):  # the second training batch holds one NaN state
        batch = windows(*args)
        calls.append(1)
        if len(calls) == 2:
            batch["state"][0, -1, 0] = float("nan")
        return batch

    monkeypatch.setattr(train, "sample_windows", poisoned)
    message = _one_line_exit(train.main, ["--stage", "policy", "--steps=5", "--val_every=100", "--batch_size=8"])
    assert "non-finite loss at step 2" in message and "arm nan" in message
    monkeypatch.setattr(train, "sample_windows", windows)
    message = _one_line_exit(train.main, ["--stage", "dtm", "--steps=5", "--lr=1e30", "--K=10", "--dim=32", "--heads=2", "--batch_size=8"])
    assert "non-finite loss at step" in message
    assert {name: (tmp_path / "runs" / name).read_bytes() for name in before} == before  # both checkpoints intact


def test_an_interrupted_run_resumes_to_the_same_weights(tiny_runs, tmp_path, monkeypatch):
    """Stop both stages at step 5 of 6 (the training state was saved after step 4), resume: the final weights equal
    an uninterrupted run's exactly. A resume with another config is refused."""
    import shutil
    import train
    monkeypatch.chdir(tmp_path)
    shutil.copytree(tiny_runs / "data", tmp_path / "data")
    shutil.copytree(tiny_runs / "runs", tmp_path / "runs")
    dtm_args = ["--stage", "dtm", "--steps=6", "--save_every=2", "--val_every=3", "--log_every=3", "--K=10", "--dim=32",
                "--heads=2", "--val_frames=4", "--eval_frames=4", "--batch_size=8"]
    policy_args = ["--stage", "policy", "--steps=6", "--save_every=2", "--val_every=3", "--log_every=3", "--batch_size=8"]
    check = train.check_finite
    for figure in ("save_label_figure", "save_sample_figure"):  # the weights are what is compared; a second a figure
        monkeypatch.setattr(train, figure, lambda *args: None)

    def stop_at_5(step, terms):
        if step == 5:
            raise KeyboardInterrupt
        check(step, terms)
    for args, final in ((dtm_args, "runs/dtm.pt"), (policy_args, "runs/policy.pt")):
        train.main(args)
        whole = torch.load(final, weights_only=False)["model"]
        monkeypatch.setattr(train, "check_finite", stop_at_5)
        with pytest.raises(KeyboardInterrupt):
            train.main(args)
        trained = []
        monkeypatch.setattr(train, "check_finite", lambda step, terms: trained.append(step) or check(step, terms))
        train.main(args + ["--resume"])
        resumed = torch.load(final, weights_only=False)["model"]
        assert trained == [5, 6]  # it carried on after step 4 rather than starting again
        assert all(torch.equal(whole[k], resumed[k]) for k in whole), final
        monkeypatch.setattr(train, "check_finite", check)
    assert "steps 6 -> 8" in _one_line_exit(train.main, policy_args[:1] + ["policy", "--steps=8", "--resume"] + policy_args[3:])


def test_atomic_write_leaves_the_old_file_when_the_write_fails(tmp_path):
    path = tmp_path / "results.json"
    path.write_text("old")

    def broken(tmp):
        open(tmp, "w").write("half of the new")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        sim.atomic_write(str(path), broken)
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["results.json"]  # no temporary file left
    sim.atomic_write(str(path), lambda tmp: open(tmp, "w").write("new"))
    assert path.read_text() == "new"


def test_imports_run_one_way():
    """sim <- dtm <- policy <- {train, evaluate}: a model file imports only the files below it, and no function hides
    an import (an import inside a function to dodge a cycle is a cycle), so importing a model file never imports the
    scripts."""
    import ast
    here = os.path.dirname(os.path.abspath(__file__))
    lower = {"sim": set(), "dtm": {"sim"}, "policy": {"sim", "dtm"}, "train": {"sim", "dtm", "policy"},
             "evaluate": {"sim", "dtm", "policy"}}
    for name, allowed in lower.items():
        tree = ast.parse(open(os.path.join(here, f"{name}.py")).read())
        imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
        imported |= {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
        assert imported & set(lower) == allowed, (name, imported & set(lower))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
                inner = [n for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom))]
                assert not inner, f"{name}.py: an import inside {node.name}"


def test_the_rollout_gif_shows_both_cameras_the_plan_fed_and_the_instruction(tiny_runs, evaluated):
    """evaluate.py --gif on the miniature pipeline: one frame per GIF_EVERY steps of the chain that went furthest,
    the static view (left) with p_{t:T} drawn in yellow for the DTP only, the gripper view (right), a caption strip."""
    import evaluate
    from PIL import Image, ImageSequence
    for policy in ("dtp", "expert"):
        with Image.open(tiny_runs / "runs" / f"{policy}.gif") as gif:
            frames = [np.array(f.convert("RGB")) for f in ImageSequence.Iterator(gif)]
            seconds = sum(f.info["duration"] for f in ImageSequence.Iterator(gif)) / 1000  # PIL merges repeated frames
        if policy == "expert":  # both chains 5/5: the first, every GIF_EVERY-th of its steps, at the control rate
            env = sim.TabletopEnv("A")
            subtasks = sim.run_chain(env, sim.sample_chain(sim.EVAL_SEED_OFFSET), sim.Expert(env), seed=sim.EVAL_SEED_OFFSET)
            shown = -(-sum(s["steps"] for s in subtasks) // evaluate.GIF_EVERY)
            assert seconds == pytest.approx(shown * evaluate.GIF_EVERY / sim.CONTROL_HZ)
        assert frames[0].shape == (evaluate.GIF_SIDE + 18, 2 * evaluate.GIF_SIDE, 3)
        static, caption = np.stack(frames)[:, :evaluate.GIF_SIDE, :evaluate.GIF_SIDE], np.stack(frames)[:, evaluate.GIF_SIDE:]
        yellow = (static[..., 0] > 230) & (static[..., 1] > 200) & (static[..., 2] < 40)
        assert yellow.any() == (policy == "dtp")                           # the plan is drawn only where one is fed
        assert (caption > 200).any() and not (caption[:, :2] > 0).any()    # white text on black, off the edge


def test_the_expert_path_from_a_replayed_state_is_the_path_from_that_state():
    """tools/diagnose.expert_plan given a chain's actions so far (--whole): a second env, reset as the chain was and
    given the same actions, is in the same state as the first (frames, robot state, scene), and the plan it returns
    for the next subtask is the label of the expert playing on from the first env's own state."""
    diagnose = _tool("diagnose")
    seed = sim.EVAL_SEED_OFFSET + 2
    chain, env, replay = sim.sample_chain(seed), sim.TabletopEnv("A"), sim.TabletopEnv("A")
    obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
    rng, actions = np.random.default_rng(0), []
    for _ in range(15):                                                     # wherever a policy may have left the arm
        actions.append(rng.uniform(-1.0, 1.0, 7))
        obs = env.step(actions[-1])[0]
    replayed = replay.reset(seed=seed, options={"initial_state": chain.initial_state})[0]
    for action in actions:
        replayed = replay.step(action)[0]
    assert all(np.array_equal(obs[key], replayed[key]) for key in ("rgb_static", "rgb_gripper", "state"))
    assert replay.scene_state() == env.scene_state()
    task = chain.tasks[1]
    instruction = sim.TASKS[task].instructions[0]
    plan, done, steps, _ = diagnose.expert_plan(replay, chain, seed, task, instruction, 16, actions)
    record = {"ee_xyz": []}
    ok, own_steps, _ = sim.run_subtask(env, sim.Expert(env), task, instruction, obs, record=record,
                                       follow_through=sim.FOLLOW_THROUGH)
    path = np.array(record["ee_xyz"])
    label = dtm.make_labels(path, [0], [len(path)], env.camera.intrinsics, env.camera.extrinsics, env.image_size, 16)[0]
    env.close()
    replay.close()
    assert ok and done and steps == own_steps and np.array_equal(plan, label)


def test_a_stuck_gripper_given_the_expert_path_gets_the_path_from_where_it_is():
    """tools/diagnose.ExpertPathAgent as PolicyAgent's planner: a policy that moves the arm away, then holds still,
    is stuck on its plan; the new plan is the expert's path from where the arm now is: it starts at the gripper's
    own point, and it is not the first plan."""
    diagnose, evaluate = _tool("diagnose"), __import__("evaluate")
    seed = sim.EVAL_SEED_OFFSET + 2

    class Away:  # a runner that moves the arm up and sideways for 10 steps, then holds still, gripper open
        class config:
            n_points = 16

        def reset(self, instruction):
            self.t = 0

        def act(self, *args, traj=None):
            self.t += 1
            return np.array([0.5, 0.5, 0.5, 0, 0, 0, 1.0]) if self.t <= 10 else np.r_[np.zeros(6), 1.0]

    env = sim.TabletopEnv("A")
    agent = diagnose.ExpertPathAgent(Away(), env)
    agent.start_chain(seed)
    chain = sim.sample_chain(seed)
    obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
    agent.reset(chain.tasks[0], sim.TASKS[chain.tasks[0]].instructions[0])
    plans, starts = [], []  # each new plan, and the gripper's point when it was made
    for _ in range(10 + 2 * evaluate.PlanFollower.STUCK_STEPS):
        gripper = agent.agent.gripper_point(obs)
        obs = env.step(agent.act(obs))[0]
        if not plans or agent.agent.follower.plan is not plans[-1]:
            plans.append(agent.agent.follower.plan)
            starts.append(gripper)
    env.close()
    agent.replay.close()
    assert len(plans) >= 2 and not any(np.allclose(plans[0], plan) for plan in plans[1:])
    for plan, start in zip(plans[1:], starts[1:]):  # the replay stood where the chain's arm stood
        np.testing.assert_allclose(plan[0], start, atol=1e-5)


def test_whole_chains_with_the_expert_path_write_evaluate_pys_numbers(tiny_runs, monkeypatch):
    """tools/diagnose.py --trajectory oracle --whole on the miniature pipeline: evaluate.py's fields for the chains."""
    import functools
    import json
    monkeypatch.chdir(tiny_runs)
    # 30 steps a subtask, not 160: the fields are checked, not the success, and each stuck replan replays the chain
    monkeypatch.setattr(sim, "run_chain", functools.partial(sim.run_chain, step_budget=30))
    _tool("diagnose").main(["--trajectory", "oracle", "--whole", "--chains", "1", "--device", "cpu",
                            "--json", "runs/w.json"])
    r = json.loads((tiny_runs / "runs" / "w.json").read_text())
    assert r["n_chains"] == 1 and r["trajectory"] == "oracle" and len(r["success_rates"]) == 5
    assert r["chains"][0]["tasks"] == list(sim.sample_chain(sim.EVAL_SEED_OFFSET).tasks)
    with pytest.raises(SystemExit):                                         # --whole is for the expert's path only
        _tool("diagnose").main(["--whole", "--chains", "1"])
    with pytest.raises(SystemExit):                                         # no chains: an error, not a nan
        _tool("diagnose").main(["--chains", "0"])


def _result(row, policy, seed, rates, avg_len, scene="A"):
    """A hand-made result file of tools/table2.py: the fields the table reads."""
    return {"row": row, "preset": "tiny", "policy": policy, "seed": seed, "train_data": "40 chains, A",
            "eval_scene": scene, "n_chains": 100, "success_rates": rates, "avg_len": avg_len, "commit": "c",
            "per_category": {"lift": {"attempts": 4, "successes": seed + 1, "rate": (seed + 1) / 4}},
            "first_per_category": {"lift": {"attempts": 2, "successes": seed, "rate": seed / 2}}}


def test_the_results_table_is_built_from_result_files(tmp_path):
    import json
    table2 = _tool("table2")
    files = []
    for name, r in {"dtp_s0": _result("A-A", "dtp", 0, [0.8, 0.6, 0.4, 0.2, 0.1], 2.1),
                    "dtp_s1": _result("A-A", "dtp", 1, [0.6, 0.4, 0.2, 0.1, 0.0], 1.3),
                    "baseline_s0": _result("A-A", "baseline", 0, [0.3, 0.1, 0.0, 0.0, 0.0], 0.4)}.items():
        files.append(tmp_path / f"{name}.json")
        files[-1].write_text(json.dumps(r))
    groups = table2.load_results(files)
    table = table2.results_table(groups).splitlines() + table2.results_details(groups).splitlines()
    # by hand: the mean over the two seeds, their min-max in brackets; a single seed's value alone
    assert "| DTP (no pre-training) | 40 chains, A -> A | 0, 1 | 0.700 (0.600-0.800) | 0.500 (0.400-0.600) | " \
           "0.300 (0.200-0.400) | 0.150 (0.100-0.200) | 0.050 (0.000-0.100) | 1.70 (1.30-2.10) |" in table
    assert "| GR-1 baseline (no pre-training) | 40 chains, A -> A | 0 | 0.300 | 0.100 | 0.000 | 0.000 | 0.000 | 0.40 |" in table
    first = lambda prefix: next(i for i, line in enumerate(table) if line.startswith(prefix))  # noqa: E731
    assert first("| GR-1 baseline (no") < first("| DTP (no")  # the baseline first, as in the paper's table
    assert "A-A: DTP Avg. Len. 1.70 / baseline 0.40 = 4.25x" in table
    assert "| DTP (no pre-training) | A-A, A | 1/4 |" in table  # first lifts: 0/2 and 1/2, summed over the seeds
    assert any(line.startswith("| DTP (the paper's) | ABC -> D | - | 0.869 ") for line in table)  # quoted for scale
    assert table2.main(["--table", *map(str, files), "--figure", str(tmp_path / "t.png")])
    assert (tmp_path / "t.png").stat().st_size > 0
    (tmp_path / "bad.json").write_text('{"row": "A-A"}')
    with pytest.raises(SystemExit, match="bad.json is not a result file"):
        table2.main(["--table", str(tmp_path / "bad.json")])


def test_table2_rows_plan_the_papers_settings():
    table2 = _tool("table2")
    jobs = {j.name: j for j in table2.plan_jobs("10pct", "tiny", [0, 1], 100, "/w", threads=2)}
    assert "--n_chains=12" in jobs["dtm"].cmd and jobs["dtm"].threads == 2  # a tenth of the tiny preset's 120 chains
    assert jobs["oracle_s1"].needs == ("dtp_s1",) and "oracle" in jobs["oracle_s1"].cmd  # the expert's path, same policy
    for s in (0, 1):  # each seed: both policies from the row's DTM, each evaluated after its own training
        assert jobs[f"dtp_s{s}"].needs == ("dtm",) and f"--seed={s}" in jobs[f"dtp_s{s}"].cmd
        assert "--no-traj" in jobs[f"baseline_s{s}"].cmd and jobs[f"eval_baseline_s{s}"].needs == (f"baseline_s{s}",)
        assert jobs[f"eval_dtp_s{s}"].cwd == f"/w/seed{s}"
    unseen = {j.name: j for j in table2.plan_jobs("ABC-D", "tiny", [0], 100, "/w", threads=2)}
    assert "--scenes=A,B,C" in unseen["dtm"].cmd and "--n_chains=120" in unseen["dtm"].cmd
    assert all(j.cmd[j.cmd.index("--scene") + 1] == "D" for j in unseen.values() if "--scene" in j.cmd)


def test_table2_jobs_wait_for_their_needs_skip_what_exists_and_stop_at_a_failure(tmp_path, monkeypatch):
    import sys
    import time
    table2 = _tool("table2")
    sleep = time.sleep
    monkeypatch.setattr(time, "sleep", lambda seconds: sleep(seconds / 20))  # its 1 s polls: the order is tested, not the pace
    def write(name, check="True"):  # a job that asserts `check`, then makes its output
        return [sys.executable, "-c", f"import os; assert {check}; open('{name}', 'w').write('x')"]
    out = lambda name: str(tmp_path / name)  # noqa: E731
    (tmp_path / "c").write_text("made by an earlier run")
    jobs = [table2.Job("a", write("a"), str(tmp_path), out("a")),
            table2.Job("b", write("b", "os.path.exists('a')"), str(tmp_path), out("b"), needs=("a",)),
            table2.Job("c", write("c"), str(tmp_path), out("c"))]
    done = []
    table2.run(jobs, 2, lambda job, seconds: done.append(job.name), str(tmp_path / "logs"))
    assert done == ["a", "b"] and (tmp_path / "c").read_text() == "made by an earlier run"  # c was skipped
    failing = [table2.Job("d", write("d", "False"), str(tmp_path), out("d"))]
    with pytest.raises(SystemExit, match="job d failed .*d.log"):
        table2.run(failing, 1, lambda job, seconds: None, str(tmp_path / "logs"))
    assert not (tmp_path / "d").exists()


def test_table2_marks_a_commit_dirty_for_code_changes_not_for_its_own_results(tmp_path, monkeypatch):
    import subprocess
    table2 = _tool("table2")
    git = lambda *a: subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false", *a],  # noqa: E731
                                    cwd=tmp_path, check=True, capture_output=True, text=True).stdout.strip()
    git("init", "-q")
    (tmp_path / "docs" / "results").mkdir(parents=True)
    for name in ("train.py", "docs/results/expert_A.json"):
        (tmp_path / name).write_text("1\n")
    git("add", "-A")
    git("commit", "-qm", "first")
    monkeypatch.setattr(table2, "ROOT", str(tmp_path))
    commit = git("rev-parse", "--short", "HEAD")
    (tmp_path / "docs" / "results" / "expert_A.json").write_text("2\n")   # a row wrote its results
    assert table2.git_commit() == commit
    (tmp_path / "train.py").write_text("2\n")                             # the code changed
    assert table2.git_commit() == commit + "+dirty"


def test_table2_writes_results_the_table_reads(tmp_path):
    import json
    import evaluate
    table2 = _tool("table2")
    jobs = {j.name: j for j in table2.plan_jobs("ABC-D", "tiny", [1], 100, str(tmp_path), threads=1)}
    category = {"lift": {"attempts": 2, "successes": 1, "rate": 0.5}}
    n_done = [3] * 10 + [2] * 10 + [1] * 30 + [0] * 50  # SR@1..5 0.5, 0.2, 0.1, 0, 0; Avg. Len. 0.8
    chains = [{"n_done": n, "tasks": ["lift_red_block_table"] * 5, "success": [True] * n + [False]} for n in n_done]
    made = {"eval_dtp_s1": evaluate.summarise(chains),  # evaluate.py's JSON
            "oracle_s1": {"n_chains": 100, "success_rates": [0.7], "per_category": category,  # tools/diagnose.py's
                          "first_per_category": category},
            "expert": {"n_chains": 100, "success_rates": [1.0] * 5, "avg_len": 5.0, "per_category": category}}
    for name, r in made.items():
        os.makedirs(os.path.dirname(jobs[name].output), exist_ok=True)
        open(jobs[name].output, "w").write(json.dumps(r))
    paths = [table2.write_result(jobs[name], "ABC-D", "tiny", {"dtm": 1}, str(tmp_path / "results"), {"commit": "c"})
             for name in made]
    assert sorted(os.path.basename(p) for p in paths) == ["expert_D.json", "tiny_ABC-D_dtp_expert_path_s1.json",
                                                          "tiny_ABC-D_dtp_s1.json"]
    assert "chains" not in json.loads(open(paths[0]).read())  # small files: no per-chain lists
    table = table2.results_table(table2.load_results(paths))
    assert "| DTP (no pre-training) | 120 chains, ABC -> D | 1 | 0.500 | 0.200 | 0.100 | 0.000 | 0.000 | 0.80 |" in table
    assert "| DTP given the expert's path (first subtasks) | 120 chains, ABC -> D | 1 | 0.700 | - | - | - | - | - |" in table
    assert "| scripted expert (upper bound) | -> D | - | 1.000 |" in table
    first = table2.results_details(table2.load_results(paths)).splitlines()
    assert "| DTP (no pre-training) | ABC-D, D | 50/100 |" in first  # the chains' first subtasks: 50 of 100 lifts
    assert "| DTP given the expert's path (first subtasks) | ABC-D, D | 1/2 |" in first  # its own per_category


def test_the_readme_table_is_the_table_command_on_docs_results():
    import glob
    table2 = _tool("table2")
    here = os.path.dirname(os.path.abspath(__file__))
    readme = open(os.path.join(here, "README.md")).read()
    start, end = "<!-- table2: python tools/table2.py --table docs/results/tiny_*.json docs/results/expert_*.json -->", \
        "<!-- /table2 -->"
    assert start in readme and end in readme, "the README's results table lost its markers"
    shown = readme.split(start)[1].split(end)[0].strip()
    files = sorted(glob.glob(os.path.join(here, "docs", "results", "tiny_*.json"))) + \
        sorted(glob.glob(os.path.join(here, "docs", "results", "expert_*.json")))
    assert shown == table2.results_table(table2.load_results(files)), "rebuild the README's table from docs/results/"


def test_shift_with_labels_moves_the_label_with_the_renderers_pixels():
    """train.shift_with_labels on PyBullet's segmentation of a small sphere: after the shift the sphere's centroid is
    still at its label's pixel (within half a pixel), the named mask moved alike, the heights unchanged."""
    import train
    camera = sim.Camera(64)
    client = pybullet.connect(pybullet.DIRECT)
    vis = pybullet.createVisualShape(pybullet.GEOM_SPHERE, radius=0.04, physicsClientId=client)
    ball = pybullet.createMultiBody(0, -1, vis, [0, 0, 0], physicsClientId=client)
    rng, generator = np.random.default_rng(0), torch.Generator().manual_seed(0)
    for _ in range(8):
        xyz = rng.uniform([0.4, -0.2, 0.0], [0.65, 0.2, 0.2])  # central: a 4 px shift keeps it in view
        pybullet.resetBasePositionAndOrientation(ball, xyz, [0, 0, 0, 1], physicsClientId=client)
        _, seg = camera.render(client, (0, 0, 0), segmentation=True)
        mask = torch.from_numpy(seg == ball)[None]                                   # (1, 64, 64)
        rgb = mask[:, None].float().expand(1, 3, 64, 64)
        label = torch.from_numpy(dtm.plan_points(xyz, camera.intrinsics, camera.extrinsics, 64)).float()
        ntraj = label.expand(1, 4, 3)
        out, moved, named, own = train.shift_with_labels(rgb, ntraj, mask, rgb, 4, generator)
        rows, cols = np.nonzero(out[0, 0].numpy() > 0.5)
        centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
        np.testing.assert_allclose(dtm.denormalise_pixels(moved[0, 0].numpy(), 64), centroid, atol=0.5)
        assert torch.equal(named, out[:, 0] > 0.5) and torch.equal(own, out)
        assert torch.equal(moved[..., 2], ntraj[..., 2])
    pybullet.disconnect(client)


def test_plan_errors_leave_out_the_starts_the_expert_fails_from(capsys):
    """A hand-made table: first starts 1 and 3 px, later 2 and 4 px, and a later start whose expert path fails the
    subtask (the arm never moved: no reference), left out of the means and named."""
    rows = [{"k": 0, "task": "open_drawer", "ade": 1.0, "fde": 0.5, "expert_done": True},
            {"k": 0, "task": "turn_on_led", "ade": 3.0, "fde": 1.5, "expert_done": True},
            {"k": 1, "task": "move_slider_left", "ade": 2.0, "fde": 1.0, "expert_done": True},
            {"k": 2, "task": "lift_red_block_table", "ade": 4.0, "fde": 3.0, "expert_done": True},
            {"k": 3, "task": "close_drawer", "ade": 26.0, "fde": 45.0, "expert_done": False}]
    ade = _tool("diagnose").print_plan_errors(rows)
    assert ade == {"first subtasks": 2.0, "later subtasks": 3.0}
    out = capsys.readouterr().out
    assert "1.50x" in out and "left out: 1 starts" in out and "close_drawer at 3" in out


def test_plan_error_is_zero_for_the_expert_path_and_counts_every_subtask_start(tiny_runs, monkeypatch):
    """tools/diagnose.py --plan-error's agent: planned by the expert's own path from the replayed state, every subtask
    start measures 0 px; one row per subtask attempted, indexed by its place in the chain."""
    import functools
    evaluate = __import__("evaluate")
    monkeypatch.chdir(tiny_runs)
    monkeypatch.setattr(sim, "run_chain", functools.partial(sim.run_chain, step_budget=30))  # rows checked, not success
    env, own = evaluate.make_agent("dtp", scene="A", runs_dir="runs", device=torch.device("cpu"))
    agent = _tool("diagnose").PlanErrorAgent(own.runner, env, planner=None)
    agent.dtm_planner = agent.expert_path                                   # a perfect planner
    n_done = agent.play(env, 1, sim.EVAL_SEED_OFFSET)["chains"][0]["n_done"]
    assert [r["k"] for r in agent.rows] == list(range(min(n_done + 1, 5)))
    assert [r["task"] for r in agent.rows] == list(sim.sample_chain(sim.EVAL_SEED_OFFSET).tasks[:len(agent.rows)])
    assert max(max(r["ade"], r["fde"]) for r in agent.rows) < 1e-6
    with pytest.raises(SystemExit):                                         # the baseline has no plans to measure
        _tool("diagnose").main(["--plan-error", "--policy", "baseline", "--chains", "1"])
