"""Training of both stages of DTP (Sec. III), tiny CPU defaults; `--key=value` sets a DTMConfig or PolicyConfig field.

    python train.py --stage dtm                  # stage 1 (Sec. III-C): the Diffusion Trajectory Model -> runs/dtm.pt
    python train.py --stage policy               # stage 2 (Sec. III-D): the DTP policy                -> runs/policy.pt
    python train.py --stage policy --no-traj     # the GR-1 baseline (no trajectory tokens)          -> runs/policy_baseline.pt

Stage 1 collects data/demos_<preset>.npz through sim.py when it does not exist yet; stage 2 trains on runs/dtm.pt's
data. Shape letters: B batch, T frames, S segments, X samples, F held-out frames, N trajectory points, L instruction
tokens, C block colours, I image side; stage 2 as in policy.py (H history steps, P patches, V video side)."""
import argparse
import copy
import dataclasses
import math
import os
import time

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import dtm  # noqa: E402
import sim  # noqa: E402
from policy import BASELINE_RECIPE, BASELINE_STEPS, PRESETS, DTPPolicy, PolicyConfig, make_checkpoint, policy_loss  # noqa: E402

RESUME_FORMAT = "dtp-resume-1"  # runs/<stage>_resume.pt: a run's whole training state, for --resume
DTM_SHIFT_PX = 4  # each training frame moved by up to this many pixels, its labels alike (DrQ, GR-1), for unseen layouts
# Where the grounding looks, per fixture category: (sim.SCENE_LAYOUTS part that never moves, its top's height in m);
# the cabinets, the button's top, the switch's knob at mid-travel.
FIXTURE_ANCHORS = {"drawer": ("drawer", 0.10), "slider": ("slider", 0.11), "led": ("button", 0.05), "lightbulb": ("switch", 0.045)}


# ---- shared helpers ----
def save_checkpoint(obj, path):
    """torch.save through the one atomic writer: a crash never leaves a truncated checkpoint."""
    return sim.atomic_write(path, lambda tmp: torch.save(obj, tmp))


def check_finite(step, terms):
    """Stop at once, before the optimiser step, when a loss is not finite; earlier checkpoints stay as they are."""
    values = {k: float(v.detach()) for k, v in terms.items()}
    if not all(math.isfinite(v) for v in values.values()):
        losses = ", ".join(f"{k} {v:.4g}" for k, v in values.items())
        raise SystemExit(f"error: non-finite loss at step {step} ({losses}); no checkpoint was written by this run: "
                         f"check the data, or lower --lr")


def save_training_state(path, config, step, parts, generator):
    """A run's whole state, to carry on exactly (nanoGPT's resume): config, step, each of `parts`, both RNGs' states."""
    save_checkpoint({"format": RESUME_FORMAT, "config": dataclasses.asdict(config), "step": step,
                     "states": {name: part.state_dict() for name, part in parts.items()},
                     "generator": generator.get_state(), "torch_rng": torch.get_rng_state()}, path)


def load_training_state(path, config, parts, generator, command):
    """Restore what save_training_state wrote -> the step it had done; one of another config is refused (FileError)."""
    ckpt = dtm.read_checkpoint(path, RESUME_FORMAT, command)
    now = dataclasses.asdict(config)
    changed = [f"{key} {ckpt['config'].get(key)!r} -> {now[key]!r}" for key in now if ckpt["config"].get(key) != now[key]]
    if changed:
        raise sim.FileError(f"{path} was written with another config ({', '.join(changed)}); resume with the options it "
                            f"was started with, or start again with: {command}")
    for name, part in parts.items():
        part.load_state_dict(ckpt["states"][name])
    generator.set_state(ckpt["generator"])
    torch.set_rng_state(ckpt["torch_rng"])
    print(f"resuming {path} after step {ckpt['step']}")
    return ckpt["step"]


def apply_overrides(config, overrides, fixed=()):
    """Apply `--key=value` strings to a config dataclass, type-checked; unknown and `fixed` keys raise SystemExit."""
    names, changes = {f.name for f in dataclasses.fields(config)}, {}
    for item in overrides:
        if not item.startswith("--") or "=" not in item:
            raise SystemExit(f"error: expected --key=value, got {item!r}")
        key, value = item[2:].split("=", 1)
        key = key.replace("-", "_")
        if key not in names:
            raise SystemExit(f"error: unknown config key {key!r}; valid keys: {', '.join(sorted(names))}")
        if key in fixed:
            raise SystemExit(f"error: {key} comes from runs/dtm.pt, its data and --no-traj; it is not an option")
        current = getattr(config, key)
        try:
            if isinstance(current, bool):
                changes[key] = {"true": True, "1": True, "false": False, "0": False}[value.lower()]
            elif isinstance(current, tuple):
                changes[key] = tuple(type(current[0])(v) if current else v for v in value.split(",") if v)
            else:
                changes[key] = type(current)(value)
        except (KeyError, ValueError):
            raise SystemExit(f"error: --{key} expects a {type(current).__name__}, got {value!r}") from None
    try:
        return dataclasses.replace(config, **changes)  # re-runs __post_init__ checks
    except ValueError as err:  # a value of the right type that the config refuses: say which, no traceback
        raise SystemExit(f"error: {err}") from None


