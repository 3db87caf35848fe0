"""CALVIN-style long-horizon evaluation (Section IV-A; Mees et al. 2022) of the DTP, its GR-1 baseline and the expert.

    python evaluate.py --chains 20                      # the DTP: runs/dtm.pt + runs/policy.pt
    python evaluate.py --chains 20 --policy baseline    # GR-1 without trajectories: runs/policy_baseline.pt
    python evaluate.py --chains 20 --policy expert      # the scripted expert, the upper bound

CALVIN's `evaluate_policy` (sim.run_chain): 5 subtasks a chain, one reset, a step budget each, the oracle checked every
step, a failure ends the chain. SR@i: the fraction of chains with >= i done; Avg. Len.: the mean number done. Writes
runs/eval_<policy>.json (for tools/table2.py), eval_success.png, eval_<policy>_trajectories.png and --gif's GIF.
"""
import argparse
import collections
import json
import os
import pathlib
import time

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

import dtm  # noqa: E402
import sim  # noqa: E402
from policy import PolicyRunner, load_policy  # noqa: E402

RUNS = "runs"
GIF_EVERY, GIF_SIDE = 2, 256  # --gif: every 2nd control step (10 fps); each camera drawn 256 px wide
PICTURED_PLANS = 16  # first subtasks' plans kept for eval_<policy>_trajectories.png: 4 rows of 4 stay legible


# 1. the metric --------------------------------------------------------------------------------
def count_success(results):
    """CALVIN's metric: subtasks done in a row per chain (0..5) -> [SR@1, ..., SR@5], SR@i the fraction >= i done."""
    results = np.asarray(results)
    if results.size == 0:
        raise ValueError("count_success needs at least one chain result")
    return [float(np.mean(results >= i)) for i in range(1, 6)]


# 2. the agents -----------------------------------------------------------------------------------
class PolicyAgent:
    """The learned policy as the protocol's agent (`reset(task, instruction)`, `act(obs)`); it sees the instruction, not
    the task. planner(rgb, instruction, start=p_t, seed) -> plan (N, 3) (none: the baseline) runs at a subtask's first
    observation (Sec. III-C) and when PlanFollower.stuck; the plan's PlanFollower feeds the policy p_{t:T} each step."""

    def __init__(self, runner, camera, planner=None):
        self.runner, self.camera, self.planner, self.n_subtasks = runner, camera, planner, 0
        self.generated = []  # (rgb, instruction, plan) of the first subtasks, for the overlay picture

    def reset(self, task, instruction):
        self.runner.reset(instruction)
        self.instruction, self.t, self.ntraj, self.follower = instruction, 0, None, None
        self.n_subtasks += 1

    def gripper_point(self, obs):
        """p_t: the grasp point obs["state"][:3] as a label's point (dtm.plan_points): its pixel and height (3,)."""
        return dtm.plan_points(obs["state"][:3], self.camera.intrinsics, self.camera.extrinsics, len(obs["rgb_static"]))

    def act(self, obs):
        if self.planner is not None:
            p_t = self.gripper_point(obs)  # (3,)
            stuck = self.t > 0 and self.follower.stuck()
            if self.t == 0 or stuck:
                seed = self.n_subtasks * 100_000 + self.t if stuck else self.n_subtasks  # a stuck replan: new noise
                self.follower = PlanFollower(self.planner(obs["rgb_static"], self.instruction, p_t, seed))
                if self.t == 0 and len(self.generated) < PICTURED_PLANS:
                    self.generated.append((obs["rgb_static"], self.instruction, self.follower.plan))
            self.ntraj = self.follower.step(p_t, obs["state"][6])  # (N, 3)
        self.t += 1
        return self.runner.act(obs["rgb_static"], obs["rgb_gripper"], obs["state"], traj=self.ntraj)


