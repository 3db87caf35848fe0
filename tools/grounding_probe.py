"""Does WordGrounding learn to find each block? Trains the DTM's grounding alone, in two minutes instead of ten.

Trains only what the DTM's predicted end depends on (dtm.WordGrounding, the text encoder, end_offset), on the end loss
MSE(end_hat, p_T) of dtm.DiffusionTrajectoryModel.loss (AdamW at DTMConfig's lr, no schedule, no EMA), with train_dtm's
augmentations (the blocks recoloured, the table repainted unless --no-repaint), then prints how far end_hat lands from the label's end at the subtask starts of
data/grounding_<scene>.npz (tools/diagnose.py --grounding's chains), per kind of task and per block colour. No
denoiser and no sampling: this is the grounding branch alone, which decides where a block plan ends (log entry 39).

    python tools/grounding_probe.py                     # data/demos_tiny.npz -> data/grounding_A.npz
    python tools/grounding_probe.py --no-repaint --seed 1
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dtm  # noqa: E402
import sim  # noqa: E402
import train  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", default=os.path.join("data", "demos_tiny.npz"))
    parser.add_argument("--scene", choices=sim.SCENES, default="A", help="the grounding chains' scene")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-repaint", action="store_true", help="keep every frame's own table colour")
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    config = dtm.DTMConfig()
    try:
        d = train.load_or_collect_demos(args.data, n_chains=config.n_chains, scenes=config.scenes,
                                        image_size=config.image_size, gripper_size=config.gripper_size)
        e = train.load_or_collect_demos(os.path.join("data", f"grounding_{args.scene}.npz"), n_chains=40,
                                        scenes=(args.scene,), image_size=config.image_size,
                                        gripper_size=config.gripper_size, seed=900_000)
    except sim.FileError as err:
        raise SystemExit(f"error: {err}") from None
    vocab = dtm.Vocabulary.build([str(s) for s in d["seg_instruction"]] +
                                 [text for task in sim.TASKS.values() for text in task.instructions])
    colours = torch.tensor([rgba[:3] for rgba in sim.BLOCK_COLOURS.values()])               # (C, 3)
    colour_tokens = torch.stack([vocab.encode(c)[0] for c in sim.BLOCK_COLOURS])            # (C,)
    ends = torch.from_numpy(dtm.make_labels(d["ee_xyz"], d["seg_start"], d["seg_end"], d["intrinsics"],
                                            d["extrinsics"], config.image_size, config.n_points)[:, -1])  # (T, 2)
    frame_seg = np.repeat(np.arange(len(d["seg_start"])), d["seg_end"] - d["seg_start"])    # (T,)
    tokens_seg = torch.stack([vocab.encode(str(s)) for s in d["seg_instruction"]])          # (S, L)
    table_of = torch.tensor([sim.SCENE_LAYOUTS[str(s)]["table"][:3] for s in d["seg_scene"]])  # (S, 3)
    rgb_all = torch.from_numpy(d["rgb_static"]).permute(0, 3, 1, 2)                          # (T, 3, I, I) uint8
    model = dtm.DiffusionTrajectoryModel(image_size=config.image_size, vocab_size=len(vocab), max_len=vocab.max_len,
                                         n_points=config.n_points, dim=config.dim, layers=config.layers,
                                         heads=config.heads, K=config.K, prediction=config.prediction)

    def predicted_end(rgb, tokens):  # DiffusionTrajectoryModel.condition's end_hat, without the image tokens
        words, keep = model.text_encoder.words(tokens)
        return model.grounding(rgb, tokens)[0] + model.end_offset(model.text_encoder.mean(words, keep))

    params = {id(p): p for m in (model.grounding, model.text_encoder, model.end_offset) for p in m.parameters()}
    optimiser = torch.optim.AdamW(params.values(), lr=config.lr, weight_decay=config.weight_decay)
    generator, t0 = torch.Generator().manual_seed(args.seed), time.time()
    for step in range(args.steps):
        idx = torch.randint(len(frame_seg), (config.batch_size,), generator=generator)
        seg = torch.from_numpy(frame_seg[idx.numpy()])
        rgb, tokens = rgb_all[idx].float() / 255.0, tokens_seg[seg]
        perm = torch.rand((len(rgb), len(colours)), generator=generator).argsort(1)
        rgb, tokens = train.recolour_blocks(rgb, tokens, perm, colours, colour_tokens)
        paint = 0.2 + 0.7 * torch.rand((len(rgb), 3), generator=generator)                 # as train_dtm draws it
        if not args.no_repaint:
            rgb = train.repaint_table(rgb, table_of[seg], paint)
        loss = torch.nn.functional.mse_loss(predicted_end(rgb, tokens), ends[idx])
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    print(f"{args.steps} steps in {time.time() - t0:.0f} s, last loss {loss.item():.4f} "
          f"({'own tables' if args.no_repaint else 'tables repainted'}, seed {args.seed})")

    starts = e["seg_start"]
    labels = dtm.make_labels(e["ee_xyz"], e["seg_start"], e["seg_end"], e["intrinsics"], e["extrinsics"],
                             config.image_size, config.n_points)[starts, -1]                # (S, 2)
    texts = [str(t) for t in e["seg_instruction"]]
    with torch.no_grad():
        end_hat = predicted_end(torch.from_numpy(e["rgb_static"][starts]).permute(0, 3, 1, 2).float() / 255.0,
                                torch.stack([vocab.encode(t) for t in texts]))
    error = np.linalg.norm(end_hat.numpy() - labels, axis=1) * config.image_size / 2          # (S,) pixels
    names = e["task_names"][e["seg_task"]]
    groups = {kind: np.array([(n[:4] if n[:4] in ("push", "lift") else "fixture") == kind for n in names])
              for kind in ("push", "lift", "fixture")}
    groups |= {colour: np.array([f" {colour} " in f" {t} " for t in texts]) for colour in sim.BLOCK_COLOURS}
    for name, m in groups.items():
        print(f"{name:8s} {m.sum():3d} subtasks: end_hat {error[m].mean():5.2f} px from the label's end "
              f"(median {np.median(error[m]):.2f})")


if __name__ == "__main__":
    main()