# ---- stage 1: dtm ----
def load_or_collect_demos(path, *, n_chains, scenes, image_size, gripper_size, seed=0):
    """The demonstrations at `path`, collected with sim.py's expert first when the file does not exist."""
    if os.path.exists(path):
        print(f"using the existing {path} (delete it to collect again with other n_chains / scenes)")
    else:
        print(f"{path} not found: collecting {n_chains} chains in scene(s) {','.join(scenes)} at {image_size} px "
              f"(gripper camera {gripper_size} px)")
        sim.collect_demonstrations(path, n_chains=n_chains, scenes=scenes, image_size=image_size,
                                   gripper_size=gripper_size, seed=seed)
    demos = sim.load_demonstrations(path)  # a stale or truncated file raises a clear error here
    for key, want in (("image_size", image_size), ("gripper_size", gripper_size)):
        if int(demos[key]) != want:
            raise sim.FileError(f"{path} holds {key} {int(demos[key])} but {key}={want}; delete it or pass "
                                f"--{key}={int(demos[key])}")
    return demos


def dtm_errors(model, rgb, tokens, ntraj, *, method, steps, seed, chunk=256, inpaint=False):
    """rgb (F, 3, I, I), tokens (F, L) -> (`trajectory_errors` of DTM samples vs ntraj (F, N, 3), samples (F, N, 3))."""
    generator = torch.Generator(device=rgb.device).manual_seed(seed)
    samples = torch.cat([model.sample(rgb[i:i + chunk], tokens[i:i + chunk], method=method, steps=steps,
                                      generator=generator, start=ntraj[i:i + chunk, 0] if inpaint else None)  # true p_t
                         for i in range(0, len(rgb), chunk)])  # (F, N, 3)
    return trajectory_errors(samples, ntraj, model.image_size), samples


def trajectory_errors(ntraj, ntraj_true, image_size):
    """ADE (mean over the N points), FDE (last point) in pixels and mean height error in cm of ntraj against labels."""
    uv, uv_true = dtm.denormalise_pixels(ntraj, image_size), dtm.denormalise_pixels(ntraj_true, image_size)  # (F, N, 2)
    dist = (uv - uv_true).norm(dim=-1)  # (F, N)
    cm = (dtm.height_m(ntraj[..., 2]) - dtm.height_m(ntraj_true[..., 2])).abs().mean() * 100
    return dist.mean().item(), dist[:, -1].mean().item(), cm.item()