class PlanFollower:
    """p_{t:T} each step from one plan (N, 3), timed as make_labels': its rest from the gripper's place (`progress`), the
    nearest to p_t up to WINDOW ahead, only forward (a path back over itself, a button's, is not cut short). It passes
    the lowest point, where the task acts, only with fingers closed and the gripper down, stalled or on a block."""

    WINDOW, CANDIDATES_PER_POINT = 2.0, 8  # plan points a gripper may advance a step (expert: 0.17-0.6), tried per 1/8
    OPEN_M, EMPTY_M = 0.07, 0.01  # obs["state"][6] (0..0.08 m) over 0.07: open; under 0.01: empty; between: on a block
    REACHED_M = 0.002  # this near the plan's lowest height, a gripper has been down (the LED toggles 9 mm down of 14)
    STALL_M, STALL_STEPS = 0.001, 10  # at the lowest point, a gripper that has not gone 1 mm lower in 10 steps is down
    AT_LOWEST = 0.25  # this few points before the lowest counts as there: a gripper over a too-deep dip stops short
    STUCK_POINTS, STUCK_STEPS = 0.1, 20  # a gripper under 0.1 plan points further in 20 steps is stuck: plan again

    def __init__(self, plan):
        self.plan = plan  # (N, 3), as the planner made it
        self.progress, self.deepest = 0.0, np.inf  # the gripper's place (a fractional plan index); its lowest h so far
        self.mark, self.still = np.inf, 0  # the h it last went STALL_M lower at; steps at the lowest point since
        self.places = collections.deque(maxlen=self.STUCK_STEPS)  # its progress after the last steps, for `stuck`

    def step(self, p_t, opening):
        """p_t (3,), opening obs["state"][6] (m) -> p_{t:T} (N, 3) float32: the rest, N points from p_t as a label."""
        plan = np.asarray(self.plan, dtype=np.float64)  # (N, 3)
        n, lowest = len(plan), int(np.argmin(plan[:, 2]))
        self.deepest = min(self.deepest, p_t[2])
        if dtm.height_m(p_t[2]) < dtm.height_m(self.mark) - self.STALL_M:  # it went 1 mm lower: not stalled
            self.mark, self.still = p_t[2], 0
        stalled = self.still >= self.STALL_STEPS
        not_yet_down = dtm.height_m(self.deepest) > dtm.height_m(plan[lowest, 2]) + self.REACHED_M
        holding = self.EMPTY_M < opening <= self.OPEN_M  # closed on a block
        hi = min(self.progress + self.WINDOW, n - 1.0)
        if self.progress <= lowest and (opening > self.OPEN_M or (not_yet_down and not holding and not stalled)):
            hi = max(self.progress, min(hi, float(lowest)))
        candidates = np.linspace(self.progress, hi, int(round((hi - self.progress) * self.CANDIDATES_PER_POINT)) + 1)
        distance = np.linalg.norm(dtm.interpolate_path(plan, candidates) - p_t, axis=1)  # (M,) M candidates
        self.progress = float(candidates[np.argmin(distance)])
        self.still = self.still + 1 if self.progress >= lowest - self.AT_LOWEST else 0
        self.places.append(self.progress)
        rest = dtm.interpolate_path(plan, np.linspace(self.progress, n - 1.0, n))  # (N, 3)
        rest[0] = p_t
        return rest.astype(np.float32)

    def stuck(self):
        """Has the gripper gone under STUCK_POINTS along the plan in STUCK_STEPS steps (short of a button, at its end)?"""
        return len(self.places) == self.STUCK_STEPS and self.places[-1] - self.places[0] < self.STUCK_POINTS


def dtm_planner(model, vocab, steps):
    """The DTM as PolicyAgent's planner: one DDIM sample, frame (H, W, 3) uint8 -> p_{t:T} (N, 3), `start` inpainted."""
    device = next(model.parameters()).device

    def plan(rgb, instruction, start, seed):
        x = torch.from_numpy(rgb).to(device).permute(2, 0, 1)[None].float() / 255.0  # (1, 3, H, W)
        tokens = vocab.encode(instruction)[None].to(device)  # (1, L)
        p_t = torch.as_tensor(np.asarray(start, dtype=np.float32), device=device).reshape(1, dtm.POINT_DIM)  # (1, 3)
        generator = torch.Generator(device=device).manual_seed(seed)
        return model.sample(x, tokens, method="ddim", steps=steps, generator=generator, start=p_t)[0].cpu().numpy()
    return plan


