"""Where does the closed loop fail: the DTM's plans or the policy; on the way, or where the task is done?

Plays chains' first subtasks (what SR@1 measures) with evaluate.py's agent, its plans made by the DTM or (--trajectory
oracle) the expert's path from where the arm is: what perfect plans reach. Each step's xyz action is compared with the
expert's; per category: done, reached but not done (within REACH_M of where the expert acts), never reached.

    python tools/diagnose.py --trajectory oracle --whole --chains 100   # whole chains, the expert's path in each
    python tools/diagnose.py --policy baseline --validation --chains 100   # where the GR-1 baseline fails
    python tools/diagnose.py --grounding                       # the DTM alone: does it find the block it is told?
"""
import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dtm  # noqa: E402
import evaluate  # noqa: E402
import sim  # noqa: E402
import train  # noqa: E402

REACH_M = 0.02  # within 2 cm of where the expert acts: about one pixel of the static camera


def expert_plan(env, chain, seed, task, instruction, n_points, actions=()):
    """The expert's grasp-point path (T, 3) world xyz, recorded as demonstrations are, from where `actions` lead (a
    reset and the same actions replay a state bit for bit) -> (its label at its start (N, 3), steps, path)."""
    obs = env.reset(seed=seed, options={"initial_state": chain.initial_state})[0]
    for action in actions:
        obs = env.step(action)[0]
    record = {"ee_xyz": []}
    _, steps, _ = sim.run_subtask(env, sim.Expert(env), task, instruction, obs, record=record,
                                  follow_through=sim.FOLLOW_THROUGH)
    path, camera = np.array(record["ee_xyz"]), env.camera  # (T, 3)
    plan = dtm.make_labels(path, [0], [len(path)], camera.intrinsics, camera.extrinsics, env.image_size, n_points)[0]
    return plan, steps, path


class ExpertPathAgent:
    """evaluate.PolicyAgent given, as each plan, the expert's path from where the chain is: a second env replays the
    chain's actions so far, so a stuck replan gets the expert's path from where the gripper is stuck."""

    def __init__(self, runner, env):
        self.replay = sim.TabletopEnv(env.scene, env.image_size, env.gripper_size)
        self.n_points = runner.config.n_points
        self.agent = evaluate.PolicyAgent(runner, env.camera, self.expert_path)

    def start_chain(self, seed):
        self.chain, self.seed, self.actions = sim.sample_chain(seed), seed, []

    def play(self, env, n_chains, offset):  # evaluate.evaluate_chains, each chain's seed told before it starts
        chains, t0 = [], time.time()
        for seed in range(offset, offset + n_chains):
            self.start_chain(seed)
            chains.append(evaluate.play_chain(env, self, seed))
            print(f"chain {len(chains)}/{n_chains}: {chains[-1]['n_done']}/5 done", flush=True)
        return evaluate.summarise(chains, seconds=time.time() - t0, scene=env.scene, step_budget=sim.STEP_BUDGET)

    def expert_path(self, rgb, instruction, start, seed):  # the planner: the chain's actions so far take the replay
        return expert_plan(self.replay, self.chain, self.seed, self.task, instruction, self.n_points, self.actions)[0]

    def reset(self, task, instruction):
        self.task = task
        self.agent.reset(task, instruction)

    def act(self, obs):
        self.actions.append(self.agent.act(obs))
        return self.actions[-1]


class ComparedAgent:
    """An agent that records |agent - expert| per step and the grasp point's world xyz before each action."""

    def __init__(self, agent, env):
        self.agent, self.expert = agent, sim.Expert(env)

    def reset(self, task, instruction):
        self.agent.reset(task, instruction)
        self.expert.reset(task, instruction)
        self.errors, self.xyz = [], []

    def act(self, obs):
        self.xyz.append(self.expert.env.grasp_pose()[0])
        action = self.agent.act(obs)
        self.errors.append(np.abs(action[:3] - self.expert.act(obs)[:3]).mean())
        return action


