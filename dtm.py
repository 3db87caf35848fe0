"""Stage 1 of the Diffusion Trajectory-guided Policy: the Diffusion Trajectory Model (paper Section III-C).

    python train.py --stage dtm          # collect demos if needed, train, evaluate -> runs/dtm.pt, runs/dtm_samples.png

In:  the static-camera image o_t, the instruction l.   Out: p_{t:T}, N future end-effector pixels (normalised).
  1. labels (III-C-1): end-effector world xyz --(K, extrinsics)--> pixels (u, v) --> p_{t:T} per frame, N points
  2. encoders: image -> P patch tokens, instruction -> one language token
  3. DDPM (III-C-2, Eq. (4)-(6)): noise schedule, forward noising, reverse step, K-step and DDIM samplers
  4. the denoiser eps_theta(o_t, l, p^k, k): a causal transformer decoder over the N noisy points

Token layout of the denoiser (Diffusion Policy's TransformerForDiffusion, "causal diffusion decoding"):

    memory (keys/values):  [step k] [lang] [img_1 ... img_P]          (1 + 1 + P tokens, all visible)
    queries (decoder):     [p^k_1] [p^k_2] ... [p^k_N]                (causal: point i sees points <= i)
    output:                eps_1 ... eps_N                            (the noise in each point, (N, 2))

Shape letters: B batch, T frames, S segments, N trajectory points, P image patch tokens, L instruction
tokens, D model width, K diffusion steps, H x W image size (H = W = image_size).
"""
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


# ---------------------------------------------------------------------------------------------------
# 1. labels: the projection-label pipeline (Section III-C-1)
# ---------------------------------------------------------------------------------------------------
def project_points(points_world, intrinsics, extrinsics):
    """OpenCV pinhole projection of world points to continuous pixels (u, v) = (column, row).

    points_world (..., 3) world xyz; intrinsics (3, 3) K; extrinsics (4, 4) world -> camera (OpenCV axes:
    x right, y down, z forward). Returns (..., 2). With sim.py's K (principal point at the image centre,
    pixel i spanning [i, i + 1)) a point falls in pixel rgb[int(v), int(u)]. numpy in, numpy out.
    """
    points_world = np.asarray(points_world, dtype=np.float64)
    R, t = np.asarray(extrinsics, np.float64)[:3, :3], np.asarray(extrinsics, np.float64)[:3, 3]
    points_cam = points_world @ R.T + t                                         # (..., 3) camera frame
    uvw = points_cam @ np.asarray(intrinsics, np.float64).T                     # (..., 3) homogeneous pixels
    return uvw[..., :2] / uvw[..., 2:3]                                         # (..., 2) perspective divide


def normalise_pixels(uv, image_size):
    """Pixels (..., 2) -> [-1, 1]: u_n = 2 u / W - 1, v_n = 2 v / H - 1 (the DDPM works on unit-scale data)."""
    return 2.0 * np.asarray(uv) / image_size - 1.0


def denormalise_pixels(n, image_size):
    """The inverse of normalise_pixels: [-1, 1] -> pixels (u, v). Works on numpy arrays and torch tensors."""
    return (n + 1.0) * (image_size / 2.0)


def make_labels(ee_xyz, seg_start, seg_end, intrinsics, extrinsics, image_size, n_points=16):
    """The labels p_{t:T} for every frame t: the end-effector pixels from t to its segment's end, resampled.

    ee_xyz (T, 3) end-effector world xyz per frame; seg_start, seg_end (S,) frame ranges [start, end).
    Returns ntraj (T, N, 2) float32 in [-1, 1]. Frames outside every segment stay NaN (sim.py has none).
    The remaining path has end - t frames, a different count for every t; linear interpolation on the
    frame index resamples it to N points, so the first point is the current pixel and the last the end.
    """
    uv = project_points(ee_xyz, intrinsics, extrinsics)                         # (T, 2) pixels
    ntraj = np.full((len(ee_xyz), n_points, 2), np.nan, np.float32)             # (T, N, 2)
    for start, end in zip(seg_start, seg_end):
        for t in range(start, end):
            path = uv[t:end]                                                     # (end - t, 2)
            index = np.linspace(0.0, len(path) - 1, n_points)                   # (N,) fractional frame index
            resampled = np.stack([np.interp(index, np.arange(len(path)), path[:, c]) for c in (0, 1)], -1)  # (N, 2)
            ntraj[t] = normalise_pixels(resampled, image_size)
    return ntraj