# 3. the protocol (the loop itself is sim.run_chain, which the demonstrations use too) -------------
def evaluate_chains(env, agent, *, n_chains, gif_path=None, offset=sim.EVAL_SEED_OFFSET):
    """`agent` on chains of seeds offset + 0..n_chains-1, a line each, the furthest to gif_path -> summarise's dict."""
    if n_chains < 1:
        raise ValueError(f"--chains must be >= 1, got {n_chains}")
    chains, best, t0 = [], (-1, []), time.time()
    for i in range(n_chains):
        film = Film(agent) if gif_path else None
        chains.append(play_chain(env, film or agent, offset + i))
        if film and chains[-1]["n_done"] > best[0]:
            best = chains[-1]["n_done"], film.frames
        eta = (time.time() - t0) / (i + 1) * (n_chains - i - 1)
        print(f"chain {i + 1}/{n_chains}: {chains[-1]['n_done']}/5 done  (running Avg. Len. "
              f"{np.mean([c['n_done'] for c in chains]):.2f}, ETA {eta:.0f} s)", flush=True)
    if best[1]:  # every GIF_EVERY-th step, so that it plays at the control rate; looping
        images = [film_frame(*frame) for frame in best[1][::GIF_EVERY]]
        sim.atomic_write(gif_path, lambda tmp: images[0].save(tmp, save_all=True, append_images=images[1:], loop=0,
                                                              duration=1000 * GIF_EVERY // sim.CONTROL_HZ))
    return summarise(chains, seconds=time.time() - t0, scene=env.scene, step_budget=sim.STEP_BUDGET)


def play_chain(env, agent, seed):
    """The chain of `seed` played by `agent` (sim.run_chain) -> {"n_done", "tasks", "success"}."""
    chain = sim.sample_chain(seed)
    success = [s["success"] for s in sim.run_chain(env, chain, agent, seed=seed)]
    return {"n_done": sum(success), "tasks": list(chain.tasks), "success": success}


class Film:
    """--gif: an agent's wrapper that keeps each step's film_frame inputs: both cameras, the p_{t:T} fed, a caption."""

    def __init__(self, agent):
        self.agent, self.frames, self.n = agent, [], 0

    def reset(self, task, instruction):
        self.agent.reset(task, instruction)
        self.n, self.instruction = self.n + 1, instruction

    def act(self, obs):
        action = self.agent.act(obs)
        ntraj = getattr(self.agent, "ntraj", None)
        self.frames.append((obs["rgb_static"], obs["rgb_gripper"], ntraj, f"{self.n}/5: {self.instruction}"))
        return action


def film_frame(static, gripper, ntraj, caption):
    """One GIF frame (PIL): the static view with p_{t:T} in yellow (end red) beside the gripper view, caption under."""
    scale = GIF_SIDE / static.shape[0]
    frame = Image.new("RGB", (2 * GIF_SIDE, GIF_SIDE + 18))
    frame.paste(Image.fromarray(static).resize((GIF_SIDE, GIF_SIDE), Image.NEAREST), (0, 0))
    frame.paste(Image.fromarray(gripper).resize((GIF_SIDE, GIF_SIDE), Image.NEAREST), (GIF_SIDE, 0))
    draw = ImageDraw.Draw(frame)
    if ntraj is not None:
        uv = [tuple(point) for point in dtm.denormalise_pixels(np.asarray(ntraj), static.shape[0]) * scale]
        draw.line(uv, fill=(255, 230, 0), width=2)
        draw.ellipse([uv[-1][0] - 4, uv[-1][1] - 4, uv[-1][0] + 4, uv[-1][1] + 4], fill=(230, 30, 30))
    draw.text((4, GIF_SIDE + 3), caption, fill=(255, 255, 255))
    return frame


def success_table(attempts):
    """attempts: (task, success) pairs -> [per_task, per_category], {name: {"attempts", "successes", "rate"}} sorted."""
    tables = ({}, {})
    for task, ok in attempts:
        for table, key in zip(tables, (task, sim.TASKS[task].category)):
            table.setdefault(key, []).append(bool(ok))
    return [{key: {"attempts": len(oks), "successes": sum(oks), "rate": sum(oks) / len(oks)}
             for key, oks in sorted(table.items())} for table in tables]


def summarise(chains, **extra):
    """chains: {"n_done", "tasks", "success"}; extra: more fields -> results: success per task and category (SR@1's)."""
    n_done = [c["n_done"] for c in chains]
    per_task, per_category = success_table((task, ok) for c in chains for task, ok in zip(c["tasks"], c["success"]))
    first_per_category = success_table((c["tasks"][0], c["success"][0]) for c in chains)[1]
    return {"success_rates": count_success(n_done), "avg_len": float(np.mean(n_done)), "per_task": per_task,
            "per_category": per_category, "first_per_category": first_per_category, "n_chains": len(chains), **extra,
            "chains": chains}


# 4. reporting ------------------------------------------------------------------------------------
def print_results(results, name="policy"):
    print(f"\n{results['n_chains']} chains, scene {results['scene']}, {results['seconds']:.0f} s")
    print(f"{'':<12} | {'1':>5} {'2':>5} {'3':>5} {'4':>5} {'5':>5} | Avg. Len.\n{'-' * 13}+{'-' * 31}+{'-' * 10}")
    print(f"{name:<12} | {' '.join(f'{x:5.3f}' for x in results['success_rates'])} | {results['avg_len']:.2f}")
    for key, title in (("per_category", "per category (attempted subtasks only)"), ("per_task", "per task")):
        print("\n".join([f"\n{title}:"] + [f"  {row:<28} {e['successes']:>4}/{e['attempts']:<4} {e['rate']:6.1%}"
                                           for row, e in results[key].items()]))


def write_json(results, path):
    return sim.atomic_write(path, lambda tmp: pathlib.Path(tmp).write_text(json.dumps(results, indent=1)))


def save_figure(fig, path):
    fig.tight_layout()
    sim.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)
    return path


def plot_success(runs_dir=RUNS):
    """SR@1..5 of every eval_{expert,dtp,baseline}.json in runs_dir in one plot, runs_dir/eval_success.png -> path."""
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name in ("expert", "dtp", "baseline"):
        if os.path.exists(file := os.path.join(runs_dir, f"eval_{name}.json")):
            r = json.loads(pathlib.Path(file).read_text())
            ax.plot(range(1, 6), r["success_rates"], marker="o",
                    label=f"{name} (Avg. Len. {r['avg_len']:.2f}, {r['n_chains']} chains)")
    ax.set(xlabel="tasks completed in a row", ylabel="success rate", ylim=(0, 1.02), xticks=range(1, 6))
    ax.grid(alpha=0.3)
    if ax.lines:  # none when this run's numbers went to another --json
        ax.legend(fontsize=8)
    return save_figure(fig, os.path.join(runs_dir, "eval_success.png"))


def plot_generated(generated, path):
    """PolicyAgent.generated's (rgb, instruction, plan) -> each plan on its frame (start green, end red) at path."""
    rows, cols = (len(generated) + 3) // 4, min(len(generated), 4)
    fig, axes = plt.subplots(rows, cols, figsize=(2.6 * cols, 2.9 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (rgb, instruction, ntraj) in zip(axes.flat, generated):
        uv = dtm.denormalise_pixels(ntraj, rgb.shape[0])  # (N, 2) pixels
        ax.imshow(rgb, extent=(0, rgb.shape[1], rgb.shape[0], 0))  # pixel (u, v) sits at u+0.5, v+0.5
        ax.plot(uv[:, 0], uv[:, 1], "-", color="yellow", lw=1.5)
        ax.scatter(uv[:, 0], uv[:, 1], c=np.linspace(0, 1, len(uv)), cmap="RdYlGn_r", s=9, zorder=3)
        ax.set_title(instruction, fontsize=7)
    return save_figure(fig, path)


# 5. command line ---------------------------------------------------------------------------------
def make_agent(policy, *, scene, runs_dir, device):
    """policy: "dtp", "baseline" or "expert", its checkpoints read from runs_dir. Returns (env, agent)."""
    if policy == "expert":
        env = sim.TabletopEnv(scene=scene)
        return env, sim.Expert(env)
    ckpt = os.path.join(runs_dir, "policy.pt" if policy == "dtp" else "policy_baseline.pt")
    model, vocab, config = load_policy(ckpt, device)
    if config.use_traj != (policy == "dtp"):
        raise SystemExit(f"error: {ckpt} is a {'DTP' if config.use_traj else 'baseline'} checkpoint; "
                         f"use --policy {'dtp' if config.use_traj else 'baseline'}")
    env, planner = sim.TabletopEnv(scene, config.image_size, config.gripper_size), None
    if config.use_traj:
        dtm_model, dtm_vocab, dtm_config, _ = dtm.load_dtm(os.path.join(runs_dir, "dtm.pt"), device)
        if dtm_config.image_size != config.image_size:
            raise SystemExit(f"error: {runs_dir}/dtm.pt was trained at {dtm_config.image_size} px but the policy at "
                             f"{config.image_size} px; retrain one of them with the same image size")
        planner = dtm_planner(dtm_model, dtm_vocab, dtm_config.ddim_steps)
    return env, PolicyAgent(PolicyRunner(model, vocab, device=device), env.camera, planner)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chains", type=int, default=20, help="number of evaluation chains (default 20)")
    parser.add_argument("--policy", choices=["dtp", "baseline", "expert"], default="dtp")
    parser.add_argument("--scene", choices=sim.SCENES, default="A", help="evaluation scene (default A)")
    parser.add_argument("--validation", action="store_true", help="the validation chains (seeds 800,000 + i), on which "
                        "settings are chosen, instead of the evaluation chains")
    parser.add_argument("--runs", default=RUNS, help="folder with the checkpoints; results are written there too")
    parser.add_argument("--json", default=None, help="where to write the numbers (default runs/eval_<policy>.json)")
    parser.add_argument("--gif", default=None, help="save a rollout GIF here: the chain that went furthest")
    parser.add_argument("--device", default="auto", help="auto (cuda, mps, cpu), or force one")
    args = parser.parse_args(argv)
    if args.chains < 1:
        parser.error(f"--chains must be >= 1, got {args.chains}")
    torch.set_num_threads(1)  # batch 1: a second thread's hand-off costs more than its share of the work
    try:
        env, agent = make_agent(args.policy, scene=args.scene, runs_dir=args.runs, device=dtm.pick_device(args.device))
    except sim.FileError as err:  # a missing, stale or corrupt checkpoint: one line that says what to do
        raise SystemExit(f"error: {err}") from None
    offset = sim.VALIDATION_SEED_OFFSET if args.validation else sim.EVAL_SEED_OFFSET
    results = evaluate_chains(env, agent, n_chains=args.chains, gif_path=args.gif, offset=offset)
    results.update(policy=args.policy, seed_offset=offset)
    print_results(results, name=args.policy)
    written = [write_json(results, args.json or os.path.join(args.runs, f"eval_{args.policy}.json")),
               plot_success(args.runs)]
    if isinstance(agent, PolicyAgent) and agent.generated:
        written.append(plot_generated(agent.generated, os.path.join(args.runs, f"eval_{args.policy}_trajectories.png")))
    print("wrote " + ", ".join(written + ([args.gif] if args.gif else [])))
    return results


if __name__ == "__main__":
    main()
