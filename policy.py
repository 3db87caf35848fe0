r"""Stage 2 (paper Section III-D): the Diffusion Trajectory-guided Policy, a GR-1-style causal transformer, with its
loss (Eq. 7), PolicyConfig and presets, the checkpoint loader and the closed-loop PolicyRunner. In: instruction l, the
subtask's last h frames o of both cameras and states s (as GR-1), and p_{t:T}: N points (u, v, h) in [-1, 1] from the
gripper on, the recorded path's rest in training (dtm.make_labels), the DTM's plan at test time.

    pi(l, o_{t-h:t}, s_{t-h:t}, p_{t:T}) -> a_t  (+ the predictions of L_traj and L_video)             (Eq. 1)

    python train.py --stage policy            # train the DTP -> runs/policy.pt  (--no-traj: the baseline)

Token layout of one timestep (GR-1's), S tokens: inputs | queries; * only when use_traj (the DTP); h timesteps are
flattened in order. Our reading of "[TRAJ] before [ACT]" (Sec. III-D), given GR-1's rule that no token attends to a
query: [ACT] reads the trajectory via the [traj] latents, and L_traj on [TRAJ] trains the resampler making them.
    [lang] [state] [static x M] [hand x M] [traj x R]* | [TRAJ x R]* [ACT] [OBS x Q]

Attention mask over the flattened sequence ('#': the row's query position may attend to the column's key position):
    row \ column   t-1 inputs  t-1 queries  t inputs  t queries
    t-1 inputs     ####        ....         ....      ....        causal across timesteps; inside a timestep the
    t-1 queries    ####        \...         ....      ....        input tokens see each other (GR-1), and every
    t   inputs     ####        ....         ####      ....        query token sees the inputs of its own and all
    t   queries    ####        ....         ####      \...        earlier timesteps, plus itself ('\'), nothing else.

Shape letters: B batch, H history steps (the paper's h), S tokens per step, P patch tokens, M image latents, N points,
R trajectory latents, Q [OBS] queries, L instruction tokens, D width, I image side, G gripper image side, V video side.
"""
import dataclasses
import math
from collections import deque

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from dtm import POINT_DIM, Attention, Block, ImageEncoder, TextEncoder, Vocabulary, mlp, read_checkpoint, require
from sim import FileError

CHECKPOINT_FORMAT = "dtp-policy-5"  # bump when the checkpoint layout changes; load_policy refuses other versions
STATE_FEATURES = 10  # xyz, sin and cos of the 3 Euler angles, gripper opening (see state_features)
STD_FLOOR = 0.05  # smallest std the state normalisation divides by (StateEncoder.set_stats)


