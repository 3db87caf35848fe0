"""Stage 1 of the Diffusion Trajectory-guided Policy: the Diffusion Trajectory Model (paper Section III-C).

    python train.py --stage dtm          # collect demos if needed, train, evaluate -> runs/dtm.pt, runs/dtm_samples.png

In:  the static-camera image o_t, the instruction l.   Out: p_{t:T}, N future end-effector points (normalised).
  1. labels p_{t:T} (III-C-1): end-effector xyz --(intrinsics, extrinsics)--> pixels (u, v), height h (not in the paper)
  2. the one attention and transformer block (policy.py's too); encoders: image -> P patches, instruction -> words
  3. DDPM (III-C-2, Eq. (4)-(6)): noise schedule, forward noising, reverse step, K-step and DDIM samplers
  4. the denoiser eps_theta(o_t, l, p^k, k) (or x_theta: p^0): a causal transformer decoder over the N points
  5. not in the paper: the EndPredictor (WordGrounding's keypoint of the thing named, moved to where the path ends)
  6. `DTMConfig` and presets, the checkpoint reader and loader (`read_checkpoint`, `load_dtm`), `pick_device`

Token layout of the denoiser (Diffusion Policy's TransformerForDiffusion, "causal diffusion decoding"):

    memory (keys/values):  [step k] [word_1 ... word_L] [end] [img_1 ... img_P]  (1 + L + 1 + P; padding masked)
    queries (decoder):     [p^k_1] [p^k_2] ... [p^k_N]                (causal: point i sees points <= i)
    output:                eps_1 ... eps_N  or  p^0_1 ... p^0_N       (each point's noise or clean point, (N, 3))

Shape letters: B batch, T frames, S segments, N trajectory points, P image patch tokens, L instruction
tokens, D model width, K diffusion steps, H x W image size (H = W = image_size).
"""
import dataclasses
import math
import os

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from sim import SCENES, FileError


# 1. labels: the projection-label pipeline (Section III-C-1) -------------------------------------------------
def project_points(points_world, intrinsics, extrinsics):
    """OpenCV pinhole projection: points_world (..., 3), intrinsics (3, 3), extrinsics (4, 4) world -> camera (x right,
    y down, z forward) -> continuous pixels (u, v) = (column, row) (..., 2), the point in rgb[int(v), int(u)]."""
    points_world = np.asarray(points_world, dtype=np.float64)
    R, t = np.asarray(extrinsics, np.float64)[:3, :3], np.asarray(extrinsics, np.float64)[:3, 3]
    points_cam = points_world @ R.T + t                                         # (..., 3) camera frame
    uvw = points_cam @ np.asarray(intrinsics, np.float64).T                     # (..., 3) homogeneous pixels
    return uvw[..., :2] / uvw[..., 2:3]                                         # (..., 2) perspective divide


def normalise_pixels(uv, image_size):
    """Pixels (..., 2) -> [-1, 1]: u_n = 2 u / W - 1, v_n = 2 v / H - 1 (the DDPM works on unit-scale data)."""
    return 2.0 * np.asarray(uv) / image_size - 1.0


def denormalise_pixels(n, image_size):
    """Inverse of normalise_pixels: points (..., 2 or 3) -> pixels (u, v) (..., 2), height dropped; numpy or torch."""
    return (n[..., :2] + 1.0) * (image_size / 2.0)


# Not in the paper: a point is (u_n, v_n, h_n), pixel and grasp height (RT-Trajectory draws heights into 2-D paths). At
# 64 px a handle's 4 cm descent moves the pixel ~1 px: without h the DTM's plans lost it and the policy stopped above.
POINT_DIM = 3  # numbers per trajectory point: u_n, v_n, h_n
HEIGHT_RANGE = 0.25  # m: heights 0 .. HEIGHT_RANGE above the table map to h_n = -1 .. 1


def plan_points(xyz, intrinsics, extrinsics, image_size):
    """World points (..., 3) -> trajectory points (..., 3): the normalised pixel (u_n, v_n) and height h_n."""
    uv = normalise_pixels(project_points(xyz, intrinsics, extrinsics), image_size)  # (..., 2)
    h = 2.0 * np.asarray(xyz, np.float64)[..., 2:3] / HEIGHT_RANGE - 1.0                # (..., 1)
    return np.concatenate([uv, h], -1)


def height_m(h):
    """The inverse of plan_points' height: h_n -> metres above the table. Works on numbers, arrays and tensors."""
    return (h + 1.0) * (HEIGHT_RANGE / 2.0)


def make_labels(ee_xyz, seg_start, seg_end, intrinsics, extrinsics, image_size, n_points):
    """The labels p_{t:T} for every frame t: ee_xyz (T, 3) world xyz, seg_start, seg_end (S,) frame ranges [start, end)
    -> ntraj (T, N, 3) float32 (plan_points): frames t..end-1 resampled to N points evenly in time; NaN outside them."""
    points = plan_points(ee_xyz, intrinsics, extrinsics, image_size)             # (T, 3)
    ntraj = np.full((len(ee_xyz), n_points, POINT_DIM), np.nan, np.float32)      # (T, N, 3)
    for start, end in zip(seg_start, seg_end):
        for t in range(start, end):
            path = points[t:end]                                                 # (end - t, 3)
            index = np.linspace(0.0, len(path) - 1, n_points)                   # (N,) fractional frame index
            ntraj[t] = interpolate_path(path, index)
    return ntraj


