"""Where does the closed loop fail: the DTM's plans, or the policy?

Plays the first subtask of chains (what SR@1 measures) with evaluate.PolicyAgent, its plan made by the DTM or by an
oracle: the expert's own path from the same reset, made into a plan as a label is and followed alike, so the oracle
row is what perfect plans reach. Each step also compares the xyz action with the expert's in the same state.
With --whole it plays evaluate.py's whole chains instead, every subtask given the expert's path from the state the
chain has reached: against evaluate.py's numbers, what the DTM's plans cost in the states later subtasks start in.

    python tools/diagnose.py --trajectory oracle               # perfect plans: the policy's own limit
    python tools/diagnose.py --trajectory dtm --replan 1       # the DTM's plans, a new one every step
    python tools/diagnose.py --trajectory oracle --only lift   # the first 20 chains that start with a lift
    python tools/diagnose.py --trajectory oracle --whole --chains 100   # whole chains, the expert's path in each subtask
    python tools/diagnose.py --per-category 20 --validation    # 20 first subtasks of each category, validation seeds
    python tools/diagnose.py --grounding                       # the DTM alone: does it find the block it is told?
    python tools/diagnose.py --grounding --probe --seed 1      # WordGrounding trained alone, 2 minutes
    python tools/diagnose.py --only push --validation --figure runs/push.png   # the plans, the paths, the gripper
"""
import argparse
import itertools
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dtm  # noqa: E402
import evaluate  # noqa: E402
import sim  # noqa: E402
import train  # noqa: E402


def expert_path(env, chain, seed, task, instruction, actions=()):
    """The expert's grasp-point path (T, 3) world xyz for a subtask of the chain from the state `actions` lead to from
    the chain's reset, followed through as the demonstrations are (sim.FOLLOW_THROUGH), and its steps to success."""
    obs, record = env.reset(seed=seed, options={"initial_state": chain.initial_state})[0], {"ee_xyz": []}
    for action in actions:
        obs = env.step(action)[0]
    _, steps, _ = sim.run_subtask(env, sim.Expert(env), task, instruction, obs, record=record,
                                  follow_through=sim.FOLLOW_THROUGH)
    return np.array(record["ee_xyz"]), steps


def expert_plan(env, chain, seed, task, instruction, n_points, actions=()):
    """The expert's path for a subtask of the chain from the state `actions` lead to from the chain's reset (none: its
    first subtask; PyBullet repeats the same actions from the same reset bit for bit, ../shared/PYBULLET_NOTES.md),
    followed through as the demonstrations are (sim.FOLLOW_THROUGH), made into a plan as a label is at the subtask's
    first frame (dtm.make_labels). Returns (plan (N, 3) normalised points, the expert's steps to success)."""
    path, steps = expert_path(env, chain, seed, task, instruction, actions)
    return dtm.make_labels(path, [0], [len(path)], env.camera.intrinsics, env.camera.extrinsics, env.image_size,
                         n_points)[0], steps


class ExpertPathAgent:
    """--whole: evaluate.PolicyAgent in whole chains, every subtask's plan the expert's path from the state the chain
    has reached (`expert_plan` in a second env that replays the chain's reset and the actions taken so far), so that
    against evaluate.py's chains it tells what the DTM's plans cost in the states a chain reaches."""

    def __init__(self, runner, env):
        self.replay, self.n_points = sim.TabletopEnv(env.scene, env.image_size, env.gripper_size), runner.config.n_points
        self.agent = evaluate.PolicyAgent(runner, env.camera, lambda *_: self.plan)

    def start_chain(self, chain, seed):  # evaluate.evaluate_chains calls it before sim.run_chain(env, chain, agent, seed=seed)
        self.chain, self.seed, self.actions = chain, seed, []

    def reset(self, task, instruction):
        self.plan, _ = expert_plan(self.replay, self.chain, self.seed, task, instruction, self.n_points, self.actions)
        self.agent.reset(task, instruction)

    def act(self, obs):
        action = self.agent.act(obs)
        self.actions.append(action)
        return action


class ComparedAgent:
    """An agent that also asks the expert what it would do in the same state: |agent - expert| per step; and
    records the gripper's point at every step (where it went, to draw beside the plan it was given)."""

    def __init__(self, agent, env):
        self.agent, self.expert = agent, sim.Expert(env)

    def reset(self, task, instruction):
        self.agent.reset(task, instruction)
        self.expert.reset(task, instruction)
        self.errors, self.points = [], []

    def act(self, obs):
        self.points.append(self.agent.gripper_point(obs))
        action = self.agent.act(obs)
        self.errors.append(np.abs(action[:3] - self.expert.act(obs)[:3]).mean())
        return action