@dataclasses.dataclass
class PolicyConfig:
    use_traj: bool = True  # True: the DTP (trajectory tokens + [TRAJ] queries); False: the GR-1 baseline
    image_size: int = 64  # I, side of the static-camera frames (set from the data when training)
    gripper_size: int = 32  # G, side of the gripper-camera frames (set from the data when training)
    image_dim: int = 64  # width of the frozen image encoder's patch tokens (set from the DTM checkpoint)
    vocab_size: int = 64  # words in the instruction vocabulary incl. padding (set from the Vocabulary)
    max_len: int = 12  # L, instruction tokens (set from the Vocabulary)
    history: int = 4  # H, timesteps the transformer sees (GR-1 uses 10; fewer is faster on a CPU)
    n_points: int = 16  # N, trajectory points of p_{t:T} (must match the labels of dtm.make_labels)
    dim: int = 64  # D, width of every token
    n_layers: int = 2  # transformer blocks
    n_heads: int = 4  # attention heads (dim must be divisible by it)
    n_img_latents: int = 4  # M, perceiver-resampler latents per frame
    n_traj_latents: int = 4  # R, diffusion-trajectory-resampler latents and [TRAJ] queries per step
    n_obs_queries: int = 4  # Q, [OBS] queries; each predicts one square patch of the future frame
    shift_px: int = 0  # training: each window's frames shifted by up to this many pixels (DrQ), the hand camera's by half
    train_image_encoder: bool = False  # training: the static camera's encoder trained with the policy, not frozen
    huber_beta: float = 0.05  # smooth-L1 beta of L_action (torch's default 1.0 averages the expert's sharp turns)
    video_size: int = 16  # V, side of the predicted future frame (GR-1 predicts a full frame; low-res here)
    video_ahead: int = 3  # the [OBS] queries predict the static frame this many steps ahead
    w_traj: float = 1.0  # weight of L_traj in Eq. (7)
    w_action: float = 1.0  # weight of L_action in Eq. (7)
    w_video: float = 1.0  # weight of L_video in Eq. (7)
    batch_size: int = 32  # windows per optimiser step
    steps: int = 1500  # optimiser steps
    lr: float = 1e-3  # peak AdamW learning rate (cosine decay after a linear warm-up)
    warmup: int = 100  # linear warm-up steps
    weight_decay: float = 0.01  # AdamW weight decay
    val_fraction: float = 0.1  # fraction of chains held out for the validation action error
    log_every: int = 100  # steps between log lines
    val_every: int = 500  # steps between validation passes
    save_every: int = 500  # steps between saves of the whole training state (runs/<stage>_resume.pt, for --resume)
    seed: int = 0  # seed of initialisation and batch sampling (the same for DTP and baseline)

    def __post_init__(self):
        for name in ("image_size", "gripper_size", "image_dim", "vocab_size", "max_len", "history", "n_points", "dim", "n_layers",
                     "n_heads", "n_img_latents", "n_traj_latents", "n_obs_queries", "video_size", "batch_size",
                     "steps", "log_every", "val_every", "save_every"):
            require(getattr(self, name) >= 1, f"PolicyConfig.{name} must be >= 1, got {getattr(self, name)}")
        require(self.dim % self.n_heads == 0, f"PolicyConfig.dim ({self.dim}) must be divisible by n_heads ({self.n_heads})")
        require(self.n_points % self.n_traj_latents == 0, f"PolicyConfig.n_points ({self.n_points}) must be divisible "
                f"by n_traj_latents ({self.n_traj_latents}): each [TRAJ] query predicts N / R points")
        side = math.isqrt(self.n_obs_queries)
        require(side * side == self.n_obs_queries and self.video_size % side == 0, f"PolicyConfig.n_obs_queries "
                f"({self.n_obs_queries}) must be a square whose side divides video_size ({self.video_size}): each [OBS] "
                f"query predicts one patch")
        require(self.image_size % self.video_size == 0,
                f"PolicyConfig.video_size ({self.video_size}) must divide image_size ({self.image_size})")
        require(0 < self.val_fraction < 1, f"PolicyConfig.val_fraction must be in (0, 1), got {self.val_fraction}")
        require(min(self.video_ahead, self.warmup, self.shift_px) >= 0, f"PolicyConfig: video_ahead ({self.video_ahead}), "
                f"warmup ({self.warmup}) and shift_px ({self.shift_px}) must be >= 0")
        require(self.huber_beta > 0 and self.lr > 0,
                f"PolicyConfig: huber_beta ({self.huber_beta}) and lr ({self.lr}) must be > 0")


PRESETS = {"tiny": {}}  # as dtm.DTM_PRESETS
BASELINE_STEPS = 4  # x the DTP's steps for the baseline: from pixels and words it converges slower than from a plan
BASELINE_RECIPE = dict(shift_px=4, train_image_encoder=True)  # the baseline's own recipe, chosen on validation chains


def state_features(state):
    """(..., 7) xyz, Euler xyz, gripper -> (..., 10), angles as sin and cos: continuous at +-pi."""
    euler = state[..., 3:6]
    return torch.cat([state[..., :3], torch.sin(euler), torch.cos(euler), state[..., 6:]], -1)  # (..., 10)