def interpolate_path(path, index):
    """Polyline path (P, C) at fractional indices (M,) in [0, P - 1] -> (M, C), linear; resamples labels and plans."""
    return np.stack([np.interp(index, np.arange(len(path)), path[:, c]) for c in range(path.shape[1])], -1)


# 2. attention and the transformer block; the instruction vocabulary, a text encoder and an image encoder ----
class Attention(nn.Module):
    """The project's one multi-head attention: queries x (B, X, D) over a context (B, C, D), x itself by default."""

    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.q, self.kv, self.out = nn.Linear(dim, dim), nn.Linear(dim, 2 * dim), nn.Linear(dim, dim)

    def forward(self, x, context=None, mask=None, causal=False):
        """mask: None, or bool (True = may attend) or float (added to the scores, -inf = may not attend),
        broadcastable to (B, heads, X, C); causal: query i attends to context positions <= i."""
        context = x if context is None else context
        B, X, D = x.shape
        q = self.q(x).view(B, X, self.heads, D // self.heads).transpose(1, 2)             # (B, heads, X, D/heads)
        k, v = self.kv(context).view(B, context.shape[1], 2, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)  # 2 x (B, heads, C, D/heads)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal)      # (B, heads, X, D/heads)
        return self.out(y.transpose(1, 2).reshape(B, X, D))                                # (B, X, D)


def mlp(dim):  # the blocks' feed-forward layer, 4x wide (GPT-2)
    return nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Linear(4 * dim, dim))


class Block(nn.Module):
    """Pre-LN transformer block (GPT-2 / nanoGPT): x + attention(LN(x)), then x + MLP(LN(x)); mask as Attention's."""

    def __init__(self, dim, heads):
        super().__init__()
        self.ln1, self.attn = nn.LayerNorm(dim), Attention(dim, heads)
        self.ln2, self.mlp = nn.LayerNorm(dim), mlp(dim)

    def forward(self, x, mask=None):
        x = x + self.attn(self.ln1(x), mask=mask)
        return x + self.mlp(self.ln2(x))


# The paper's frozen CLIP text encoder and MAE ViT are replaced by small encoders trained from scratch: no pretrained
# weights can be downloaded (its rows without pre-training, Table II). Separate modules: policy.py reuses them.
class Vocabulary:
    """Whitespace word vocabulary of the instructions (sim.py's instructions are lower-case words and spaces)."""

    PAD = "<pad>"  # index 0; padded positions are masked out in the text encoder

    def __init__(self, words, max_len):
        self.words = list(words)                                                 # index -> word, words[0] = PAD
        self.index = {w: i for i, w in enumerate(self.words)}
        self.max_len = int(max_len)                                              # L: tokens per instruction

    @classmethod
    def build(cls, instructions):
        """Vocabulary of every word in `instructions`; max_len: the longest instruction."""
        tokenised = [text.split() for text in instructions]
        words = sorted({w for words in tokenised for w in words})
        return cls([cls.PAD] + words, max(len(words) for words in tokenised))

    def __len__(self):
        return len(self.words)

    def encode(self, text):
        """Instruction -> LongTensor (L,), padded with 0 or truncated to max_len. Unknown word -> ValueError."""
        words = text.split()
        unknown = [w for w in words if w not in self.index]
        if unknown:
            raise ValueError(f"unknown word(s) {unknown} in instruction {text!r}; the vocabulary is {self.words[1:]}")
        ids = [self.index[w] for w in words][: self.max_len]
        return torch.tensor(ids + [0] * (self.max_len - len(ids)), dtype=torch.long)  # (L,)

    def to_dict(self):  # what a checkpoint stores; Vocabulary(**d) rebuilds it
        return {"words": self.words, "max_len": self.max_len}


class TextEncoder(nn.Module):
    """Instruction tokens (B, L) -> word + position embeddings, one self-attention layer -> one token per word
    (`words`, what the DTM attends to) or their mean (`forward`, the policy's one language token, as GR-1's CLIP)."""

    def __init__(self, *, vocab_size, dim, max_len, heads):
        super().__init__()
        self.word, self.pos = nn.Embedding(vocab_size, dim), nn.Parameter(0.02 * torch.randn(1, max_len, dim))
        self.layer, self.norm = Block(dim, heads), nn.LayerNorm(dim)

    def forward(self, tokens):
        """tokens (B, L) long, 0 = padding -> (B, D): the mean of the word tokens of `words`."""
        return self.norm(self.mean(*self.words(tokens)))                         # (B, D)

    @staticmethod
    def mean(words, keep):
        """words (B, L, D), keep (B, L) bool -> (B, D): the mean over the real words (the DTM's instruction summary)."""
        keep = keep.unsqueeze(-1).float()                                        # (B, L, 1)
        return (words * keep).sum(1) / keep.sum(1).clamp(min=1.0)                # (B, D)

    def words(self, tokens):
        """tokens (B, L) long, 0 = padding -> one token per word (B, L, D) and the mask of real words (B, L)."""
        pad = tokens == 0                                                        # (B, L) True where padding
        x = self.word(tokens) + self.pos[:, : tokens.shape[1]]                   # (B, L, D)
        return self.layer(x, mask=~pad[:, None, None, :]), ~pad                  # (B, L, D), (B, L): padding is never attended to


