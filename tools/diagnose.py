"""Where does the closed loop fail: the DTM's trajectories, or the policy? (README, "What we found")

Plays the first subtask of evaluation chains (what SR@1 measures) with the DTP, feeding it either
the DTM's trajectories (as evaluate.py does) or an oracle's: the scripted expert's own path from the
same reset, projected into the camera, from the recorded point nearest the gripper to the end (with
the current gripper pixel first, as in the labels). At every step it also asks the expert what it
would do in the policy's state, and prints the mean |policy - expert| of the xyz action over steps
0-4, 5-19 and 20+.

    python tools/diagnose.py --trajectory oracle          # a perfect DTM: the policy's own limit
    python tools/diagnose.py --trajectory dtm             # the DTM's samples, as in evaluate.py
    python tools/diagnose.py --trajectory dtm --runs runs --chains 20 --replan 1   # a new DTM plan every step
"""
import argparse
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
    record = {key: [] for key in ("rgb", "state", "action", "ee_xyz")}
    sim.run_subtask(env, sim.Expert(env), task, instruction, obs, record=record)
    return np.array(record["ee_xyz"] + [env.ee_position()])


def oracle_trajectory(env, path, n_points, image_size):
    """The rest of the expert's path from the point nearest the gripper, as normalised p_{t:T} (N, 2)."""
    e = env.ee_position()
    k = int(np.argmin(np.linalg.norm(path - e, axis=1)))
    rest = np.concatenate([[e], path[k + 1:]]) if k + 1 < len(path) else np.array([e, e])  # (R, 3)
    # the label of the first frame of a segment that is `rest`: projected, resampled to N points, normalised
    return D.make_labels(rest, np.array([0]), np.array([len(rest)]), env.camera.intrinsics, env.camera.extrinsics,
                         image_size, n_points=n_points)[0]  # (N, 2)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trajectory", choices=["dtm", "oracle"], default="dtm")
    parser.add_argument("--runs", default="runs", help="folder with policy.pt and dtm.pt")
    parser.add_argument("--chains", type=int, default=20)
    parser.add_argument("--replan", type=int, default=0,
                        help="DTM: a new plan every K steps (default 0: once per subtask, as evaluate.py); the oracle "
                             "always gives the rest of the expert's path from the gripper")
    parser.add_argument("--scene", choices=sim.SCENES, default="A")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    policy, vocab, config = load_policy(os.path.join(args.runs, "policy.pt"))
    if not config.use_traj:
        raise SystemExit("error: runs/policy.pt has no trajectory input; this diagnoses the DTP")
    model, dtm_vocab, _ = D.load_dtm(os.path.join(args.runs, "dtm.pt"))
    env = sim.TabletopEnv(args.scene, image_size=config.image_size)
    runner = PolicyRunner(policy, vocab)
    # the DTM's trajectories exactly as evaluate.py makes them (p_t inpainted, one noise seed per subtask)
    agent = evaluate.PolicyAgent(runner, model, dtm_vocab, replan=args.replan, camera=env.camera)
    done = []
    for i in range(args.chains):
        seed = sim.EVAL_SEED_OFFSET + i
        chain = sim.sample_chain(seed)
        task = chain.tasks[0]
        instruction = sim.instruction_for(task, np.random.default_rng(seed))  # as evaluate.run_chain draws it
        path = expert_path(env, chain, seed, task, instruction)
        obs, _ = env.reset(seed=seed, options={"initial_state": chain.initial_state})
        agent.reset(task, instruction)
        expert = sim.Expert(env)
        expert.reset(task, instruction)
        start, errors, ok = env.scene_state(), [], False
        for t in range(sim.STEP_BUDGET):
            if args.trajectory == "dtm":
                action = agent.act(obs)
            else:
                action = runner.act(obs["rgb"], obs["state"], traj=oracle_trajectory(env, path, config.n_points,
                                                                                      config.image_size))
            errors.append(np.abs(action[:3] - expert.act(obs)[:3]).mean())
            obs, *_ = env.step(action)
            if sim.task_success(task, start, env.scene_state()):
                ok = True
                break
        done.append(ok)
        e = np.array(errors)
        late = f"{e[20:].mean():.2f}" if len(e) > 20 else "  - "
        print(f"{i:2d} {task:24s} {'done' if ok else 'fail'} in {t + 1:3d} steps (expert {len(path) - 1:3d}); "
              f"|a - expert| steps 0-4 {e[:5].mean():.2f}, 5-19 {e[5:20].mean():.2f}, 20+ {late}", flush=True)
    print(f"trajectory={args.trajectory} replan={args.replan}: first subtask done in {np.mean(done):.2f} "
          f"of {args.chains} chains (SR@1)")


if __name__ == "__main__":
    main(sys.argv[1:])