def first_subtasks(env, own_agent, trajectory, n_chains, offset):
    """The chains' first subtasks, a line each, then per category: done, reached but not done, never reached.
    Returns [(task, done)]."""
    runner, attempts, phases = own_agent.runner, [], {}
    oracle_agent = ExpertPathAgent(runner, env) if trajectory == "oracle" else None
    for i in range(n_chains):
        chain = sim.sample_chain(offset + i)
        task = chain.tasks[0]
        instruction = sim.instruction_for(task, np.random.default_rng(offset + i))  # as sim.run_chain draws it
        _, expert_steps, path = expert_plan(env, chain, offset + i, task, instruction, runner.config.n_points)
        if trajectory == "oracle":
            oracle_agent.start_chain(offset + i)
        # the same agent evaluate.py runs, the DTP's plans made by the DTM or by the expert's own path
        agent = ComparedAgent(own_agent if trajectory == "dtm" else oracle_agent, env)
        obs, _ = env.reset(seed=offset + i, options={"initial_state": chain.initial_state})
        ok, steps, _ = sim.run_subtask(env, agent, task, instruction, obs)
        attempts.append((task, ok))
        closest = np.linalg.norm(np.array(agent.xyz) - path[path[:, 2].argmin()], axis=1).min()
        phases.setdefault(sim.TASKS[task].category, []).append((ok, closest))
        e = np.array(agent.errors)
        late = f"{e[20:].mean():.2f}" if len(e) > 20 else "  - "
        print(f"{i:4d} {task:24s} {'done' if ok else 'fail'} in {steps:3d} steps (expert {expert_steps:3d}); "
              f"|a - expert| steps 0-4 {e[:5].mean():.2f}, 5-19 {e[5:20].mean():.2f}, 20+ {late}", flush=True)
    print(f"\nfirst subtasks per category: {'n':>4s} {'done':>5s} {'reached, not done':>18s} {'never reached':>14s} "
          f"{'closest cm (median)':>20s}")
    for category, rows in sorted(phases.items()) + [("all", sum(phases.values(), []))]:
        done, closest = np.array([d for d, _ in rows]), np.array([c for _, c in rows])
        reached = ~done & (closest < REACH_M)
        print(f"  {category:26s} {len(rows):4d} {done.sum():5d} {reached.sum():18d} {(~done & ~reached).sum():14d} "
              f"{100 * np.median(closest):20.1f}")
    return attempts


