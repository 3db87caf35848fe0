"""Where does the closed loop fail: the DTM's trajectories, or the policy?

Plays the first subtask of evaluation chains (what SR@1 measures) with the DTP, feeding it either
the DTM's trajectories (as evaluate.py does) or an oracle's: the scripted expert's own path from the
same reset, projected into the camera, from the recorded point nearest the gripper to the end (with
the current gripper pixel first, as in the labels). At every step it also asks the expert what it
would do in the policy's state, and prints the mean |policy - expert| of the xyz action over steps
0-4, 5-19 and 20+.

    python tools/diagnose.py --trajectory oracle          # a perfect DTM: the policy's own limit
    python tools/diagnose.py --trajectory dtm             # the DTM's samples, as in evaluate.py
    python tools/diagnose.py --trajectory dtm --runs runs --chains 20 --replan 1   # a new DTM plan every step
    python tools/diagnose.py --trajectory oracle --only lift   # the first 20 chains that start with a lift
    python tools/diagnose.py --grounding                  # the DTM alone: does it find the block it is told?

--grounding needs only runs/dtm.pt: on 40 fresh chains (seeds 900000.., collected once into
data/grounding_<scene>.npz) it samples the DTM at every subtask's first frame, as evaluate.py does,
and prints the end-point error (FDE, pixels) per kind of task; then again for the block tasks with
the colour word replaced by another colour's. A DTM that reads the colour word ends far from the
true block when told the wrong colour; one that does not, ends as far from it either way.
"""
import argparse
import itertools
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dtm as D  # noqa: E402
import evaluate  # noqa: E402
import sim  # noqa: E402
from policy import PolicyRunner, load_policy  # noqa: E402


def expert_path(env, chain, seed, task, instruction):
    """The expert's grasp-point path (T+1, 3) for the chain's first subtask, from the chain's reset."""
    obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
    record = {"ee_xyz": []}
    sim.run_subtask(env, sim.Expert(env), task, instruction, obs, record=record)
    return np.array(record["ee_xyz"] + [env.ee_position()])


class OracleAgent:
    """The DTP fed the rest of the expert's recorded path (oracle_trajectory) instead of a DTM plan."""

    def __init__(self, runner, env, path):
        self.runner, self.env, self.path = runner, env, path

    def reset(self, task, instruction):
        self.runner.reset(instruction)
        self.progress = 0

    def act(self, obs):
        c = self.runner.config
        traj, self.progress = oracle_trajectory(self.env, self.path, self.progress, c.n_points, c.image_size)
        return self.runner.act(obs["rgb"], obs["state"], traj=traj)


class ComparedAgent:
    """An agent that also asks the expert what it would do in the same state: |agent - expert| per step."""

    def __init__(self, agent, env):
        self.agent, self.expert = agent, sim.Expert(env)

    def reset(self, task, instruction):
        self.agent.reset(task, instruction)
        self.expert.reset(task, instruction)
        self.errors = []

    def act(self, obs):
        action = self.agent.act(obs)
        self.errors.append(np.abs(action[:3] - self.expert.act(obs)[:3]).mean())
        return action


def oracle_trajectory(env, path, progress, n_points, image_size, window=8):
    """The rest of the expert's path from the point nearest the gripper, as normalised p_{t:T} (N, 2), and the
    new progress. As in evaluate.remaining_plan the search only moves forward (indices progress..progress +
    window): a lift goes down and back up through the same points, and the nearest point of the whole path
    would send a gripper that holds the block back to the descent."""
    e = env.ee_position()
    k = progress + int(np.argmin(np.linalg.norm(path[progress:progress + window + 1] - e, axis=1)))
    rest = np.concatenate([[e], path[k + 1:]]) if k + 1 < len(path) else np.array([e, e])  # (R, 3)
    # the label of the first frame of a segment that is `rest`: projected, resampled to N points, normalised
    return D.make_labels(rest, np.array([0]), np.array([len(rest)]), env.camera.intrinsics, env.camera.extrinsics,
                         image_size, n_points=n_points)[0], k  # (N, 2), int