def grounding_chains(scene, config):
    """The subtask starts of 40 fresh chains of the scene (seeds 900,000.., kept in data/grounding_<scene>.npz): frames
    (S, 3, H, W) in [0, 1], labels p_{t:T} (S, N, 3), instructions (S,), kinds (S,) push / lift / fixture / hidden (a
    block task whose block no pixel of the frame shows, most often behind the arm: no grounding can find it)."""
    d = train.load_or_collect_demos(os.path.join("data", f"grounding_{scene}.npz"), n_chains=40, scenes=(scene,),
                                    image_size=config.image_size, gripper_size=config.gripper_size, seed=900_000)
    labels = torch.from_numpy(dtm.make_labels(d["ee_xyz"], d["seg_start"], d["seg_end"], d["intrinsics"], d["extrinsics"],
                                            config.image_size, config.n_points)[d["seg_start"]])  # (S, N, 3) at starts
    rgb = torch.from_numpy(d["rgb_static"][d["seg_start"]]).permute(0, 3, 1, 2).float() / 255  # (S, 3, H, W)
    kinds = np.array([n[:4] if n[:4] in ("push", "lift") else "fixture" for n in d["task_names"][d["seg_task"]]])
    colours = list(sim.BLOCK_COLOURS)
    named = torch.tensor([[next((i + 1 for i, c in enumerate(colours) if c in str(n)), 0)] for n in d["task_names"][d["seg_task"]]])
    index = train.block_index(rgb, torch.tensor([sim.BLOCK_COLOURS[c][:3] for c in colours]))  # (S, H, W)
    shown = ((index == named.view(-1, 1, 1)) & (named.view(-1, 1, 1) > 0)).flatten(1).any(1)   # (S,) the named block in view
    kinds[(kinds != "fixture") & ~shown.numpy()] = "hidden"
    return rgb, labels, [str(text) for text in d["seg_instruction"]], kinds


def print_end_errors(error, instructions, kinds, what):
    """error (S,) pixels from the label's end, per kind of task, per block colour named (a colour filter that never
    formed shows as one colour far off) and per fixture category (keypoints that learned a scene's layout, not the
    fixture, show as one category far off)."""
    category = {text: task.category for task in sim.TASKS.values() for text in task.instructions}
    groups = {kind: kinds == kind for kind in ("push", "lift", "fixture", "hidden")}
    groups |= {colour: np.array([f" {colour} " in f" {t} " for t in instructions]) & (kinds != "hidden")
               for colour in sim.BLOCK_COLOURS}
    groups |= {name: np.array([category[t] == name for t in instructions]) for name in sim.FIXTURE_ANCHORS}
    for name, m in groups.items():
        print(f"{name:8s} {m.sum():3d} subtasks: {what} {error[m].mean():5.2f} px (median {np.median(error[m]):.2f}), "
              f"within 2 px {np.mean(error[m] < 2):.2f}")


def grounding(runs, scene, seeds=4):
    """The DTM alone, sampled as evaluate.py does at the first frame of each subtask of `grounding_chains`. Prints the
    end-point error (FDE, pixels, mean of `seeds` samples) per kind of task and per colour, then for block tasks told
    another block's colour: far off if the DTM reads the colour word."""
    model, vocab, config, _ = dtm.load_dtm(os.path.join(runs, "dtm.pt"))
    rgb, labels, right, kinds = grounding_chains(scene, config)

    def fde(instructions):  # (S,) mean over `seeds` noise seeds of the end point's distance to the label's
        tokens = torch.stack([vocab.encode(text) for text in instructions])  # (S, L)
        ends = [model.sample(rgb, tokens, method="ddim", steps=config.ddim_steps, start=labels[:, 0],
                             generator=torch.Generator().manual_seed(seed))[:, -1] for seed in range(seeds)]
        return np.mean([((e - labels[:, -1])[:, :2].norm(dim=-1) * config.image_size / 2).numpy() for e in ends], 0)

    colours = list(sim.BLOCK_COLOURS)
    wrong = [next((t.replace(c, n) for c, n in zip(colours, colours[1:] + colours[:1]) if f" {c} " in f" {t} "), t)
             for t in right]  # each block colour told as the next one: red -> blue -> pink -> red
    e_right, e_wrong = fde(right), fde(wrong)
    print_end_errors(e_right, right, kinds, "FDE")
    blocks = np.isin(kinds, ("push", "lift"))  # in view
    print(f"block tasks in view told the wrong colour: FDE {e_wrong[blocks].mean():5.2f} px from the right block's "
          f"end (told the right colour: {e_right[blocks].mean():.2f} px)")