# ---- building blocks (attention, Block and mlp are dtm's) ----
class PerceiverResampler(nn.Module):
    """Flamingo's: n_latents learned latents attend to the tokens (B, X, D) and themselves -> (B, n_latents, D)."""

    def __init__(self, *, dim, n_latents, n_heads):
        super().__init__()
        self.latents = nn.Parameter(0.02 * torch.randn(n_latents, dim))
        self.ln_x, self.ln_latents = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, n_heads)
        self.ln2, self.mlp = nn.LayerNorm(dim), mlp(dim)

    def forward(self, x):
        latents = self.latents.expand(x.shape[0], -1, -1)  # (B, n_latents, D)
        nl = self.ln_latents(latents)
        latents = latents + self.attn(nl, context=torch.cat([self.ln_x(x), nl], 1))
        return latents + self.mlp(self.ln2(latents))  # (B, n_latents, D)


class TrajectoryResampler(nn.Module):
    """The diffusion trajectory resampler (Sec. III-D). Not in the paper: each point also sees its offset from p_t."""

    def __init__(self, *, dim, n_points, n_latents, n_heads):
        super().__init__()
        self.point = nn.Linear(2 * POINT_DIM, dim)
        self.pos = nn.Parameter(0.02 * torch.randn(n_points, dim))  # which of the N points (time along the path)
        self.resampler = PerceiverResampler(dim=dim, n_latents=n_latents, n_heads=n_heads)

    def forward(self, ntraj):
        """ntraj (B, N, 3) normalised points p_{t:T} -> (B, R, D) latents."""
        points = torch.cat([ntraj, 4.0 * (ntraj - ntraj[:, :1])], -1)  # (B, N, 6); x4: displacements are small
        return self.resampler(self.point(points) + self.pos)  # (B, R, D)


class StateEncoder(nn.Module):
    """Robot state s_t (7: xyz, Euler, gripper) -> one token after the dataset's normalisation (an MLP, as GR-1)."""

    def __init__(self, dim):
        super().__init__()
        self.register_buffer("mean", torch.zeros(STATE_FEATURES))  # set by set_stats from the training frames
        self.register_buffer("std", torch.ones(STATE_FEATURES))
        self.net = nn.Sequential(nn.Linear(STATE_FEATURES, dim), nn.GELU(), nn.Linear(dim, dim))

    def set_stats(self, states):
        """states (T, 7): the training frames; stored in the checkpoint with the weights."""
        features = state_features(torch.as_tensor(states, dtype=torch.float32))  # (T, 10)
        self.mean.copy_(features.mean(0))
        self.std.copy_(features.std(0).clamp(min=STD_FLOOR))  # angles' sin, cos hardly vary: raw std magnifies jitter

    def forward(self, state):
        nstate = (state_features(state) - self.mean) / self.std  # (..., 10)
        return self.net(nstate)  # (..., D)