def grounding(runs, scene, seeds=4):
    """FDE (pixels) of the DTM's plans at subtask starts of fresh chains, per kind of task, with the right
    and with a wrong colour word."""
    path = os.path.join("data", f"grounding_{scene}.npz")
    model, vocab, config, _ = D.load_dtm(os.path.join(runs, "dtm.pt"))
    if not os.path.exists(path):
        sim.collect_demonstrations(path, n_chains=40, scenes=(scene,), image_size=config.image_size, seed=900_000)
    d = sim.load_demonstrations(path)
    labels = D.make_labels(d["ee_xyz"], d["seg_start"], d["seg_end"], d["intrinsics"], d["extrinsics"],
                           config.image_size, config.n_points)[d["seg_start"]]  # (S, N, 2) at subtask starts
    rgb = torch.from_numpy(d["rgb"][d["seg_start"]]).permute(0, 3, 1, 2).float() / 255  # (S, 3, H, W)
    names = [str(d["task_names"][t]) for t in d["seg_task"]]
    kinds = np.array([n.split("_")[0] if n.split("_")[0] in ("push", "lift") else "fixture" for n in names])

    def fde(instructions):  # (S,) mean over `seeds` noise seeds of the end point's distance to the label's
        tokens, start = torch.stack([vocab.encode(text) for text in instructions]), torch.from_numpy(labels[:, 0])
        ends = [model.sample(rgb, tokens, method="ddim", steps=config.ddim_steps, start=start,
                             generator=torch.Generator().manual_seed(seed))[:, -1] for seed in range(seeds)]
        return np.mean([((e - torch.from_numpy(labels[:, -1])).norm(dim=-1) * config.image_size / 2).numpy()
                        for e in ends], 0)

    right = [str(text) for text in d["seg_instruction"]]
    colours = list(sim.BLOCK_COLOURS)
    wrong = [next((text.replace(c, colours[(i + 1) % 3]) for i, c in enumerate(colours) if f" {c} " in f" {text} "), text)
             for text in right]
    e_right, e_wrong = fde(right), fde(wrong)
    for kind in ("push", "lift", "fixture"):
        m = kinds == kind
        print(f"{kind:8s} {m.sum():3d} subtasks: FDE {e_right[m].mean():5.2f} px (median {np.median(e_right[m]):.2f}), "
              f"within 2 px {np.mean(e_right[m] < 2):.2f}")
    m = kinds != "fixture"
    print(f"block tasks told the wrong colour: FDE {e_wrong[m].mean():5.2f} px from the right block's end "
          f"(told the right colour: {e_right[m].mean():.2f} px)")


def first_tasks(prefix, n):
    """The indices i of the first n evaluation chains (seed EVAL_SEED_OFFSET + i) whose first task starts with prefix."""
    chains = (i for i in itertools.count() if sim.sample_chain(sim.EVAL_SEED_OFFSET + i).tasks[0].startswith(prefix))
    return list(itertools.islice(chains, n))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectory", choices=["dtm", "oracle"], default="dtm")
    parser.add_argument("--runs", default="runs", help="folder with policy.pt and dtm.pt")
    parser.add_argument("--chains", type=int, default=20)
    parser.add_argument("--replan", type=int, default=0,
                        help="DTM: a new plan every K steps (default 0: once per subtask, as evaluate.py); the oracle "
                             "always gives the rest of the expert's path from the gripper")
    parser.add_argument("--scene", choices=sim.SCENES, default="A")
    parser.add_argument("--grounding", action="store_true", help="check the DTM alone (see above)")
    parser.add_argument("--only", default="", help="only chains whose first task starts with this, e.g. lift")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    try:
        if args.grounding:
            return grounding(args.runs, args.scene)
        policy, vocab, config = load_policy(os.path.join(args.runs, "policy.pt"))
        model, dtm_vocab, dtm_config, _ = D.load_dtm(os.path.join(args.runs, "dtm.pt"))
    except sim.FileError as err:
        raise SystemExit(f"error: {err}") from None
    if not config.use_traj:
        raise SystemExit("error: runs/policy.pt has no trajectory input; this diagnoses the DTP")
    env = sim.TabletopEnv(args.scene, image_size=config.image_size)
    runner = PolicyRunner(policy, vocab)
    # the DTM's trajectories exactly as evaluate.py makes them (p_t inpainted, one noise seed per subtask)
    dtm_agent = evaluate.PolicyAgent(runner, env.camera, model, dtm_vocab, ddim_steps=dtm_config.ddim_steps,
                                     replan=args.replan)
    done = []
    for i in first_tasks(args.only, args.chains):
        seed = sim.EVAL_SEED_OFFSET + i
        chain = sim.sample_chain(seed)
        task = chain.tasks[0]
        instruction = sim.instruction_for(task, np.random.default_rng(seed))  # as sim.run_chain draws it
        path = expert_path(env, chain, seed, task, instruction)
        obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
        agent = ComparedAgent(dtm_agent if args.trajectory == "dtm" else OracleAgent(runner, env, path), env)
        ok, steps, _ = sim.run_subtask(env, agent, task, instruction, obs)
        done.append(ok)
        e = np.array(agent.errors)
        late = f"{e[20:].mean():.2f}" if len(e) > 20 else "  - "
        print(f"{i:2d} {task:24s} {'done' if ok else 'fail'} in {steps:3d} steps (expert {len(path) - 1:3d}); "
              f"|a - expert| steps 0-4 {e[:5].mean():.2f}, 5-19 {e[5:20].mean():.2f}, 20+ {late}", flush=True)
    print(f"trajectory={args.trajectory} replan={args.replan}: first subtask done in {np.mean(done):.2f} "
          f"of {len(done)} chains (SR@1)")


if __name__ == "__main__":
    main(sys.argv[1:])