def probe_grounding(scene, steps, seed, data):
    """Does WordGrounding learn to find each block and fixture? Trains only what the DTM's predicted end depends on
    (WordGrounding, the text encoder, end_offset) on the demonstrations `data`, on the end and grounding terms of
    dtm.DiffusionTrajectoryModel.loss (AdamW at DTMConfig's lr, no schedule, no EMA), on the frames train_dtm draws
    (the blocks recoloured, the table repainted), in a fraction of a DTM's training time. Then prints how far end_hat
    lands from the label's end at `grounding_chains`' starts: the grounding branch alone, no denoiser, no
    sampling."""
    torch.manual_seed(seed)
    config = dtm.DTMConfig()
    d = train.load_or_collect_demos(data, n_chains=config.n_chains,
                                    scenes=config.scenes, image_size=config.image_size, gripper_size=config.gripper_size)
    rgb_eval, labels, instructions, kinds = grounding_chains(scene, config)
    data = train.prepare_dtm_data(d, config, torch.device("cpu"))  # what train_dtm trains on, every frame drawn
    vocab = data["vocab"]
    model = dtm.DiffusionTrajectoryModel(**train.dtm_model_kwargs(config, vocab))

    def end_hat(rgb, tokens, colour_rgb=None):  # end (B, 3) and heat map: DiffusionTrajectoryModel.predict_end
        return model.predict_end(rgb, tokens, *model.text_encoder.words(tokens), colour_rgb)

    params = {id(p): p for m in (model.grounding, model.text_encoder, model.end_offset) for p in m.parameters()}
    optimiser = torch.optim.AdamW(params.values(), lr=config.lr, weight_decay=config.weight_decay)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(len(data["frame_seg"]), (config.batch_size,), generator=generator)
        rgb, tokens, ntraj, named, own = train.dtm_batch(data, idx, generator)  # augmented as train_dtm's batches
        end, heat = end_hat(rgb, tokens, own)
        loss = model.end_loss(end, heat, ntraj[:, -1], named)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    print(f"{steps} steps, last loss {loss.item():.4f} (seed {seed})")
    with torch.no_grad():
        end = end_hat(rgb_eval, torch.stack([vocab.encode(t) for t in instructions]))[0]
        error = (end - labels[:, -1])[:, :2].norm(dim=-1)
    print_end_errors(error.numpy() * config.image_size / 2, instructions, kinds, "end_hat")


def first_tasks(prefix, n, offset=sim.EVAL_SEED_OFFSET):
    """The indices i of the first n chains (seed offset + i) whose first task starts with prefix."""
    chains = (i for i in itertools.count() if sim.sample_chain(offset + i).tasks[0].startswith(prefix))
    return list(itertools.islice(chains, n))


