"""Tests for dtp: each checks the code against a reference outside it (PyBullet's renderer, the DDPM
closed forms, CALVIN's metric definition, hand-made cases).   Run: python -m pytest -q test_dtp.py
"""
import numpy as np
import pytest
import torch


# ==== sim ====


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
    assert labels.shape == (40, 8, 2) and labels.dtype == np.float32
    uv = dtm.denormalise_pixels(labels.astype(np.float64), 64)
    pa, pb = dtm.project_points(a, K, E), dtm.project_points(b, K, E)
    direction = (pb - pa) / np.linalg.norm(pb - pa)
    for t in range(29):
        np.testing.assert_allclose(uv[t, 0], dtm.project_points(ee[t], K, E), atol=1e-4)  # starts at the current pixel
        np.testing.assert_allclose(uv[t, -1], pb, atol=1e-4)  # ends at the segment's end, not beyond
        off_line = (uv[t] - pa) @ np.array([-direction[1], direction[0]])  # (N,) distance from the image line
        assert np.abs(off_line).max() < 1e-3
        assert np.all(np.diff((uv[t] - pa) @ direction) > 0)  # ordered from the current pixel to the end
    np.testing.assert_allclose(uv[30:], np.broadcast_to(pb, (10, 8, 2)), atol=1e-4)  # still segment: one point


def test_vocabulary_pads_and_rejects_unknown_words():
    vocab = dtm.Vocabulary.build(["open the drawer", "push the red block left"])
    tokens = vocab.encode("open the drawer")
    assert tokens.shape == (vocab.max_len,) == (5,) and tokens[3:].tolist() == [0, 0]
    assert dtm.Vocabulary.from_dict(vocab.to_dict()).encode("push the red block left").tolist() == \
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

    def forward(self, nx_k, k, cond):
        abar = self.abar[k][:, None, None]
        return (nx_k - abar.sqrt() * self.x0) / (1 - abar).sqrt()


def small_dtm(**kw):
    args = dict(image_size=16, vocab_size=10, max_len=4, n_points=8, dim=32, layers=2, heads=2, K=50)
    return dtm.DiffusionTrajectoryModel(**{**args, **kw})


def test_oracle_eps_makes_both_samplers_return_x0():
    torch.manual_seed(0)
    model = small_dtm().eval()
    x0 = torch.rand(3, 8, 2) * 1.8 - 0.9  # (B, N, 2) inside [-1, 1]
    model.denoiser = OracleDenoiser(x0, model.scheduler)
    rgb, tokens = torch.rand(3, 3, 16, 16), torch.ones(3, 4, dtype=torch.long)
    np.testing.assert_allclose(model.sample(rgb, tokens, method="ddpm"), x0, atol=1e-4)  # K stochastic steps
    for steps in (1, 10, 50):
        # float32: the first DDIM step divides by sqrt(abar_{K-1}) ~ 1e-3, so 1e-7 rounding becomes ~1e-4
        np.testing.assert_allclose(model.sample(rgb, tokens, method="ddim", steps=steps), x0, atol=1e-3)
    with pytest.raises(ValueError, match="ddim"):
        model.sample(rgb, tokens, method="ddpm", steps=10)


def test_denoiser_is_causal_over_points():
    torch.manual_seed(0)
    den = small_dtm().denoiser.eval()
    nx, k, cond = torch.randn(2, 8, 2), torch.tensor([3, 40]), torch.randn(2, 1 + 4, 32)
    j = 5
    perturbed = nx.clone()
    perturbed[:, j] += 1.0
    with torch.no_grad():
        out, out_perturbed = den(nx, k, cond), den(perturbed, k, cond)
    np.testing.assert_allclose(out[:, :j], out_perturbed[:, :j], atol=1e-6)  # the past does not see point j
    assert (out[:, j:] - out_perturbed[:, j:]).abs().amin(-1).amin(0).gt(1e-4).all()  # point j and later do


def test_overfitting_one_batch():
    torch.manual_seed(0)
    model = small_dtm()
    rgb, tokens = torch.rand(8, 3, 16, 16), torch.randint(1, 10, (8, 4))
    ntraj = torch.cumsum(torch.rand(8, 8, 2) * 0.2, 1) - 0.8  # (B, N, 2) monotone paths in [-1, 1]
    optimiser = torch.optim.Adam(model.parameters(), lr=2e-3)

    def loss():
        torch.manual_seed(1)  # the same diffusion steps k and noise eps every time: one fixed batch of Eq. (6)
        return model.loss(rgb, tokens, ntraj)

    first = loss().item()
    for _ in range(200):
        optimiser.zero_grad()
        loss().backward()
        optimiser.step()
    assert loss().item() < first / 10


def test_load_dtm_rejects_missing_and_foreign_checkpoints(tmp_path):
    with pytest.raises(FileNotFoundError, match="train.py --stage dtm"):
        dtm.load_dtm(str(tmp_path / "none.pt"))
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="format"):
        dtm.load_dtm(str(tmp_path / "other.pt"))
    torch.save({"format": dtm.CHECKPOINT_FORMAT, "config": {"no_such_field": 1}, "model_kwargs": {}, "model": {}},
               tmp_path / "config.pt")
    with pytest.raises(ValueError, match="another configuration"):
        dtm.load_dtm(str(tmp_path / "config.pt"))


def test_train_dtm_end_to_end_and_reload(tmp_path, monkeypatch):
    """The README's stage-1 command in miniature: collect 3 chains, train a few steps, evaluate, save, reload."""
    import sim
    import train
    monkeypatch.chdir(tmp_path)
    train.main(["--stage", "dtm", "--device", "cpu", "--n_chains=3", "--steps=5", "--log_every=5", "--val_every=5",
                "--val_frames=8", "--eval_frames=8", "--K=20", "--dim=32", "--heads=2"])
    assert (tmp_path / "data" / "demos_tiny.npz").exists() and (tmp_path / "runs" / "dtm_samples.png").exists()
    model, vocab, config = dtm.load_dtm(str(tmp_path / "runs" / "dtm.pt"), "cpu")
    assert (config.K, config.dim, model.n_points) == (20, 32, 16)
    instruction = sim.TASKS[sim.TASK_NAMES[0]].instructions[0]  # every phrasing sim.py can ask is in the vocabulary
    ntraj = model.sample(torch.rand(2, 3, 64, 64), torch.stack([vocab.encode(instruction)] * 2), steps=4)
    assert ntraj.shape == (2, 16, 2) and ntraj.abs().max() <= 1
    with pytest.raises(ValueError, match="vocabulary"):
        vocab.encode("fly to the moon")
    with pytest.raises(SystemExit, match="unknown config key"):
        train.main(["--stage", "dtm", "--no_such_key=1"])


# ==== policy ====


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
        return {"rgb": np.zeros((4, 4, 3), np.uint8), "state": np.zeros(7, np.float32)}, {}

    def step(self, action):
        self.steps += 1
        return {"rgb": np.zeros((4, 4, 3), np.uint8), "state": np.zeros(7, np.float32)}, 0.0, False, False, {}

    def scene_state(self):
        return {"steps": self.steps}


def test_run_chain_follows_calvin_protocol(monkeypatch):
    import evaluate
    import sim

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

    result = evaluate.run_chain(env, Chain(), Agent(), chain_seed=0, step_budget=20)
    # a (3 steps) and b (2 steps) succeed; c exhausts its 20-step budget; the chain stops there.
    assert result["n_done"] == 2 and result["success"] == [True, True, False]
    assert seen == ["do a", "do b", "do c"]
    assert env.resets == 1 and env.steps == 3 + 2 + 20  # one reset per chain, none between subtasks