def save_trajectory_grid(path, rgb, titles, ntraj, samples, suptitle, heat=None, ends=None):
    """Fig. 6: rgb (F, I, I, 3) uint8, true ntraj (F, N, 3) dashed, samples (F, S, N, 3) in colours, heat, ends."""
    size, rows = rgb.shape[1], math.ceil(len(rgb) / 4)
    fig, axes = plt.subplots(rows, 4, figsize=(2.6 * 4, 2.9 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for k, (ax, image, text, true, gen) in enumerate(zip(axes.flat, rgb, titles, ntraj, samples)):
        ax.imshow(image, extent=(0, size, size, 0))  # pixel (u, v) covers [u, u + 1) x [v, v + 1)
        if heat is not None:  # cyan where a pixel holds >= 1 % of the heat map's mass, fading below
            a = 0.9 * np.clip(np.asarray(heat[k], np.float64) / 0.01, 0.0, 1.0)  # (I, I) opacity
            ax.imshow(np.dstack([np.zeros_like(a), np.ones_like(a), np.ones_like(a), a]), extent=(0, size, size, 0))  # rgba
        if ends is not None:
            ax.plot(*dtm.denormalise_pixels(np.asarray(ends[k]), size), "x", color="red", ms=7, mew=2)
        for g, colour in zip(gen, ("yellow", "cyan", "magenta", "orange")):
            ax.plot(*dtm.denormalise_pixels(g, size).T, "-", color=colour, lw=1.2)
        uv = dtm.denormalise_pixels(true, size)  # (N, 2)
        ax.plot(*uv.T, "--", color="white", lw=1.5, marker=".", ms=3)
        ax.plot(*uv[0], "o", color="white", ms=4)
        ax.set_title(text, fontsize=7)
    fig.suptitle(suptitle, fontsize=8)
    fig.tight_layout()
    sim.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)


def dtm_table(model, rgb, tokens, ntraj, task_mean, *, ddim_steps, seed):
    """Print and return {name: {"ade_px", "fde_px", "height_cm"}} of DDPM-K, DDIM and two baselines, held-out frames."""
    rows = []
    for method, steps, inpaint in (("ddpm", None, False), ("ddim", ddim_steps, False), ("ddim", ddim_steps, True)):
        t0 = time.time()
        errors, _ = dtm_errors(model, rgb, tokens, ntraj, method=method, steps=steps, seed=seed, inpaint=inpaint)
        name = f"DTM, DDPM-{model.scheduler.K}" if method == "ddpm" else f"DTM, DDIM-{steps}"
        rows.append((name + (", p_t inpainted" if inpaint else ""), *errors, (time.time() - t0) / len(rgb) * 1000))
    start, end = ntraj[:, :1], task_mean[:, -1:]  # (F, 1, 3) each
    line = start + torch.linspace(0.0, 1.0, ntraj.shape[1], device=ntraj.device)[None, :, None] * (end - start)  # (F, N, 3)
    for name, guess in (("mean training trajectory of the task", task_mean), ("straight line to the task's mean end", line)):
        rows.append((name, *trajectory_errors(guess, ntraj, model.image_size), None))
    print(f"{'method':40s} {'ADE px':>7s} {'FDE px':>7s} {'height cm':>10s} {'ms/frame':>9s}")
    for name, ade, fde, cm, ms in rows:
        print(f"{name:40s} {ade:7.2f} {fde:7.2f} {cm:10.2f} " + (f"{ms:9.1f}" if ms is not None else ""))
    return {name: {"ade_px": ade, "fde_px": fde, "height_cm": cm} for name, ade, fde, cm, _ in rows}


def block_index(rgb, colours):
    """rgb (B, 3, I, I), colours (C, 3) -> (B, I, I) uint8: i + 1 where x / c is one s (TinyRenderer draws x = s c)."""
    index = torch.zeros_like(rgb[:, 0], dtype=torch.uint8)                      # (B, I, I)
    for i in range(len(colours)):
        c = colours[i].view(1, 3, 1, 1)                                          # (1, 3, 1, 1)
        ratio = rgb / c                                                          # (B, 3, I, I)
        s = ratio[:, colours[i].argmax()].unsqueeze(1)                           # (B, 1, I, I) shading, from c's brightest channel
        is_block = ((ratio - s).abs() <= 0.03 * s + 1.0 / (255 * c.min())).all(1) & (s[:, 0] > 0.2)  # (B, I, I)
        index[is_block] = i + 1
    return index


def recolour_blocks(rgb, index, tokens, perm, colours, colour_tokens):
    """Block colours and colour words permuted alike: the word, not the layout, tells the block. rgb (B, 3, I, I), index
    (B, I, I), tokens (B, L), perm (B, C), colours (C, 3), colour_tokens (C,) -> (rgb, tokens, named)."""
    out, new_tokens = rgb.clone(), tokens.clone()
    named = torch.zeros_like(rgb[:, 0], dtype=torch.bool)                       # (B, I, I)
    for i in range(len(colours)):
        brightest, is_block = colours[i].argmax(), index == i + 1                # (B, I, I): colour i's pixels
        b, v, u = is_block.nonzero(as_tuple=True)                                # (n,) each: only those are repainted
        s = rgb[b, brightest, v, u] / colours[i][brightest]                      # (n,) shading
        out[b, :, v, u] = (s[:, None] * colours[perm[b, i]]).clamp(0.0, 1.0)     # (n, 3)
        new_tokens = torch.where(tokens == colour_tokens[i], colour_tokens[perm[:, i]].unsqueeze(1), new_tokens)
        named |= is_block & (tokens == colour_tokens[i]).any(1).view(-1, 1, 1)
    return out, new_tokens, named


def repaint_table(rgb, table, paint):
    """The table repainted (not in the paper: its colour told the layout): rgb (B, 3, I, I), table, paint (B, 3)."""
    table = (table * 255).round().view(-1, 3, 1, 1)                       # (B, 3, 1, 1) the drawn uint8 value
    is_table = ((rgb * 255).round() == table).all(1, keepdim=True)        # (B, 1, I, I)
    return torch.where(is_table, paint.view(-1, 3, 1, 1).expand_as(rgb), rgb)


def fixture_masks(seg_scene, seg_task, task_names, intrinsics, extrinsics, image_size, radius=2.0):
    """Per segment (S, I, I) bool, for `dtm.grounding_loss`: pixels within `radius` px of its FIXTURE_ANCHORS point."""
    centres = np.arange(image_size) + 0.5
    v, u = np.meshgrid(centres, centres, indexing="ij")                    # (I, I) each: pixel centres
    masks = np.zeros((len(seg_scene), image_size, image_size), bool)
    for i, (scene, task) in enumerate(zip(seg_scene, seg_task)):
        if (anchor := FIXTURE_ANCHORS.get(sim.TASKS[str(task_names[task])].category)) is not None:  # (part, height)
            au, av = dtm.project_points([*sim.SCENE_LAYOUTS[str(scene)][anchor[0]], anchor[1]], intrinsics, extrinsics)
            masks[i] = (u - au) ** 2 + (v - av) ** 2 <= radius ** 2
    return torch.from_numpy(masks)


def augment(rgb, index, tokens, table, fixture, colours, colour_tokens, generator):
    """`recolour_blocks`, `repaint_table`; fixture (B, I, I) -> (rgb, tokens, named | fixture, own: before the table's repaint)."""
    perm = torch.rand((len(rgb), len(colours)), generator=generator).argsort(1).to(rgb.device)  # (B, C)
    rgb, tokens, named = recolour_blocks(rgb, index, tokens, perm, colours, colour_tokens)  # only the word tells which block
    paint = (0.2 + 0.7 * torch.rand((len(rgb), 3), generator=generator)).to(rgb.device)  # (B, 3)
    return repaint_table(rgb, table, paint), tokens, named | fixture, rgb  # nor the table which scene


def handover_samples(demos, image_size, n_points):
    """The next subtask asked as the previous one succeeds, as at test time (demonstrations start it sim.FOLLOW_THROUGH
    steps later): follow-through frames f -> frame (H,), seg (H,) the next segment, ntraj (H, N, 3) the path from f."""
    start, end, chain = demos["seg_start"], demos["seg_end"], demos["seg_chain"]
    pairs = np.array([(f, s) for s in range(1, len(start)) if chain[s] == chain[s - 1] and start[s] == end[s - 1]
                      for f in range(end[s - 1] - sim.FOLLOW_THROUGH, end[s - 1])], np.int64).reshape(-1, 2)  # (H, 2)
    points = dtm.plan_points(demos["ee_xyz"], demos["intrinsics"], demos["extrinsics"], image_size)  # (T, 3)
    ntraj = np.array([dtm.interpolate_path(points[f:end[s]], np.linspace(0.0, end[s] - 1 - f, n_points))
                      for f, s in pairs], np.float32).reshape(-1, n_points, dtm.POINT_DIM)
    return pairs[:, 0], pairs[:, 1], ntraj


def prepare_dtm_data(demos, config, device):
    """Stage 1's data on `device`: samples (X) are each frame with its own segment, then the `handover_samples`."""
    seg_start, seg_end = demos["seg_start"], demos["seg_end"]
    frame_seg = np.repeat(np.arange(len(seg_start)), seg_end - seg_start)  # (T,) segment of each frame
    chains = np.unique(demos["seg_chain"])
    if len(chains) < 2:
        raise SystemExit(f"error: the demonstrations hold {len(chains)} chain(s); need >= 2 to hold some out (raise --n_chains)")
    val_chains = chains[-max(1, round(config.val_fraction * len(chains))):]  # the last chains: never trained on
    is_val = np.isin(demos["seg_chain"][frame_seg], val_chains)  # (T,): val holds these frames, no handovers
    vocab = dtm.Vocabulary.build([str(s) for s in demos["seg_instruction"]] +  # + every phrasing sim.py can ask
                                 [text for task in sim.TASKS.values() for text in task.instructions])
    colours = torch.tensor([rgba[:3] for rgba in sim.BLOCK_COLOURS.values()])  # (C, 3)
    ntraj = dtm.make_labels(demos["ee_xyz"], seg_start, seg_end, demos["intrinsics"], demos["extrinsics"],
                            config.image_size, config.n_points)  # (T, N, 3)
    hand_frame, hand_seg, hand_ntraj = handover_samples(demos, config.image_size, config.n_points)
    sample_frame = np.concatenate([np.arange(len(frame_seg)), hand_frame])  # (X,)
    sample_seg, ntraj = np.concatenate([frame_seg, hand_seg]), np.concatenate([ntraj, hand_ntraj])  # (X,), (X, N, 3)
    is_train = np.concatenate([~is_val, ~np.isin(demos["seg_chain"][hand_seg], val_chains)])  # (X,)
    tensors = {"rgb": torch.from_numpy(demos["rgb_static"]).permute(0, 3, 1, 2),  # (T, 3, I, I) uint8
               "blocks": torch.cat([block_index(torch.from_numpy(f).permute(0, 3, 1, 2).float() / 255.0, colours)
                                    for f in np.array_split(demos["rgb_static"], max(1, len(demos["rgb_static"]) // 64))]),
               "frame": torch.from_numpy(sample_frame), "seg": torch.from_numpy(sample_seg),  # (X,) each
               "ntraj_t": torch.from_numpy(ntraj),  # (X, N, 3)
               "tokens": torch.stack([vocab.encode(str(s)) for s in demos["seg_instruction"]]),  # (S, L)
               "table": torch.tensor([sim.SCENE_LAYOUTS[str(s)]["table"][:3] for s in demos["seg_scene"]]),  # (S, 3)
               "fixture": fixture_masks(demos["seg_scene"], demos["seg_task"], demos["task_names"], demos["intrinsics"],
                                        demos["extrinsics"], config.image_size),  # (S, I, I)
               "colours": colours, "colour_tokens": torch.stack([vocab.encode(c)[0] for c in sim.BLOCK_COLOURS])}  # (C,)
    return {"ntraj": ntraj, "sample_seg": sample_seg, "train": np.flatnonzero(is_train), "val": np.flatnonzero(is_val),
            "val_chains": val_chains, "vocab": vocab, **{k: v.to(device) for k, v in tensors.items()}}


def dtm_batch(data, idx, generator=None):
    """Samples idx -> rgb (B, 3, I, I) in [0, 1], tokens (B, L), ntraj (B, N, 3); with a generator `augment`ed, + named, own."""
    idx = torch.as_tensor(idx, device=data["rgb"].device)
    frame, seg = data["frame"][idx], data["seg"][idx]  # (B,) each
    rgb, tokens, ntraj = data["rgb"][frame].float() / 255.0, data["tokens"][seg], data["ntraj_t"][idx]
    if generator is None:
        return rgb, tokens, ntraj
    rgb, tokens, named, own = augment(rgb, data["blocks"][frame], tokens, data["table"][seg], data["fixture"][seg],
                                      data["colours"], data["colour_tokens"], generator)
    rgb, ntraj, named, own = shift_with_labels(rgb, ntraj, named, own, DTM_SHIFT_PX, generator)
    return rgb, tokens, ntraj, named, own


def move_frames(x, du, dv):
    """x (B, C, S, S) moved by (du[b], dv[b]) px: out[b, :, v, u] = x[b, :, v - dv[b], u - du[b]], edges repeated."""
    B, C, S, _ = x.shape
    v, u = ((torch.arange(S, device=x.device) - d.to(x.device)[:, None]).clamp(0, S - 1) for d in (dv, du))  # (B, S)
    source = (v[:, :, None] * S + u[:, None, :]).view(B, 1, S * S).expand(B, C, S * S)  # (B, C, S*S) source pixels
    return x.flatten(2).gather(2, source).view(B, C, S, S)


def shift_with_labels(rgb, ntraj, named, own, pad, generator):
    """Frame, `own`, `named` moved by one random (du, dv) in [-pad, pad] px each; the labels alike: u_n += 2 du / I."""
    B, I = len(rgb), rgb.shape[-1]
    du, dv = torch.randint(-pad, pad + 1, (2, B), generator=generator)  # (B,) each
    ntraj = ntraj.clone()
    ntraj[..., 0] += 2.0 * du[:, None] / I
    ntraj[..., 1] += 2.0 * dv[:, None] / I
    return move_frames(rgb, du, dv), ntraj, move_frames(named[:, None], du, dv)[:, 0], move_frames(own, du, dv)


def held_out_frames(demos, data, config):
    """Held-out frames for validation and the table, and each table frame's task's mean training path (F, N, 3)."""
    rng = np.random.default_rng(config.seed)
    val_pick = np.sort(rng.choice(data["val"], min(config.val_frames, len(data["val"])), replace=False))
    frame_task, train_idx = demos["seg_task"][data["sample_seg"]], data["train"]  # (X,)
    mean_traj = {task: data["ntraj"][train_idx[frame_task[train_idx] == task]].mean(0) for task in np.unique(frame_task[train_idx])}
    table_idx = data["val"][np.isin(frame_task[data["val"]], list(mean_traj))]
    eval_pick = np.sort(rng.choice(table_idx, min(config.eval_frames, len(table_idx)), replace=False))
    task_mean = np.stack([mean_traj[t] for t in frame_task[eval_pick]]) if len(eval_pick) else None
    return val_pick, eval_pick, task_mean, len(data["val"]) - len(table_idx)


def save_label_figure(demos, data, config):
    """runs/dtm_labels.png: the labels of two training segments at four moments each (p_{t:T} shrinks to the end)."""
    seg_start, seg_end, frame_seg = demos["seg_start"], demos["seg_end"], data["sample_seg"]
    shown = [int(start + f * (end - 1 - start)) for start, end in zip(seg_start[:2], seg_end[:2]) for f in (0, 0.33, 0.66, 0.9)]
    save_trajectory_grid(os.path.join("runs", "dtm_labels.png"), demos["rgb_static"][shown],
                         [f"{demos['seg_instruction'][frame_seg[t]]}, t={t - seg_start[frame_seg[t]]}" for t in shown],
                         data["ntraj"][shown], np.zeros((len(shown), 0)),
                         f"labels p_{{t:T}}: end-effector pixels from t to the subtask's end, N={config.n_points} points")


def save_sample_figure(model, demos, data, config):
    """runs/dtm_samples.png: three DDIM samples at each of the first 8 held-out subtask starts, with the heat map."""
    show = [int(demos["seg_start"][s]) for s in np.flatnonzero(np.isin(demos["seg_chain"], data["val_chains"]))[:8]]
    rgb, tokens, ntraj = dtm_batch(data, show)
    samples = torch.stack([model.sample(rgb, tokens, method="ddim", steps=config.ddim_steps,
                                        generator=torch.Generator(device=rgb.device).manual_seed(seed))
                           for seed in range(3)], 1)  # (F, 3, N, 3)
    _, _, ends, heat = model.condition(rgb, tokens)  # end (F, 3), heat map (F, I, I)
    save_trajectory_grid(os.path.join("runs", "dtm_samples.png"), demos["rgb_static"][show],
                         [str(demos["seg_instruction"][data["sample_seg"][t]]) for t in show], ntraj.cpu(), samples.cpu(),
                         "DTM: generated p_{t:T} (DDIM, one colour per noise seed) vs. true (white), held-out frames;\n"
                         "cyan: where the instruction's word points (WordGrounding's heat map), x: the predicted end",
                         heat=heat.cpu(), ends=ends.cpu())


def dtm_model_kwargs(config, vocab):
    """dtm.DiffusionTrajectoryModel's arguments for a DTMConfig and the Vocabulary (stored in the checkpoint)."""
    return dict(image_size=config.image_size, vocab_size=len(vocab), max_len=vocab.max_len, n_points=config.n_points,
                dim=config.dim, layers=config.layers, heads=config.heads, K=config.K, prediction=config.prediction)


def build_dtm(config, vocab, device):
    """The DTM, its weights' moving average, fused AdamW (one kernel for all tensors), the warm-up + cosine schedule."""
    model = dtm.DiffusionTrajectoryModel(**dtm_model_kwargs(config, vocab)).to(device)
    print(f"DTM: {sum(p.numel() for p in model.parameters()) / 1e6:.3f} M parameters")
    ema_model = copy.deepcopy(model).eval().requires_grad_(False)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay, fused=True)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda step: min(1.0, (step + 1) / (config.warmup + 1)) *
                                                 0.5 * (1.0 + math.cos(math.pi * step / config.steps)))
    return model, ema_model, optimiser, schedule


def dtm_step(model, ema_model, optimiser, schedule, batch, step, config):
    """One optimiser step of Eq. (6) on a training batch of `dtm_batch`, then the weights' moving average -> the loss."""
    rgb, tokens, ntraj, named, own = batch
    loss = model.loss(rgb, tokens, ntraj, named=named, colour_rgb=own)
    check_finite(step, {"loss": loss})
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    optimiser.step()
    schedule.step()
    decay = min(config.ema, (1 + step) / (10 + step))  # EMA decay warm-up (Diffusion Policy's EMAModel): forget the init
    with torch.no_grad():  # one call for all tensors: ema <- ema + (1 - decay) (weights - ema)
        torch._foreach_lerp_(list(ema_model.parameters()), list(model.parameters()), 1.0 - decay)
    return loss.item()


def train_dtm(preset, overrides, device, resume=False):
    """Stage 1: label the demonstrations, train the DTM (Eq. 6), compare it with baselines, save it; returns the table."""
    if preset not in dtm.DTM_PRESETS:
        raise SystemExit(f"error: unknown preset {preset!r}; choose one of {', '.join(dtm.DTM_PRESETS)}")
    config = apply_overrides(dtm.DTMConfig(**dtm.DTM_PRESETS[preset]), overrides)
    print(f"stage 1 (DTM), preset {preset!r}, device {device}: {config}")
    torch.manual_seed(config.seed)
    # 1. data: demonstrations -> labels p_{t:T} per frame, split by chain
    path = config.data or os.path.join("data", f"demos_{preset}.npz")
    demos = load_or_collect_demos(path, n_chains=config.n_chains, scenes=config.scenes, image_size=config.image_size,
                                  gripper_size=config.gripper_size)
    data = prepare_dtm_data(demos, config, device)
    vocab, train_idx = data["vocab"], data["train"]
    print(f"data: {path}: {len(data['rgb'])} frames, {len(demos['seg_start'])} segments, {len(np.unique(demos['seg_chain']))} "
          f"chains; train {len(train_idx)} samples ({np.sum(train_idx >= len(data['rgb']))} of them handovers), "
          f"held out {len(data['val'])} frames of {len(data['val_chains'])} chains; vocabulary {len(vocab)} words")
    save_label_figure(demos, data, config)
    val_pick, eval_pick, task_mean, left_out = held_out_frames(demos, data, config)
    # 2. model, its weights' moving average and a warm-up + cosine learning-rate schedule
    model, ema_model, optimiser, schedule = build_dtm(config, vocab, device)
    # 3. train: Eq. (6) on random training frames; the whole training state is saved every save_every steps
    generator = torch.Generator().manual_seed(config.seed)
    resume_path = os.path.join("runs", "dtm_resume.pt")
    parts = {"model": model, "ema": ema_model, "optimiser": optimiser, "schedule": schedule}
    done = load_training_state(resume_path, config, parts, generator, "python train.py --stage dtm") if resume else 0
    t0, losses = time.time(), []
    for step in range(done + 1, config.steps + 1):
        idx = train_idx[torch.randint(len(train_idx), (config.batch_size,), generator=generator)]
        losses.append(dtm_step(model, ema_model, optimiser, schedule, dtm_batch(data, idx, generator), step, config))
        if step % config.log_every == 0 or step == config.steps:
            ms = (time.time() - t0) / (step - done) * 1000
            print(f"step {step:5d}/{config.steps}  loss {np.mean(losses[-config.log_every:]):.4f}  "
                  f"{ms:.0f} ms/step  ETA {ms * (config.steps - step) / 1000:.0f} s", flush=True)
        if step % config.val_every == 0 or step == config.steps:
            (ade, fde, _), _ = dtm_errors(ema_model, *dtm_batch(data, val_pick), method="ddim",
                                          steps=config.ddim_steps, seed=config.seed)
            print(f"  validation ({len(val_pick)} held-out frames, DDIM-{config.ddim_steps}): ADE {ade:.2f} px  FDE {fde:.2f} px",
                  flush=True)
        if step % config.save_every == 0 and step < config.steps:
            save_training_state(resume_path, config, step, parts, generator)
    # 4. evaluate on held-out frames: DDPM-K and DDIM against two baselines that know the task
    print(f"\nheld-out frames: {len(eval_pick)} from {len(data['val_chains'])} chains never trained on, errors in pixels of "
          f"the {config.image_size} x {config.image_size} image" +
          (f" ({left_out} frames of tasks absent from training left out)" if left_out else ""))
    metrics = dtm_table(ema_model, *dtm_batch(data, eval_pick), torch.from_numpy(task_mean).to(device),
                        ddim_steps=config.ddim_steps, seed=config.seed) if len(eval_pick) else {}
    # 5. save the checkpoint (everything load_dtm needs) and the picture: three noise seeds per held-out frame
    save_checkpoint({"format": dtm.CHECKPOINT_FORMAT, "config": dataclasses.asdict(config),
                     "model_kwargs": dtm_model_kwargs(config, vocab), "model": ema_model.state_dict(),
                     "vocab": vocab.to_dict(), "data": path, "metrics": metrics}, os.path.join("runs", "dtm.pt"))
    save_sample_figure(ema_model, demos, data, config)
    print(f"saved runs/dtm.pt, runs/dtm_labels.png and runs/dtm_samples.png ({time.time() - t0:.0f} s since training started)")
    return metrics


# ---- stage 2: policy ----
def prepare_policy_data(demos, policy, vocab, device):
    """The demos as tensors, once (shapes below); hand (T, 3, G, G) uint8, state, action (T, 7), tokens (T, L)."""
    config = policy.config
    ntraj = dtm.make_labels(demos["ee_xyz"], demos["seg_start"], demos["seg_end"], demos["intrinsics"],
                            demos["extrinsics"], int(demos["image_size"]), n_points=config.n_points)  # (T, N, 3)
    rgb = torch.from_numpy(demos["rgb_static"]).permute(0, 3, 1, 2)  # (T, 3, I, I) uint8
    patches = torch.cat([policy.encode_images(chunk.to(device).float() / 255).half().cpu()
                         for chunk in rgb.split(256)])  # (T, P, image_dim) float16: half the memory
    video = torch.cat([torch.nn.functional.avg_pool2d(chunk.float(), config.image_size // config.video_size).round().to(torch.uint8)
                       for chunk in rgb.split(1024)])  # (T, 3, V, V) uint8
    tokens = torch.stack([vocab.encode(text) for text in demos["seg_instruction"]])  # (S, L)
    segment = torch.from_numpy(np.repeat(np.arange(len(tokens)), demos["seg_end"] - demos["seg_start"]))  # (T,) frame -> segment
    per_frame = {key: torch.from_numpy(demos[f"seg_{key}"])[segment] for key in ("start", "end", "chain")}  # (T,) each
    return {"patches": patches, "rgb": rgb, "hand": torch.from_numpy(demos["rgb_gripper"]).permute(0, 3, 1, 2),
            "state": torch.from_numpy(demos["state"]), "action": torch.from_numpy(demos["action"]),
            "ntraj": torch.from_numpy(ntraj), "video": video, "tokens": tokens[segment], **per_frame}


def sample_windows(data, frames, config, generator):
    """B windows of H frames ending at random `frames`, padded at segment starts (GR-1): patches (B, H, P, image_dim),
    hand (B, H, 3, G, G), state, action (B, H, 7), tokens (B, L), ntraj (B, H, N, 3), valid, video (B, H, 3, V, V)."""
    B, H = config.batch_size, config.history
    t = frames[torch.randint(len(frames), (B,), generator=generator)]  # (B,) last frame of each window
    start, end = data["start"][t, None], data["end"][t, None]  # (B, 1)
    idx = t[:, None] - H + 1 + torch.arange(H)  # (B, H) frame of each step
    valid, idx = idx >= start, torch.maximum(idx, start)  # (B, H) each: steps before the segment repeat its first frame
    ntraj = data["ntraj"][idx]  # (B, H, N, 3) each step's p_{t:T}: trajectory input and L_traj target (Sec. III-D)
    future = torch.minimum(idx + config.video_ahead, end - 1)  # (B, H) the frame L_video predicts
    batch = {"patches": data["patches"][idx].float(), "hand": data["hand"][idx].float() / 255, "state": data["state"][idx],
             "tokens": data["tokens"][t], "valid": valid, "action": data["action"][idx], "ntraj": ntraj,
             "video": data["video"][future].float() / 255}
    if config.shift_px or config.train_image_encoder:  # the frames themselves, for `fresh_patches`
        batch["rgb"] = data["rgb"][idx].float() / 255  # (B, H, 3, I, I)
    return batch


def random_shift(x, pad, generator):
    """x (B, H, 3, S, S): each window's frames shifted by one random offset of up to pad pixels, edges repeated (DrQ)."""
    B, H, C = x.shape[:3]
    du, dv = torch.randint(0, 2 * pad + 1, (2, B), generator=generator)  # a crop at (dv, du) of the frame padded by pad
    return move_frames(x.flatten(1, 2), pad - du, pad - dv).unflatten(1, (H, C))


def fresh_patches(policy, batch, generator=None):
    """The baseline's recipe on a `sample_windows` batch: cameras shifted (given a generator), frames encoded anew."""
    c = policy.config
    if c.shift_px and generator is not None:
        batch["rgb"] = random_shift(batch["rgb"], c.shift_px, generator)
        batch["hand"] = random_shift(batch["hand"], max(1, c.shift_px // 2), generator)
    B, H = batch["rgb"].shape[:2]
    with torch.set_grad_enabled(c.train_image_encoder and torch.is_grad_enabled()):
        batch["patches"] = policy.image_encoder(batch["rgb"].flatten(0, 1)).view(B, H, -1, c.image_dim)
    return batch


@torch.no_grad()
def validate_policy(policy, data, frames, config, device, n_batches=8):
    """Error of held-out windows' last (executed) action, same windows each call -> (|arm error|, gripper accuracy)."""
    policy.eval()
    generator, arm_err, gripper_ok = torch.Generator().manual_seed(1234), [], []
    for _ in range(n_batches):
        b = {k: v.to(device) for k, v in sample_windows(data, frames, config, generator).items()}
        if "rgb" in b:
            b = fresh_patches(policy, b)  # not shifted
        out = policy(b["patches"], b["hand"], b["state"], b["tokens"], b["ntraj"], b["valid"])
        arm_err.append((out["arm"][:, -1] - b["action"][:, -1, :6]).abs().mean(-1))  # (B,)
        gripper_ok.append(((out["gripper_logit"][:, -1] > 0) == (b["action"][:, -1, 6] > 0)).float())  # (B,)
    policy.train()
    return torch.cat(arm_err).mean().item(), torch.cat(gripper_ok).mean().item()


def policy_step(policy, optimizer, scheduler, batch, step):
    """One optimiser step of Eq. (7) on a batch of `sample_windows`; returns the loss terms."""
    out = policy(batch["patches"], batch["hand"], batch["state"], batch["tokens"], batch["ntraj"], batch["valid"])
    terms = policy_loss(out, batch["action"], batch["video"], batch["ntraj"], batch["valid"], policy.config)
    check_finite(step, terms)
    optimizer.zero_grad(set_to_none=True)
    terms["loss"].backward()
    torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
    optimizer.step()
    scheduler.step()
    return terms


def policy_config(preset, overrides, use_traj):
    """The preset (for the baseline BASELINE_STEPS x steps, BASELINE_RECIPE), then overrides; the data sets `fixed`."""
    if preset not in PRESETS:
        raise SystemExit(f"error: unknown policy preset {preset!r}; choose from {', '.join(PRESETS)}")
    config = PolicyConfig(**PRESETS[preset])
    if not use_traj:
        config = dataclasses.replace(config, steps=BASELINE_STEPS * config.steps, **BASELINE_RECIPE)
    return apply_overrides(config, overrides,
                           fixed=("use_traj", "image_size", "gripper_size", "image_dim", "vocab_size", "max_len", "n_points"))


def train_policy(preset, overrides, device, use_traj, resume=False):
    """Stage 2: train the DTP (use_traj) or the GR-1 baseline (Eq. 7) on runs/dtm.pt's demonstrations; returns the path."""
    # 1. data: the DTM's demonstrations, frozen image encoder and vocabulary (every phrasing of every task), a split by chain
    t_start, config = time.time(), policy_config(preset, overrides, use_traj)  # the fixed fields are set below
    dtm_model, vocab, dtm_config, data_path = dtm.load_dtm(os.path.join("runs", "dtm.pt"))
    demos = sim.load_demonstrations(data_path)
    config = dataclasses.replace(config, use_traj=use_traj, image_size=int(demos["image_size"]),
                                 gripper_size=int(demos["gripper_size"]), image_dim=dtm_config.dim,
                                 vocab_size=len(vocab), max_len=vocab.max_len, n_points=dtm_config.n_points)
    torch.manual_seed(config.seed)  # the same initial weights and batches for the DTP and the baseline
    policy = DTPPolicy(config).to(device)
    policy.image_encoder.load_state_dict(dtm_model.image_encoder.state_dict())
    t0, data = time.time(), prepare_policy_data(demos, policy, vocab, device)
    chains = data["chain"].unique()  # sorted
    n_val = max(1, round(config.val_fraction * len(chains)))
    if len(chains) <= n_val:
        raise SystemExit(f"error: {len(chains)} chains in the data: too few to hold {n_val} out for validation")
    is_val = torch.isin(data["chain"], chains[-n_val:])  # (T,) the last chains are held out
    train_frames, val_frames = torch.nonzero(~is_val)[:, 0], torch.nonzero(is_val)[:, 0]
    print(f"policy data: {data_path}: {len(train_frames)} training frames, {len(val_frames)} validation frames "
          f"({len(chains) - n_val} + {n_val} chains), prepared in {time.time() - t0:.1f} s")
    # 2. model: state stats from the training frames; AdamW on the unfrozen weights, warm-up, cosine to 10 % (nanoGPT)
    policy.state_encoder.set_stats(data["state"][train_frames].to(device))
    policy.train()
    trainable = [p for p in policy.parameters() if p.requires_grad]
    n_frozen = sum(p.numel() for p in policy.parameters() if not p.requires_grad)
    print(f"{'DTP' if use_traj else 'GR-1 baseline (no trajectory)'}: {sum(p.numel() for p in trainable) / 1e6:.2f} M "
          f"trained parameters (+ {n_frozen / 1e6:.2f} M frozen in the image encoder), device {device}")
    generator = torch.Generator().manual_seed(config.seed)  # batches: their own stream, identical for both
    optimizer = torch.optim.AdamW(trainable, lr=config.lr, weight_decay=config.weight_decay, fused=True)  # as train_dtm's
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: min(1.0, (step + 1) / max(1, config.warmup)) *
                                                  (0.1 + 0.45 * (1 + math.cos(math.pi * min(1.0, step / config.steps)))))
    # 3. train: L_DTP = w_traj L_traj + w_action L_action + w_video L_video (Eq. 7); the training state every save_every steps
    resume_path = os.path.join("runs", "policy_resume.pt" if use_traj else "policy_baseline_resume.pt")
    parts = {"policy": policy, "optimiser": optimizer, "schedule": scheduler}
    command = f"python train.py --stage policy{'' if use_traj else ' --no-traj'}"
    done = load_training_state(resume_path, config, parts, generator, command) if resume else 0
    t0, sums = time.time(), {}
    for step in range(done + 1, config.steps + 1):
        batch = {k: v.to(device) for k, v in sample_windows(data, train_frames, config, generator).items()}
        if "rgb" in batch:
            batch = fresh_patches(policy, batch, generator)
        terms = policy_step(policy, optimizer, scheduler, batch, step)
        sums = {k: sums.get(k, 0.0) + v.item() for k, v in terms.items()}
        if step % config.log_every == 0 or step == config.steps:
            ms, n = 1000 * (time.time() - t0) / (step - done), (step - 1) % config.log_every + 1  # n: steps since the last line
            losses = "  ".join(f"{k} {v / n:.4f}" for k, v in sums.items())
            print(f"step {step:5d}/{config.steps}  {losses}  {ms:.0f} ms/step  ETA {ms * (config.steps - step) / 1000:.0f} s",
                  flush=True)
            sums = {}
        if step % config.val_every == 0 or step == config.steps:
            arm, grip = validate_policy(policy, data, val_frames, config, device)
            print(f"  validation (held-out chains): arm |error| {arm:.4f} (action units), gripper accuracy {grip:.3f}", flush=True)
        if step % config.save_every == 0 and step < config.steps:
            save_training_state(resume_path, config, step, parts, generator)
    # 4. save: weights with the state normalisation, config and vocabulary (load_policy rebuilds from it)
    path = save_checkpoint(make_checkpoint(policy.cpu(), vocab), os.path.join("runs", f"policy{'' if use_traj else '_baseline'}.pt"))
    print(f"wrote {path} ({time.time() - t0:.0f} s of training, {time.time() - t_start:.0f} s in all)")
    return path


# ---- command line ----
def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stage", required=True, choices=["dtm", "policy"])
    parser.add_argument("--preset", default="tiny", help="named preset of the stage's config (default: tiny)")
    parser.add_argument("--no-traj", action="store_true", help="stage policy: train the GR-1 baseline without trajectory tokens")
    parser.add_argument("--device", default="auto", help="auto (cuda, mps, cpu), or force one")
    parser.add_argument("--resume", action="store_true", help="carry on from runs/<stage>_resume.pt (same options)")
    args, overrides = parser.parse_known_args(argv)
    if args.stage == "dtm" and args.no_traj:
        parser.error("--no-traj only applies to --stage policy")
    try:
        if args.stage == "dtm":
            return train_dtm(args.preset, overrides, dtm.pick_device(args.device), args.resume)
        return train_policy(args.preset, overrides, dtm.pick_device(args.device), not args.no_traj, args.resume)
    except sim.FileError as err:  # a missing, stale or corrupt file: one line that says what to do
        raise SystemExit(f"error: {err}") from None


if __name__ == "__main__":
    main()  # argparse reads sys.argv[1:]