def per_category(n, offset=sim.EVAL_SEED_OFFSET):
    """The indices of the first n chains of each category of first task (sim.CATEGORIES), in order."""
    first = lambda c: (i for i in itertools.count() if sim.TASKS[sim.sample_chain(offset + i).tasks[0]].category == c)  # noqa: E731
    return sorted(itertools.chain.from_iterable(itertools.islice(first(c), n) for c in sim.CATEGORIES))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectory", choices=["dtm", "oracle"], default="dtm")
    parser.add_argument("--runs", default="runs", help="folder with policy.pt and dtm.pt")
    parser.add_argument("--chains", type=int, default=20)
    parser.add_argument("--only", default="", help="only chains whose first task starts with this, e.g. lift")
    parser.add_argument("--per-category", type=int, default=0, help="instead: the first K chains of each category")
    parser.add_argument("--validation", action="store_true", help="validation chains (seeds 800,000 + i)")
    parser.add_argument("--replan", type=int, default=0, help="DTM: a new plan every K steps (default 0: once per subtask)")
    parser.add_argument("--scene", choices=sim.SCENES, default="A")
    parser.add_argument("--json", help="write the success rates (overall, per category, per task) here")
    parser.add_argument("--figure", help="draw the first 16 subtasks here: the expert's path, the plan, the gripper's path")
    parser.add_argument("--whole", action="store_true", help="with --trajectory oracle: whole chains, every subtask "
                        "given the expert's path from where the chain is (compare evaluate.py --chains N)")
    parser.add_argument("--grounding", action="store_true", help="the DTM alone: does it read the colour word?")
    parser.add_argument("--probe", action="store_true", help="with --grounding: train WordGrounding alone (2 minutes)")
    parser.add_argument("--seed", type=int, default=0, help="with --probe: its initialisation and batches")
    parser.add_argument("--steps", type=int, default=1500, help="with --probe: optimiser steps")
    parser.add_argument("--data", default=os.path.join("data", "demos_tiny.npz"),
                        help="with --probe: the demonstrations it trains on (default data/demos_tiny.npz)")
    parser.add_argument("--device", default="auto", help="auto (cuda, mps, cpu), or force one")
    args = parser.parse_args(argv)
    if args.whole and (args.trajectory != "oracle" or args.only or args.per_category or args.replan or args.figure):
        parser.error("--whole plays evaluate.py's chains with --trajectory oracle (for the DTM's: evaluate.py --chains N); "
                     "--only, --per-category, --replan and --figure are for first subtasks")
    if not any(name.startswith(args.only) for name in sim.TASK_NAMES):
        parser.error(f"no task starts with --only {args.only!r}; tasks: {', '.join(sim.TASK_NAMES)}")
    torch.set_num_threads(1)
    device = dtm.pick_device(args.device)
    try:
        if args.grounding and args.probe:
            return probe_grounding(args.scene, args.steps, args.seed, args.data)
        if args.grounding:
            return grounding(args.runs, args.scene)
        env, dtm_agent = evaluate.make_agent("dtp", scene=args.scene, runs_dir=args.runs, device=device, replan=args.replan)
    except sim.FileError as err:
        raise SystemExit(f"error: {err}") from None
    offset, runner, attempts = sim.VALIDATION_SEED_OFFSET if args.validation else sim.EVAL_SEED_OFFSET, dtm_agent.runner, []
    if args.whole:  # evaluate.py's chains and tables, the expert's path as every plan
        results = evaluate.evaluate_chains(env, ExpertPathAgent(runner, env), n_chains=args.chains, offset=offset)
        evaluate.print_results(results, "expert path")
        if args.json:
            evaluate.write_json({**results, "trajectory": "oracle", "seed_offset": offset}, args.json)
        return results
    shown = []  # (first frame, title, the expert's path, [the plan, the gripper's path]) for --figure
    for i in (per_category(args.per_category, offset) if args.per_category
              else first_tasks(args.only, args.chains, offset)):
        chain = sim.sample_chain(offset + i)
        task = chain.tasks[0]
        instruction = sim.instruction_for(task, np.random.default_rng(offset + i))  # as sim.run_chain draws it
        oracle, expert_steps = expert_plan(env, chain, offset + i, task, instruction, runner.config.n_points)
        # the same agent evaluate.py runs, its plan made by the DTM or by the expert's own path
        agent = ComparedAgent(dtm_agent if args.trajectory == "dtm" else
                              evaluate.PolicyAgent(runner, env.camera, lambda *_, plan=oracle: plan), env)
        obs, _ = env.reset(seed=offset + i, options={"initial_state": chain.initial_state})
        first_frame = obs["rgb_static"]
        ok, steps, _ = sim.run_subtask(env, agent, task, instruction, obs)
        attempts.append((task, ok))
        if args.figure and len(shown) < 16:
            shown.append((first_frame, f"{i} {task} {'done' if ok else 'fail'}", oracle,
                          [agent.agent.plan, np.array(agent.points)]))
        e = np.array(agent.errors)
        late = f"{e[20:].mean():.2f}" if len(e) > 20 else "  - "
        print(f"{i:4d} {task:24s} {'done' if ok else 'fail'} in {steps:3d} steps (expert {expert_steps:3d}); "
              f"|a - expert| steps 0-4 {e[:5].mean():.2f}, 5-19 {e[5:20].mean():.2f}, 20+ {late}", flush=True)
    (per_task, per_cat), rate = evaluate.success_table(attempts), float(np.mean([ok for _, ok in attempts]))
    evaluate.print_success(per_cat, "first subtasks per category")
    print(f"trajectory={args.trajectory} replan={args.replan}: first subtask done in {rate:.2f} of {len(attempts)} "
          f"chains (SR@1), {'validation' if args.validation else 'evaluation'} seeds")
    if args.figure and shown:
        frames, titles, paths, drawn = zip(*shown)
        train.save_trajectory_grid(args.figure, np.stack(frames), titles, np.stack(paths), drawn,
                                   f"white: the expert's path; yellow: the plan fed ({args.trajectory}); cyan: the "
                                   f"gripper's path as run")
        print(f"wrote {args.figure}")
    if args.json:  # evaluate.py's keys: SR@1 only, and every subtask here is a first one
        evaluate.write_json({"trajectory": args.trajectory, "replan": args.replan, "seed_offset": offset,
                             "success_rates": [rate], "n_chains": len(attempts), "per_category": per_cat,
                             "first_per_category": per_cat, "per_task": per_task}, args.json)


if __name__ == "__main__":
    main()