# ---- the policy ----
class DTPPolicy(nn.Module):
    """The Diffusion Trajectory-guided Policy (use_traj=True) or the GR-1 baseline (use_traj=False)."""

    def __init__(self, config):
        super().__init__()
        self.config = c = config
        D = c.dim
        # No MAE/CLIP weights can be downloaded: the vision encoder is the DTM's (the baseline trains it), text is new.
        self.image_encoder = ImageEncoder(image_size=c.image_size, dim=c.image_dim).requires_grad_(c.train_image_encoder)
        self.image_proj = nn.Linear(c.image_dim, D)
        # No stage-1 encoder for the gripper camera: its own trains here; one perceiver resampler for both (GR-1).
        self.hand_encoder = ImageEncoder(image_size=c.gripper_size, dim=D)
        self.image_resampler = PerceiverResampler(dim=D, n_latents=c.n_img_latents, n_heads=c.n_heads)
        self.text_encoder = TextEncoder(vocab_size=c.vocab_size, dim=D, max_len=c.max_len, heads=c.n_heads)
        self.state_encoder = StateEncoder(D)
        self.act_query = nn.Parameter(0.02 * torch.randn(1, D))
        self.obs_queries = nn.Parameter(0.02 * torch.randn(c.n_obs_queries, D))
        R = c.n_traj_latents if c.use_traj else 0
        if c.use_traj:
            self.traj_resampler = TrajectoryResampler(dim=D, n_points=c.n_points, n_latents=R, n_heads=c.n_heads)
            self.traj_queries = nn.Parameter(0.02 * torch.randn(R, D))
            self.traj_head = nn.Linear(D, POINT_DIM * c.n_points // R)  # each [TRAJ] query -> N / R points
        self.n_inputs = 2 + 2 * c.n_img_latents + R  # slots [lang] [state] [static x M] [hand x M] [traj x R], queries
        self.traj_slots = slice(self.n_inputs, self.n_inputs + R)
        self.act_slot = self.n_inputs + R
        self.obs_slots = slice(self.act_slot + 1, self.act_slot + 1 + c.n_obs_queries)
        self.S = self.act_slot + 1 + c.n_obs_queries
        self.step_pos = nn.Parameter(0.02 * torch.randn(c.history, D))  # which timestep of the history
        self.slot_pos = nn.Parameter(0.02 * torch.randn(self.S, D))  # which token of a timestep (its type)
        self.blocks = nn.ModuleList(Block(D, c.n_heads) for _ in range(c.n_layers))
        self.ln_f = nn.LayerNorm(D)
        self.action_head = nn.Sequential(nn.Linear(D, D), nn.GELU(), nn.Linear(D, 7))  # 6 arm dims + gripper logit
        self.patch = c.video_size // math.isqrt(c.n_obs_queries)
        self.video_head = nn.Linear(D, 3 * self.patch ** 2)  # each [OBS] query -> one patch of the future frame
        self.register_buffer("mask", self.attention_mask(c.history), persistent=False)

    def attention_mask(self, H):
        """(H*S, H*S) bool, True = row may attend to column: the picture in the module docstring."""
        step = torch.arange(H * self.S) // self.S  # (H*S,) timestep of each token
        is_query = (torch.arange(H * self.S) % self.S) >= self.n_inputs  # (H*S,)
        causal = step[None, :] <= step[:, None]  # (H*S, H*S)
        return (causal & ~is_query[None, :]) | torch.eye(H * self.S, dtype=torch.bool)

    @torch.no_grad()
    def encode_images(self, rgb):
        """The vision encoder (frozen for the DTP): rgb (..., 3, I, I) float in [0, 1] -> patch tokens (..., P, image_dim)."""
        return self.image_encoder(rgb.flatten(0, -4)).view(*rgb.shape[:-3], -1, self.config.image_dim)

    def embed_steps(self, patches, hand, state, lang, ntraj=None):
        """patches (B, H, P, image_dim) of encode_images; hand (B, H, 3, G, G) in [0, 1]; state (B, H, 7); lang (B, D);
        ntraj (B, H, N, 3) p_{t:T} or None -> (B, H, S, D), before the step/slot embeddings (PolicyRunner caches it)."""
        (B, H), D = patches.shape[:2], self.config.dim
        img = self.image_resampler(self.image_proj(patches.flatten(0, 1))).view(B, H, -1, D)  # (B, H, M, D)
        hand = self.image_resampler(self.hand_encoder(hand.flatten(0, 1))).view(B, H, -1, D)  # (B, H, M, D)
        lang = lang[:, None, None].expand(B, H, 1, D)  # (B, H, 1, D)
        state = self.state_encoder(state)[:, :, None]  # (B, H, 1, D)
        act = self.act_query.expand(B, H, 1, D)  # (B, H, 1, D)
        obs = self.obs_queries.expand(B, H, -1, D)  # (B, H, Q, D)
        # ==== the DTP / baseline switch: the only place trajectory tokens and [TRAJ] queries are added ====
        traj = []  # the baseline: neither
        if self.config.use_traj:
            if ntraj is None:
                raise ValueError("the DTP (use_traj=True) needs the trajectory ntraj (B, H, N, 3)")
            traj = [self.traj_resampler(ntraj.flatten(0, 1)).view(B, H, -1, D),  # (B, H, R, D) [traj] latents
                    self.traj_queries.expand(B, H, -1, D)]  # (B, H, R, D) [TRAJ] queries
        return torch.cat([lang, state, img, hand, *traj, act, obs], 2)  # (B, H, S, D)

    def transformer(self, x, valid=None):
        """x (B, H', S, D) from embed_steps, H' <= history; valid (B, H') bool, False = pad -> hidden (B, H', S, D)."""
        B, H, S, D = x.shape  # H' steps get the last H' rows of step_pos, so a short history equals a padded one
        x = (x + self.step_pos[self.config.history - H:, None] + self.slot_pos).reshape(B, H * S, D)  # (B, H'*S, D)
        allowed = self.mask[: H * S, : H * S]  # (H'*S, H'*S)
        if valid is not None:  # padded timesteps are never attended to (each padded token sees only itself)
            key = valid.repeat_interleave(S, 1)[:, None, None, :]  # (B, 1, 1, H'*S)
            allowed = (allowed & key) | torch.eye(H * S, dtype=torch.bool, device=x.device)  # (B, 1, H'*S, H'*S)
        bias = torch.zeros(allowed.shape, device=x.device).masked_fill(~allowed, float("-inf"))  # once, not per layer
        for block in self.blocks:
            x = block(x, bias)
        return self.ln_f(x).view(B, H, S, D)

    def heads(self, hidden):
        """hidden (B, H, S, D) -> dict: "arm" (B, H, 6) in [-1, 1], "gripper_logit" (B, H) (> 0: open),
        "video" (B, H, 3, V, V) in [0, 1], and for the DTP "ntraj" (B, H, N, 3)."""
        B, H = hidden.shape[:2]
        c, side = self.config, math.isqrt(self.config.n_obs_queries)
        action = self.action_head(hidden[:, :, self.act_slot])  # (B, H, 7)
        patches = torch.sigmoid(self.video_head(hidden[:, :, self.obs_slots]))  # (B, H, Q, 3*patch*patch)
        video = patches.view(B, H, side, side, 3, self.patch, self.patch).permute(0, 1, 4, 2, 5, 3, 6)
        out = {"arm": torch.tanh(action[..., :6]), "gripper_logit": action[..., 6],
               "video": video.reshape(B, H, 3, c.video_size, c.video_size)}  # (B, H, 3, V, V)
        if c.use_traj:
            out["ntraj"] = self.traj_head(hidden[:, :, self.traj_slots]).reshape(B, H, c.n_points, POINT_DIM)  # (B, H, N, 3)
        return out

    def forward(self, patches, hand, state, tokens, ntraj=None, valid=None):
        """patches, hand, state, ntraj as embed_steps; tokens (B, L) long; valid (B, H) bool or None -> heads()."""
        steps = self.embed_steps(patches, hand, state, self.text_encoder(tokens), ntraj)  # (B, H, S, D)
        return self.heads(self.transformer(steps, valid))


def policy_loss(out, action, video, ntraj, valid, config):
    """Eq. (7): L_DTP = w_traj L_traj + w_action L_action + w_video L_video, averaged over valid timesteps. out: forward's
    dict; action (B, H, 7), gripper in {-1, +1}; video (B, H, 3, V, V) the static frame video_ahead steps on; ntraj (B, H,
    N, 3) the labels; valid (B, H) bool -> scalars "loss", "action", "arm", "gripper", "video", and "traj" for the DTP."""
    if action.shape[-1] != 7 or action.shape[:2] != out["arm"].shape[:2]:
        raise ValueError(f"action must be (B, H, 7) to match the predictions {tuple(out['arm'].shape[:2])}, got {tuple(action.shape)}")
    w = valid.float()  # (B, H)
    n = w.sum().clamp(min=1)  # valid timesteps
    arm = (F.smooth_l1_loss(out["arm"], action[..., :6], reduction="none", beta=config.huber_beta).mean(-1) * w).sum() / n
    gripper_open = (action[..., 6] > 0).float()  # (B, H) BCE target: 1 = open
    gripper = (F.binary_cross_entropy_with_logits(out["gripper_logit"], gripper_open, reduction="none") * w).sum() / n
    l_video = (F.mse_loss(out["video"], video, reduction="none").mean((-3, -2, -1)) * w).sum() / n
    terms = {"arm": arm, "gripper": gripper, "action": arm + gripper, "video": l_video}
    loss = config.w_action * terms["action"] + config.w_video * l_video
    if config.use_traj:
        terms["traj"] = (F.mse_loss(out["ntraj"], ntraj, reduction="none").mean((-2, -1)) * w).sum() / n
        loss = loss + config.w_traj * terms["traj"]
    return {**terms, "loss": loss}


# ---- checkpoints ----
def make_checkpoint(policy, vocab):
    """What train.py saves: weights (with the state normalisation buffers), config and vocabulary."""
    return {"format": CHECKPOINT_FORMAT, "config": dataclasses.asdict(policy.config),
            "vocab": vocab.to_dict(), "model": policy.state_dict()}


def load_policy(path, device="cpu"):
    """Rebuild a policy from its checkpoint alone -> (policy in eval mode, vocab, config)."""
    retrain = "python train.py --stage policy [--no-traj]"
    ckpt = read_checkpoint(path, CHECKPOINT_FORMAT, retrain)
    try:
        config, vocab = PolicyConfig(**ckpt["config"]), Vocabulary(**ckpt["vocab"])
        policy = DTPPolicy(config)
        policy.load_state_dict(ckpt["model"])
    except (TypeError, ValueError, RuntimeError, KeyError) as err:  # fields or weights of another version
        raise FileError(f"{path} was written by another configuration of policy.py ({type(err).__name__}: "
                        f"{str(err).splitlines()[0][:120]}); retrain with: {retrain}") from None
    return policy.to(device).eval(), vocab, config


# ---- inference ----
class PolicyRunner:
    """Closed loop: reset(instruction) per subtask (GR-1 clears the history), act(rgb, hand, state, traj) per step."""

    def __init__(self, policy, vocab, device="cpu"):
        self.policy, self.vocab, self.device, self.config = policy.eval(), vocab, torch.device(device), policy.config
        self.steps = deque(maxlen=self.config.history)  # cached embed_steps: a step encodes only its own images

    @torch.inference_mode()  # no autograd bookkeeping: faster than no_grad at batch 1
    def reset(self, instruction):
        self.lang = self.policy.text_encoder(self.vocab.encode(instruction)[None].to(self.device))  # (1, D)
        self.steps.clear()
        self.ntraj = None

    @torch.inference_mode()
    def act(self, rgb, hand, state, traj=None):
        """rgb (I, I, 3) and hand (G, G, 3) uint8; state (7,); traj (N, 3) p_{t:T}, or None to keep this subtask's last
        (the baseline ignores it) -> the action (7,) float32, gripper in {-1, +1}."""
        c = self.config
        rgb, hand, state = np.asarray(rgb), np.asarray(hand), np.asarray(state, dtype=np.float32)
        for name, image, side in (("rgb", rgb, c.image_size), ("hand", hand, c.gripper_size)):
            if image.shape != (side, side, 3) or image.dtype != np.uint8:
                raise ValueError(f"{name} must be ({side}, {side}, 3) uint8, got {image.shape} {image.dtype}")
        if state.shape != (7,):
            raise ValueError(f"state must be (7,), got {state.shape}")
        if traj is not None:
            traj = torch.as_tensor(np.asarray(traj, dtype=np.float32))
            if traj.shape != (c.n_points, POINT_DIM):
                raise ValueError(f"traj must be ({c.n_points}, {POINT_DIM}) normalised points, got {tuple(traj.shape)}")
            self.ntraj = traj[None, None].to(self.device)  # (1, 1, N, 3)
        if c.use_traj and self.ntraj is None:
            raise ValueError("the DTP needs a trajectory at the first act() of a subtask (from the DTM)")
        nrgb, nhand = (torch.as_tensor(x, device=self.device).permute(2, 0, 1)[None, None].float() / 255
                       for x in (rgb, hand))  # (1, 1, 3, I, I), (1, 1, 3, G, G)
        patches = self.policy.encode_images(nrgb)  # (1, 1, P, image_dim)
        state = torch.as_tensor(state, device=self.device)[None, None]  # (1, 1, 7)
        self.steps.append(self.policy.embed_steps(patches, nhand, state, self.lang, self.ntraj))  # (1, 1, S, D)
        out = self.policy.heads(self.policy.transformer(torch.cat(list(self.steps), 1)))  # H' = steps so far
        arm = out["arm"][0, -1].cpu().numpy()  # (6,)
        return np.append(arm, 1.0 if out["gripper_logit"][0, -1].item() > 0 else -1.0).astype(np.float32)  # (7,)