class ImageEncoder(nn.Module):
    """RGB (B, 3, H, W) in [0, 1] -> patch tokens (B, P, D) on an H/8 x W/8 grid: a ViT's 4 x 4 patchify conv, an
    overlapping 3 x 3 stride-2 one (12 px per token), a position per cell. Not deeper: it is most of a CPU DTM step."""

    def __init__(self, *, image_size, dim):
        super().__init__()
        require(image_size % 8 == 0, f"image_size must be a multiple of 8, got {image_size}")
        self.convs = nn.Sequential(nn.Conv2d(3, 32, 4, stride=4), nn.ReLU(),      # (B, 32, H/4, W/4)
                                   nn.Conv2d(32, dim, 3, stride=2, padding=1))   # (B, D, H/8, W/8)
        self.n_patches = (image_size // 8) ** 2                                  # P
        self.pos = nn.Parameter(0.02 * torch.randn(1, self.n_patches, dim))
        self.norm = nn.LayerNorm(dim)

    def forward(self, rgb):
        """rgb (B, 3, H, W) float in [0, 1] -> (B, P, D)."""
        x = self.convs(rgb * 2.0 - 1.0)                                          # (B, D, H/8, W/8)
        return self.norm(x.flatten(2).transpose(1, 2) + self.pos)                # (B, P, D)


# 3. the DDPM, by hand (Section III-C-2, Eq. (4)-(6); Ho et al. 2020; Diffusion Policy's settings) -----------
# Index convention (diffusers'): k = 0 .. K-1 is the paper's step k + 1, so "x^{k-1}" at index 0 is the clean x^0.
class NoiseScheduler:
    """DDPM noise schedule with K steps: forward noising, the reverse step of Eq. (4)-(5), DDIM. Names of diffusers'
    DDPMScheduler, Diffusion Policy's squaredcos_cap_v2 betas and fixed_small variance; float32 (K,) CPU tensors."""

    def __init__(self, K):
        self.K = int(K)
        # squaredcos_cap_v2 (Nichol & Dhariwal 2021), each beta capped at 0.999: beta = 1 would make alpha infinite
        s = np.arange(self.K + 1, dtype=np.float64) / self.K                       # (K+1,)
        alpha_bar = np.cos((s + 0.008) / 1.008 * np.pi / 2) ** 2                     # (K+1,)
        betas = np.minimum(1.0 - alpha_bar[1:] / alpha_bar[:-1], 0.999)              # (K,)
        alphas = 1.0 - betas                                                         # (K,)
        alphas_cumprod = np.cumprod(alphas)                                          # (K,) alpha-bar_k
        alphas_cumprod_prev = np.append(1.0, alphas_cumprod[:-1])                    # (K,) alpha-bar_{k-1}
        # Eq. (4): x^{k-1} = alpha (x^k - gamma eps) + sigma z, the DDPM posterior mean written with eps
        alpha, gamma = 1.0 / np.sqrt(alphas), betas / np.sqrt(1.0 - alphas_cumprod)                 # (K,) each
        sigma = np.sqrt(betas * (1.0 - alphas_cumprod_prev) / (1.0 - alphas_cumprod))  # (K,) posterior std, fixed_small
        self.betas, self.alphas_cumprod, self.alpha, self.gamma, self.sigma = (                     # (K,) float32 each
            torch.tensor(v, dtype=torch.float32) for v in (betas, alphas_cumprod, alpha, gamma, sigma))

    @staticmethod
    def _per_sample(values, k, like):
        """values[k] for a batched k (B,) (or one int), shaped to broadcast against `like` (B, ...)."""
        v = values.to(like.device)[torch.as_tensor(k, device=like.device)]
        return v.reshape(v.shape + (1,) * (like.dim() - v.dim()))

    def add_noise(self, x0, noise, k):
        """Forward noising: x^k = sqrt(abar_k) x^0 + sqrt(1 - abar_k) eps; x0, noise (B, ...), k (B,) or an int."""
        abar = self._per_sample(self.alphas_cumprod, k, x0)                        # (B, 1, ...)
        return abar.sqrt() * x0 + (1.0 - abar).sqrt() * noise

    def step(self, eps, k, x_k, noise):
        """Reverse step, Eq. (4)-(5): x^{k-1} = alpha (x^k - gamma eps) + sigma z; eps, x_k, noise z (B, ...)."""
        alpha, gamma, sigma = (self._per_sample(v, k, x_k) for v in (self.alpha, self.gamma, self.sigma))
        return alpha * (x_k - gamma * eps) + sigma * noise                          # Eq. (4); sigma = 0 at k = 0

    def clip_eps(self, eps, k, x_k):
        """Diffusion Policy's clip_sample in the eps form of Eq. (4): the eps whose x^0_hat = (x^k - sqrt(1 - abar_k)
        eps) / sqrt(abar_k) is clipped to [-1, 1]; near k = K, 1 / sqrt(abar_k) (2000 at K-1) blows up errors in eps."""
        abar = self._per_sample(self.alphas_cumprod, k, x_k)
        return self.eps_from_x0((x_k - (1.0 - abar).sqrt() * eps) / abar.sqrt(), k, x_k)

    def eps_from_x0(self, x0_hat, k, x_k):
        """Eq. (4)'s eps implied by x^0_hat clipped to [-1, 1]: (x^k - sqrt(abar_k) x^0_hat) / sqrt(1 - abar_k)."""
        abar = self._per_sample(self.alphas_cumprod, k, x_k)
        return (x_k - abar.sqrt() * x0_hat.clamp(-1.0, 1.0)) / (1.0 - abar).sqrt()

    def ddim_timesteps(self, steps):
        """DDIM's `steps` indices ("trailing", Lin et al. 2024): from K-1, the pure-noise step of training, down."""
        require(1 <= steps <= self.K, f"DDIM steps must be in 1..{self.K}, got {steps}")
        return [int(round(self.K - i * self.K / steps)) - 1 for i in range(steps)]

    def ddim_step(self, eps, k, k_prev, x_k):
        """Deterministic DDIM step (Song et al. 2021, eta = 0) from index k to k_prev (< k; -1 = clean), via x^0_hat."""
        abar = self.alphas_cumprod[k].item()
        abar_prev = self.alphas_cumprod[k_prev].item() if k_prev >= 0 else 1.0
        x0_hat = (x_k - math.sqrt(1.0 - abar) * eps) / math.sqrt(abar)
        return math.sqrt(abar_prev) * x0_hat + math.sqrt(1.0 - abar_prev) * eps


# 4. the denoiser eps_theta(o_t, l, p^k, k) and the full model -----------------------------------------------
def sinusoidal_table(K, dim):
    """Step tokens (K, D): sinusoidal features of k, as in TransformerForDiffusion (no MLP: it adds batch-1 latency)."""
    freqs = torch.exp(-math.log(10000.0) * torch.arange(dim // 2) / (dim // 2 - 1))  # (D/2,)
    angles = torch.arange(K).float()[:, None] * freqs[None]                         # (K, D/2)
    return torch.cat([angles.sin(), angles.cos()], -1)                              # (K, D)


class DecoderBlock(nn.Module):
    """Pre-norm transformer decoder block: causal self-attention over the points, cross-attention to the memory, MLP."""

    def __init__(self, dim, heads):
        super().__init__()
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(dim), nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.self_attn, self.cross_attn = Attention(dim, heads), Attention(dim, heads)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.SiLU(), nn.Linear(4 * dim, dim))  # SiLU: cheaper than GELU

    def forward(self, x, memory, memory_mask):
        """x (B, N, D), memory (B, M, D), memory_mask (B, M) bool, False at padding."""
        x = x + self.self_attn(self.norm1(x), causal=True)                           # point i sees points 0..i
        x = x + self.cross_attn(self.norm2(x), memory, mask=memory_mask[:, None, None, :])  # all of the memory
        return x + self.mlp(self.norm3(x))                                           # (B, N, D)


class TrajectoryDenoiser(nn.Module):
    """eps_theta (Diffusion Policy's TransformerForDiffusion): a causal decoder whose N queries, the noisy points p^k,
    see the points before them and all the memory. Not nn.TransformerDecoder: shows the mask, less per-call overhead."""

    def __init__(self, *, n_points, n_memory, K, dim, layers, heads):
        super().__init__()
        self.point_in, self.point_pos = nn.Linear(POINT_DIM, dim), nn.Parameter(torch.zeros(1, n_points, dim))
        self.memory_pos = nn.Parameter(torch.zeros(1, n_memory, dim))              # tells step, words, end, image apart
        self.register_buffer("step_table", sinusoidal_table(K, dim), persistent=False)  # (K, D)
        self.blocks = nn.ModuleList([DecoderBlock(dim, heads) for _ in range(layers)])
        self.norm, self.head = nn.LayerNorm(dim), nn.Linear(dim, POINT_DIM)
        for p in (self.point_pos, self.memory_pos):
            nn.init.normal_(p, std=0.02)

    def forward(self, nx_k, k, cond, cond_mask):
        """nx_k (B, N, 3) noisy normalised points; k (B,) long; cond (B, L + 1 + P, D) = [word tokens, end, img
        tokens], cond_mask (B, L + 1 + P) bool, False at padding -> eps (B, N, 3), or p^0 (prediction "sample")."""
        memory = torch.cat([self.step_table[k][:, None], cond], 1) + self.memory_pos  # (B, 1 + L + 1 + P, D)
        mask = torch.cat([torch.ones_like(cond_mask[:, :1]), cond_mask], 1)         # (B, 1 + L + 1 + P): the step is real
        x = self.point_in(nx_k) + self.point_pos                                    # (B, N, D)
        for block in self.blocks:
            x = block(x, memory, mask)                                              # (B, N, D)
        return self.head(self.norm(x))                                              # (B, N, 3)


PREDICTIONS = ("epsilon", "sample")  # what the denoiser may output (DiffusionTrajectoryModel, DTMConfig.prediction)


class DiffusionTrajectoryModel(nn.Module):
    """M_d(l, o_t) -> p_{t:T} (Eq. (3)): encoders + denoiser + DDPM schedule. The denoiser outputs "epsilon" (Eq. (6),
    Diffusion Policy's default) or "sample" (p^0, as Diffuser); the samplers turn either into Eq. (4)'s eps."""

    def __init__(self, *, image_size, vocab_size, max_len, n_points, dim, layers, heads, K, prediction):
        super().__init__()
        # else an unknown value would train as "sample" and sample as "epsilon"
        require(prediction in PREDICTIONS, f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
        self.image_size, self.n_points, self.prediction = image_size, n_points, prediction
        self.image_encoder = ImageEncoder(image_size=image_size, dim=dim)
        self.text_encoder = TextEncoder(vocab_size=vocab_size, dim=dim, max_len=max_len, heads=heads)
        self.end = EndPredictor(word_embedding=self.text_encoder.word, image_size=image_size, dim=dim)  # not in the paper
        self.denoiser = TrajectoryDenoiser(n_points=n_points, n_memory=1 + max_len + 1 + self.image_encoder.n_patches,
                                           K=K, dim=dim, layers=layers, heads=heads)
        self.scheduler = NoiseScheduler(K)

    def condition(self, rgb, tokens, end=None, colour_rgb=None):
        """rgb (B, 3, H, W) in [0, 1], tokens (B, L), end (B, 3) or None -> cond (B, L + 1 + P, D) = [words, end, img],
        its mask (B, L + 1 + P) (False at padding), predicted end (B, 3), heat map (B, H, W). The end token: `end` if
        given (training), else the prediction. A token per word: pooled, "lift the red/blue block" came out alike."""
        words, keep = self.text_encoder.words(tokens)                              # (B, L, D), (B, L)
        img = self.image_encoder(rgb)                                               # (B, P, D)
        predicted, heat = self.end(rgb, tokens, words, keep, colour_rgb)            # (B, 3), (B, H, W)
        token = predicted if end is None else end                                   # training: the label's end
        cond = torch.cat([words, self.end.token(token)[:, None], img], 1)           # (B, L + 1 + P, D)
        return cond, torch.cat([keep, keep.new_ones(len(rgb), 1 + img.shape[1])], 1), predicted, heat

    def loss(self, rgb, tokens, ntraj, named=None, colour_rgb=None):
        """rgb (B, 3, H, W), tokens (B, L), ntraj (B, N, 3) labels, named (B, H, W) bool or None (`grounding_loss`),
        colour_rgb as `condition` -> a scalar. Eq. (6) ("epsilon"): L_DTM = MSE(eps_k, eps_theta(o_t, l, p^k, k)), p^k
        the label noised to a random step k. "sample" regresses MSE(p^0, x_theta(...)), Eq. (6) weighted by 1/SNR_k =
        (1 - abar_k) / abar_k: lower held-out error, as eps-MSE weights least the noisiest steps, where image and words
        decide the path."""
        k = torch.randint(0, self.scheduler.K, (len(ntraj),), device=ntraj.device)  # (B,)
        eps = torch.randn_like(ntraj)                                               # (B, N, 3)
        nx_k = self.scheduler.add_noise(ntraj, eps, k)                              # (B, N, 3)
        target = eps if self.prediction == "epsilon" else ntraj
        end = ntraj[:, -1] + END_NOISE * torch.randn_like(ntraj[:, -1])           # (B, 3) the label's end, jittered
        cond, cond_mask, predicted, heat = self.condition(rgb, tokens, end=end, colour_rgb=colour_rgb)
        eps_term = F.mse_loss(self.denoiser(nx_k, k, cond, cond_mask), target)
        return eps_term + self.end.loss(predicted, heat, ntraj[:, -1], named)      # not in the paper

    def predict_eps(self, nx_k, k, cond, cond_mask):
        """eps_theta(o_t, l, p^k, k) at int index k as Eq. (4)'s eps, its x^0_hat clipped (eps_from_x0, clip_eps)."""
        out = self.denoiser(nx_k, torch.full((len(nx_k),), k, device=nx_k.device), cond, cond_mask)
        if self.prediction == "sample":
            return self.scheduler.eps_from_x0(out, k, nx_k)
        return self.scheduler.clip_eps(out, k, nx_k)

    @torch.no_grad()
    def sample(self, rgb, tokens, method="ddim", steps=None, generator=None, start=None):
        """Generate p_{t:T}: rgb (B, 3, H, W) in [0, 1], tokens (B, L) -> (B, N, 3). method "ddpm": the K steps of
        Eq. (5); "ddim": `steps` DDIM steps. start (B, 3) or None: p_t, inpainted as Diffuser does: after each reverse
        step the first point := p_t noised to the new level, so the causal denoiser starts from the true p_t."""
        B, sched = len(rgb), self.scheduler
        if start is not None and tuple(start.shape) != (B, POINT_DIM):
            raise ValueError(f"start must be (B, {POINT_DIM}) = ({B}, {POINT_DIM}) normalised points, got {tuple(start.shape)}")
        if method not in ("ddpm", "ddim"):
            raise ValueError(f"unknown sampling method {method!r}; use 'ddim' or 'ddpm'")
        if method == "ddpm" and steps not in (None, sched.K):
            raise ValueError(f"DDPM sampling runs all K={sched.K} steps; got steps={steps} (use method='ddim')")
        if method == "ddim" and steps is None:
            raise ValueError("DDIM sampling needs its number of steps (DTMConfig.ddim_steps)")
        timesteps = list(reversed(range(sched.K))) if method == "ddpm" else sched.ddim_timesteps(steps)
        cond, cond_mask, _, _ = self.condition(rgb, tokens)                         # (B, L + 1 + P, D), (B, L + 1 + P)

        def inpaint(nx, k):  # the first point := p_t at noise level k (-1: clean)
            if start is None:
                return nx
            z = torch.randn(start.shape, generator=generator, device=rgb.device)   # (B, 3)
            first = sched.add_noise(start, z, k) if k >= 0 else start               # (B, 3)
            return torch.cat([first[:, None], nx[:, 1:]], 1)                        # (B, N, 3)

        # 1. start from pure noise p^K ~ N(0, I)
        nx = inpaint(torch.randn((B, self.n_points, POINT_DIM), generator=generator, device=rgb.device), timesteps[0])
        for k, k_prev in zip(timesteps, timesteps[1:] + [-1]):
            eps = self.predict_eps(nx, k, cond, cond_mask)                          # 2. predict the noise in p^k
            if method == "ddpm":  # 3. remove it and add sigma z (Eq. (5))
                nx = sched.step(eps, k, nx, noise=torch.randn(nx.shape, generator=generator, device=rgb.device))
            else:  # 3. jump deterministically to p^{k_prev}
                nx = sched.ddim_step(eps, k, k_prev, nx)
            nx = inpaint(nx, k_prev)
        return nx.clamp(-1.0, 1.0)                                                   # labels live in [-1, 1]


# 5. not in the paper: where the path ends, found from the instruction's words -----------------------------
# While training, the end token is the label's last point p_T plus this much Gaussian noise (normalised units:
# 0.03 = 1 px at 64 px), not the predicted end: fed its own prediction, the denoiser kept ignoring the token.
END_NOISE = 0.03
GROUND_WEIGHT = 0.1  # the weight of `grounding_loss` in EndPredictor.loss
HEAT_CHUNK = 8  # frames WordGrounding's per-pixel features are computed for at a time


class EndPredictor(nn.Module):
    """Where the path ends, p_T (B, 3), from the image and the words; the denoiser reads it as one memory token. Why:
    trained from scratch, a denoiser over word and patch tokens memorised the layouts and never matched "red" to the
    red block (CLIP and MAE bring that from pre-training). `grounding` finds the keypoint g of the thing named."""

    def __init__(self, *, word_embedding, image_size, dim):
        super().__init__()
        self.grounding = WordGrounding(word_embedding=word_embedding, image_size=image_size)
        self.offset = nn.Linear(dim, POINT_DIM)                                    # mean word -> the end's offset from g, its height
        self.token = nn.Linear(POINT_DIM, dim)                                     # that end -> its memory token

    def forward(self, rgb, tokens, words, keep, colour_rgb=None):
        """rgb, tokens, colour_rgb as WordGrounding's; words (B, L, D), keep (B, L) the text encoder's -> the end
        g + offset(the instruction's mean word) (B, 3) and the heat map (B, H, W)."""
        g, heat = self.grounding(rgb, tokens, colour_rgb)                          # (B, 2), (B, H, W)
        return F.pad(g, (0, 1)) + self.offset(TextEncoder.mean(words, keep)), heat

    @staticmethod
    def loss(predicted, heat, end, named=None):
        """MSE(predicted, p_T) (B, 3) each, + GROUND_WEIGHT `grounding_loss` where named (B, H, W) is given."""
        term = F.mse_loss(predicted, end)
        return term if named is None else term + GROUND_WEIGHT * grounding_loss(heat, named)


class WordGrounding(nn.Module):
    """Where the instruction points in the image: a keypoint g (B, 2) in label units. e_i are the text encoder's raw
    word embeddings, not its contextual tokens: "red" is one filter in every sentence.
      1. every real word scores how much it names the thing to find: pi = softmax_i(score(e_i)) (B, L);
      2. the filter f = sum_i pi_i W e_i (B, C) is dotted with every pixel's features phi(o) at full resolution: phi =
         relu(a 1 x 1 conv of the pixel's RGB, so that W e_i can be a colour detector, + a small conv net at half
         resolution, 27 px view, upsampled, to tell the drawer from the sliding door, both wood and grey);
      3. spatial soft-argmax (Levine et al. 2016): a = softmax_{H x W}(exp(s) f . phi), g = sum a (u_n, v_n)."""

    def __init__(self, *, word_embedding, image_size, channels=16):
        super().__init__()
        self.word = word_embedding                                               # shared with the TextEncoder
        dim = word_embedding.embedding_dim
        self.colour = nn.Conv2d(3, channels, 1)
        self.context = nn.Sequential(nn.Conv2d(3, channels, 4, stride=2, padding=1), nn.ReLU(),   # (B, C, H/2, W/2)
                                     nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
                                     nn.Conv2d(channels, channels, 3, padding=2, dilation=2))
        self.out = nn.Conv2d(channels, channels, 1)                              # phi = out(hidden)
        self.score, self.filter = nn.Linear(dim, 1), nn.Linear(dim, channels)   # score(e_i), W e_i
        self.log_scale = nn.Parameter(torch.tensor(2.0))                        # sharpness of the heat map
        centres = torch.from_numpy(normalise_pixels(np.arange(image_size) + 0.5, image_size)).float()  # (W,)
        v, u = torch.meshgrid(centres, centres, indexing="ij")                  # (H, W) each
        self.register_buffer("grid", torch.stack([u.flatten(), v.flatten()], -1), persistent=False)  # (H*W, 2)

    def forward(self, rgb, tokens, colour_rgb=None):
        """rgb (B, 3, H, W) in [0, 1], tokens (B, L), 0 = padding -> g (B, 2), heat map (B, H, W). colour_rgb
        (training): the colour branch's input, the frame before train.augment repaints the table; context reads rgb."""
        e = self.word(tokens)                                                    # (B, L, D)
        score = self.score(e).squeeze(-1).masked_fill(tokens == 0, float("-inf"))  # (B, L)
        f = (score.softmax(-1).unsqueeze(-1) * self.filter(e)).sum(1)           # (B, C)
        # f . phi = (W_out^T f) . hidden + f . b_out; the softmax ignores f . b_out, so it is never computed
        f = f @ self.out.weight.flatten(1)                                       # (B, C) W_out^T f
        colour_rgb = rgb if colour_rgb is None else colour_rgb
        # HEAT_CHUNK frames at a time: their per-pixel tensors stay in a CPU's cache, a whole batch's do not
        heat = torch.cat([self.heat_map(*chunk) for chunk in
                          zip(f.split(HEAT_CHUNK), rgb.split(HEAT_CHUNK), colour_rgb.split(HEAT_CHUNK))])  # (B, H*W)
        return heat @ self.grid, heat.view(len(rgb), *rgb.shape[-2:])            # (B, 2), (B, H, W)

    def heat_map(self, f, rgb, colour_rgb):
        """Steps 2-3 for f (B, C) = W_out^T f, rgb and colour_rgb (B, 3, H, W) -> the heat map a (B, H*W)."""
        context = F.interpolate(self.context(rgb * 2.0 - 1.0), size=rgb.shape[-2:], mode="nearest")  # (B, C, H, W)
        hidden = F.relu(self.colour(colour_rgb * 2.0 - 1.0) + context).flatten(2)  # (B, C, H*W)
        return (self.log_scale.exp() * torch.einsum("bc,bcn->bn", f, hidden)).softmax(-1)  # (B, H*W)


def grounding_loss(heat, named):
    """As Transporter Networks train a pick heat map: -log of heat's mass (B, H, W) on the named pixels (B, H, W) bool
    (`train.recolour_blocks`' block, `train.fixture_masks`' disc), averaged over frames that name some. Trained on the
    end alone, a colour's filter often settled between two blocks, and fixtures' keypoints learned layouts."""
    shows = named.flatten(1).any(1)                                              # (B,) something is named
    mass = (heat * named).flatten(1).sum(1)                                      # (B,)
    return -(mass[shows] + 1e-6).log().sum() / shows.sum().clamp(min=1)


# 6. config, presets, checkpoint -----------------------------------------------------------------------------
@dataclasses.dataclass
class DTMConfig:
    """Stage 1 (Sec. III-C): the data, the model and its training. Tiny CPU defaults; DTM_PRESETS holds bigger ones."""
    n_chains: int = 120  # demonstration chains collected into data/demos_<preset>.npz when it is missing
    scenes: tuple = ("A",)  # scenes the demonstrations are played in, cycled through
    image_size: int = 64  # H = W, side of the static-camera frames (px); must match the demonstrations
    gripper_size: int = 32  # side of the gripper camera's frames the demonstrations keep for the policy (px)
    n_points: int = 16  # N, points of each trajectory p_{t:T}
    dim: int = 64  # D, token width of the encoders and the denoiser
    layers: int = 2  # decoder blocks of the denoiser
    heads: int = 4  # attention heads (dim must be divisible by it)
    K: int = 100  # DDPM diffusion steps (Diffusion Policy: 100)
    prediction: str = "sample"  # the denoiser's output: "sample" = x^0 (Diffuser's choice), "epsilon" = Eq. (6)
    steps: int = 6000  # optimiser steps: validation ADE still falls at 4000
    batch_size: int = 64  # frames per optimiser step
    lr: float = 2e-3  # peak AdamW learning rate (linear warm-up, then cosine decay to 0)
    warmup: int = 100  # linear warm-up steps
    weight_decay: float = 1e-4  # AdamW weight decay
    ema: float = 0.995  # decay of the weights' moving average, which is validated and saved (Diffusion Policy)
    val_fraction: float = 0.15  # fraction of chains (the last ones by seg_chain) held out for validation
    log_every: int = 100  # steps between log lines
    val_every: int = 1000  # steps between validation passes (ADE of DDIM samples)
    save_every: int = 500  # steps between saves of the whole training state (runs/<stage>_resume.pt, for --resume)
    val_frames: int = 128  # held-out frames per validation pass
    eval_frames: int = 256  # held-out frames in the final ADE/FDE table
    ddim_steps: int = 10  # steps of the DDIM sampler: in validation, in the table and at test time
    data: str = ""  # demonstrations file; "" = data/demos_<preset>.npz
    seed: int = 0  # seed of initialisation, batches, the validation frames and sampling

    def __post_init__(self):
        for name in ("n_chains", "image_size", "gripper_size", "n_points", "dim", "layers", "heads", "K", "steps", "batch_size",
                     "log_every", "val_every", "save_every", "val_frames", "eval_frames", "ddim_steps"):
            require(getattr(self, name) >= 1, f"DTMConfig.{name} must be >= 1, got {getattr(self, name)}")
        require(self.n_points >= 2, f"DTMConfig.n_points must be >= 2 (a start and an end), got {self.n_points}")
        require(self.dim % self.heads == 0 and self.dim % 2 == 0,
                f"DTMConfig.dim ({self.dim}) must be even and divisible by heads ({self.heads})")
        require(self.image_size % 8 == 0 and self.gripper_size % 8 == 0, f"DTMConfig.image_size ({self.image_size}) "
                f"and gripper_size ({self.gripper_size}) must be multiples of 8 (the image encoders)")
        require(self.prediction in PREDICTIONS, f"DTMConfig.prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
        require(self.scenes and set(self.scenes) <= set(SCENES), f"DTMConfig.scenes must be some of {SCENES}, got {self.scenes!r}")
        require(self.ddim_steps <= self.K, f"DTMConfig.ddim_steps ({self.ddim_steps}) must be <= K ({self.K})")
        require(0 < self.val_fraction < 1 and 0 < self.ema < 1 and self.lr > 0 and self.warmup >= 0,
                "DTMConfig: need 0 < val_fraction < 1, 0 < ema < 1, lr > 0, warmup >= 0")
        self.scenes = tuple(self.scenes)


def require(ok, message):
    """A check of the configs (DTMConfig's, PolicyConfig's) and models: a ValueError with `message` unless ok."""
    if not ok:
        raise ValueError(message)


# Named presets override fields of the defaults (nanoGPT's config files); "tiny", the defaults, is the one measured.
DTM_PRESETS = {"tiny": {}}
CHECKPOINT_FORMAT = "dtp-dtm-8"  # bump when the model or the checkpoint layout changes


def pick_device(name="auto"):
    """cuda, then mps, then cpu, unless `name` forces one."""
    if name != "auto":
        return torch.device(name)
    mps = getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()
    return torch.device("cuda" if torch.cuda.is_available() else "mps" if mps else "cpu")


def read_checkpoint(path, kind, retrain):
    """The dict of a torch checkpoint whose "format" is `kind`; else a one-line FileError naming it and `retrain`."""
    if not os.path.exists(path):
        raise FileError(f"no checkpoint at {path}; train one with: {retrain}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # a truncated or foreign file: pickle, zip and torch errors alike
        raise FileError(f"{path} is not a readable checkpoint ({type(err).__name__}); retrain with: {retrain}") from None
    found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
    if found != kind:
        raise FileError(f"{path} is not a checkpoint of format {kind!r} (found {found!r}); retrain with: {retrain}")
    return ckpt


def load_dtm(path, device="cpu"):
    """Rebuild the DTM from runs/dtm.pt alone -> (model in eval mode, Vocabulary, DTMConfig, demonstrations path)."""
    retrain = "python train.py --stage dtm"
    ckpt = read_checkpoint(path, CHECKPOINT_FORMAT, retrain)
    try:
        config = DTMConfig(**ckpt["config"])
        model = DiffusionTrajectoryModel(**ckpt["model_kwargs"])
        model.load_state_dict(ckpt["model"])
        vocab, data = Vocabulary(**ckpt["vocab"]), ckpt["data"]
    except (TypeError, ValueError, RuntimeError, KeyError) as err:
        raise FileError(f"{path} was written by another configuration of dtm.py ({type(err).__name__}); "
                        f"retrain with: {retrain}") from None
    return model.to(device).eval(), vocab, config, data