# ---------------------------------------------------------------------------------------------------
# 2. encoders: the instruction vocabulary, a text encoder and an image encoder
# ---------------------------------------------------------------------------------------------------
# The paper encodes l with a frozen CLIP text encoder and o_t with a frozen MAE ViT. No pretrained
# weights can be downloaded here, so both are replaced by small encoders trained from scratch, which
# is the setting of the paper's rows without pre-training (Table II). They are separate modules so
# that policy.py reuses them and a pretrained encoder could be swapped in behind the same shapes.
class Vocabulary:
    """Whitespace word vocabulary of the instructions (sim.py's instructions are lower-case words and spaces)."""

    PAD = "<pad>"  # index 0; padded positions are masked out in the text encoder

    def __init__(self, words, max_len):
        self.words = list(words)                                                 # index -> word, words[0] = PAD
        self.index = {w: i for i, w in enumerate(self.words)}
        self.max_len = int(max_len)                                              # L: tokens per instruction

    @classmethod
    def build(cls, instructions, max_len=None):
        """Vocabulary of every word in `instructions`; max_len defaults to the longest instruction."""
        tokenised = [text.split() for text in instructions]
        words = sorted({w for words in tokenised for w in words})
        return cls([cls.PAD] + words, max_len or max(len(words) for words in tokenised))

    def __len__(self):
        return len(self.words)

    def encode(self, text):
        """Instruction -> LongTensor (L,), padded with 0 or truncated to max_len. Unknown word -> ValueError."""
        unknown = [w for w in text.split() if w not in self.index]
        if unknown:
            raise ValueError(f"unknown word(s) {unknown} in instruction {text!r}; the vocabulary is "
                             f"{self.words[1:]}")
        ids = [self.index[w] for w in text.split()][: self.max_len]
        return torch.tensor(ids + [0] * (self.max_len - len(ids)), dtype=torch.long)  # (L,)

    def to_dict(self):
        return {"words": self.words, "max_len": self.max_len}

    @classmethod
    def from_dict(cls, d):
        return cls(d["words"], d["max_len"])


class TextEncoder(nn.Module):
    """Instruction tokens (B, L) -> one language token (B, D): word + position embeddings, one
    self-attention layer, then the mean over the real (non-padding) words."""

    def __init__(self, *, vocab_size, dim, max_len, heads=4):
        super().__init__()
        self.word = nn.Embedding(vocab_size, dim)
        self.pos = nn.Parameter(torch.zeros(1, max_len, dim))
        nn.init.normal_(self.pos, std=0.02)
        self.layer = nn.TransformerEncoderLayer(dim, heads, 2 * dim, dropout=0.0, batch_first=True, norm_first=True)
        self.norm = nn.LayerNorm(dim)

    def forward(self, tokens):
        """tokens (B, L) long, 0 = padding -> (B, D)."""
        pad = tokens == 0                                                        # (B, L) True where padding
        x = self.word(tokens) + self.pos[:, : tokens.shape[1]]                   # (B, L, D)
        x = self.layer(x, src_key_padding_mask=pad)                              # (B, L, D)
        keep = (~pad).unsqueeze(-1).float()                                      # (B, L, 1)
        return self.norm((x * keep).sum(1) / keep.sum(1).clamp(min=1.0))         # (B, D)


class ImageEncoder(nn.Module):
    """RGB (B, 3, H, W) in [0, 1] -> patch tokens (B, P, D): three stride-2 convolutions (H/8 x H/8 grid,
    8 x 8 = 64 tokens at 64 px) and a learned positional embedding per grid cell, as a ViT's patch
    embedding would give, but cheap enough for a 2-core CPU."""

    def __init__(self, *, image_size, dim):
        super().__init__()
        if image_size % 8:
            raise ValueError(f"image_size must be a multiple of 8, got {image_size}")
        self.convs = nn.Sequential(
            nn.Conv2d(3, 32, 3, stride=2, padding=1), nn.GroupNorm(8, 32), nn.GELU(),     # H/2
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GroupNorm(8, 64), nn.GELU(),    # H/4
            nn.Conv2d(64, dim, 3, stride=2, padding=1),                                   # H/8
        )
        self.n_patches = (image_size // 8) ** 2                                          # P
        self.pos = nn.Parameter(torch.zeros(1, self.n_patches, dim))
        nn.init.normal_(self.pos, std=0.02)
        self.norm = nn.LayerNorm(dim)

    def forward(self, rgb):
        """rgb (B, 3, H, W) float in [0, 1] -> (B, P, D)."""
        x = self.convs(rgb * 2.0 - 1.0)                                          # (B, D, H/8, W/8)
        return self.norm(x.flatten(2).transpose(1, 2) + self.pos)                # (B, P, D)