def grounding(scene, seeds=4):
    """The DTM alone at 40 fresh chains' subtask starts: FDE per kind, colour (one far off: a filter never formed) and
    fixture (one far off: a learned layout); then told the wrong colour: far off if the DTM reads the word."""
    model, vocab, config, _ = dtm.load_dtm(os.path.join(evaluate.RUNS, "dtm.pt"))
    # 1. the subtask starts: frames, labels, instructions, kinds push / lift / fixture / hidden (no pixel shows it)
    d = train.load_or_collect_demos(os.path.join("data", f"grounding_{scene}.npz"), n_chains=40, scenes=(scene,),
                                    image_size=config.image_size, gripper_size=config.gripper_size, seed=900_000)
    starts, names, right = d["seg_start"], d["task_names"][d["seg_task"]], [str(t) for t in d["seg_instruction"]]
    labels = torch.from_numpy(dtm.make_labels(d["ee_xyz"], starts, d["seg_end"], d["intrinsics"], d["extrinsics"],
                                              config.image_size, config.n_points)[starts])  # (S, N, 3)
    rgb = torch.from_numpy(d["rgb_static"][starts]).permute(0, 3, 1, 2).float() / 255  # (S, 3, H, W)
    kinds = np.array([n[:4] if n[:4] in ("push", "lift") else "fixture" for n in names])  # (S,)
    colours = list(sim.BLOCK_COLOURS)
    named = torch.tensor([next((i + 1 for i, c in enumerate(colours) if c in str(n)), 0) for n in names])  # (S,)
    index = train.block_index(rgb, torch.tensor([sim.BLOCK_COLOURS[c][:3] for c in colours]))  # (S, H, W)
    shown = (index == named.view(-1, 1, 1)).flatten(1).any(1) & (named > 0)  # (S,) the named block in view
    kinds[(kinds != "fixture") & ~shown.numpy()] = "hidden"

    # 2. the plans' end points, told the right colour and the wrong one
    def fde(instructions):  # (S,) px from the label's end, mean over `seeds` noise seeds
        tokens = torch.stack([vocab.encode(text) for text in instructions])  # (S, L)
        ends = [model.sample(rgb, tokens, method="ddim", steps=config.ddim_steps, start=labels[:, 0],
                             generator=torch.Generator().manual_seed(seed))[:, -1] for seed in range(seeds)]
        return np.mean([((e - labels[:, -1])[:, :2].norm(dim=-1) * config.image_size / 2).numpy() for e in ends], 0)

    wrong = [next((t.replace(c, n) for c, n in zip(colours, colours[1:] + colours[:1]) if f" {c} " in f" {t} "), t)
             for t in right]  # each block colour told as the next one: red -> blue -> pink -> red
    e_right, e_wrong = fde(right), fde(wrong)
    # 3. per group
    category = {text: task.category for task in sim.TASKS.values() for text in task.instructions}
    groups = {kind: kinds == kind for kind in ("push", "lift", "fixture", "hidden")}
    groups |= {c: np.array([f" {c} " in f" {t} " for t in right]) & (kinds != "hidden") for c in colours}
    groups |= {name: np.array([category[t] == name for t in right]) for name in train.FIXTURE_ANCHORS}
    for name, m in groups.items():
        print(f"{name:8s} {m.sum():3d} subtasks: FDE {e_right[m].mean():5.2f} px (median {np.median(e_right[m]):.2f}), "
              f"within 2 px {np.mean(e_right[m] < 2):.2f}")
    blocks = np.isin(kinds, ("push", "lift"))  # in view
    print(f"block tasks in view told the wrong colour: FDE {e_wrong[blocks].mean():5.2f} px from the right block's "
          f"end (told the right colour: {e_right[blocks].mean():.2f} px)")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policy", choices=["dtp", "baseline"], default="dtp")
    parser.add_argument("--trajectory", choices=["dtm", "oracle"], default="dtm", help="the DTP's plans")
    parser.add_argument("--chains", type=int, default=20)
    parser.add_argument("--validation", action="store_true", help="validation chains (seeds 800,000 + i)")
    parser.add_argument("--scene", choices=sim.SCENES, default="A")
    parser.add_argument("--json", help="write the success rates (overall, per category, per task) here")
    parser.add_argument("--whole", action="store_true", help="with --trajectory oracle: whole chains, every subtask "
                        "given the expert's path from where the chain is (compare evaluate.py --chains N)")
    parser.add_argument("--grounding", action="store_true", help="the DTM alone: does it read the colour word?")
    parser.add_argument("--device", default="auto", help="auto (cuda, mps, cpu), or force one")
    args = parser.parse_args(argv)
    if args.whole and args.trajectory != "oracle":
        parser.error("--whole plays evaluate.py's chains with --trajectory oracle (the DTM's: evaluate.py --chains N)")
    if args.policy == "baseline" and (args.trajectory != "dtm" or args.whole):
        parser.error("the baseline reads no plan: --trajectory and --whole are for the DTP")
    if args.chains < 1:
        parser.error(f"--chains must be >= 1, got {args.chains}")
    torch.set_num_threads(1)
    try:
        if args.grounding:
            return grounding(args.scene)
        env, own_agent = evaluate.make_agent(args.policy, scene=args.scene, runs_dir=evaluate.RUNS,
                                             device=dtm.pick_device(args.device))
    except sim.FileError as err:
        raise SystemExit(f"error: {err}") from None
    offset = sim.VALIDATION_SEED_OFFSET if args.validation else sim.EVAL_SEED_OFFSET
    if args.whole:  # evaluate.py's chains and tables, the expert's path as every plan
        results = ExpertPathAgent(own_agent.runner, env).play(env, args.chains, offset)
        evaluate.print_results(results, "expert path")
        if args.json:
            evaluate.write_json({**results, "trajectory": "oracle", "seed_offset": offset}, args.json)
        return results
    attempts = first_subtasks(env, own_agent, args.trajectory, args.chains, offset)
    (per_task, per_cat), rate = evaluate.success_table(attempts), float(np.mean([ok for _, ok in attempts]))
    print(f"{args.policy}{', trajectory=' + args.trajectory if args.policy == 'dtp' else ''}: first subtask done in "
          f"{rate:.2f} of {len(attempts)} chains (SR@1), {'validation' if args.validation else 'evaluation'} seeds")
    if args.json:  # evaluate.py's keys: SR@1 only, and every subtask here is a first one
        evaluate.write_json({"trajectory": args.trajectory, "seed_offset": offset,
                             "success_rates": [rate], "n_chains": len(attempts), "per_category": per_cat,
                             "first_per_category": per_cat, "per_task": per_task}, args.json)


if __name__ == "__main__":
    main()
