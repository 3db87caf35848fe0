"""CALVIN-style long-horizon evaluation of the DTP, its GR-1 baseline and the scripted expert (paper
Section IV-A; CALVIN's protocol, Mees et al. 2022): the metric, the agent that turns the DTM's plan into
the policy's p_{t:T} at test time, and the results table, JSON and pictures.

    python evaluate.py --chains 20                      # the DTP: runs/dtm.pt + runs/policy.pt
    python evaluate.py --chains 20 --policy baseline    # GR-1 without trajectories: runs/policy_baseline.pt
    python evaluate.py --chains 20 --policy expert      # the scripted expert, the upper bound
    python evaluate.py --table docs/results/tiny_*.json docs/results/expert_*.json  # Table II (tools/table2.py's rows)

The protocol is CALVIN's `evaluate_policy` (sim.run_chain): a chain of 5 subtasks starts from one reset
into its sampled initial state, with no reset between subtasks; each subtask has a budget of control
steps, its task oracle is checked after every step, and the chain stops at the first failure. SR@i is
the fraction of chains with at least i subtasks done, Avg. Len. the mean number done (`count_success`).

Writes runs/eval_<policy>.json (the numbers), runs/eval_success.png (SR@1..5 of every policy so far),
runs/eval_<policy>_trajectories.png (the DTM's plans on their frames) and, with --gif, a rollout GIF; --table
prints the paper's Table II (Sec. IV-C) from result files, mean and min-max over seeds, and --figure draws it.
"""
import argparse
import json
import os
import pathlib
import time

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

import dtm  # noqa: E402
import sim  # noqa: E402
from policy import PolicyRunner, load_policy  # noqa: E402

RUNS = "runs"


# 1. the metric --------------------------------------------------------------------------------
def count_success(results):
    """CALVIN's metric. results: number of subtasks done in a row per chain (0..5).
    Returns [SR@1, ..., SR@5]: SR@i = fraction of chains with at least i subtasks done."""
    results = np.asarray(results)
    if results.size == 0:
        raise ValueError("count_success needs at least one chain result")
    return [float(np.mean(results >= i)) for i in range(1, 6)]


# 2. the agents -----------------------------------------------------------------------------------
PLAN_WINDOW = 2.0  # plan points the gripper may advance along a plan in one step (the expert: about 0.27, 0.17-0.6)
OPEN_M = 0.07  # a gripper whose opening (obs["state"][6], 0..0.08 m) is wider than this has not closed on anything
EMPTY_M = 0.01  # ... and one narrower than this holds nothing; in between it holds a block (about 0.05)
REACHED_M = 0.002  # a gripper within this of the plan's lowest height has reached it (the LED toggles 9 mm down of 14)
STALL_M, STALL_STEPS = 0.001, 10  # held at the lowest point, a gripper that has not gone 1 mm lower in 10 steps is down


class PolicyAgent:
    """The learned policy in the protocol's agent interface (`reset(task, instruction)`, `act(obs)`); it sees
    only the instruction, never the task name. With a planner (the DTP), the plan p_{0:T} is made from the
    subtask's first observation (Sec. III-C: "initial visual observations") and, when replan > 0, again every
    `replan` steps; at every step the policy gets p_{t:T}, the rest of the plan from where the gripper is now
    (`remaining_plan`). planner(rgb, instruction, start, seed) -> plan (N, 3): the DTM's sample
    (`dtm_planner`) in evaluation, the expert's own path in tools/diagnose.py's oracle, both followed alike.
    start is the gripper's point p_t (the robot state made a point as the labels are); the seed counts
    subtasks, so runs are repeatable. Without a planner (the baseline) it only runs the policy."""

    def __init__(self, runner, camera, planner=None, *, replan=0):
        self.runner, self.camera, self.planner, self.replan = runner, camera, planner, replan
        self.generated = []  # (rgb, instruction, plan) of the first subtasks, for the overlay picture
        self.n_subtasks = 0

    def reset(self, task, instruction):
        self.runner.reset(instruction)
        self.instruction, self.t, self.ntraj = instruction, 0, None
        self.plan, self.progress, self.deepest, self.mark, self.still = None, 0.0, np.inf, np.inf, 0
        self.n_subtasks += 1

    def gripper_point(self, obs):
        """p_t: the grasp point obs["state"][:3] as a label's point (dtm.plan_points): its pixel and height (3,)."""
        camera = self.camera
        return dtm.plan_points(obs["state"][:3], camera.intrinsics, camera.extrinsics, obs["rgb_static"].shape[0])

    def act(self, obs):
        if self.planner is not None:
            current = self.gripper_point(obs)
            if self.t == 0 or (self.replan > 0 and self.t % self.replan == 0):
                self.plan = self.planner(obs["rgb_static"], self.instruction, current, self.n_subtasks)  # (N, 3)
                self.progress, self.deepest, self.mark, self.still = 0.0, np.inf, np.inf, 0
                if self.t == 0 and len(self.generated) < 16:
                    self.generated.append((obs["rgb_static"], self.instruction, self.plan))
            self.deepest = min(self.deepest, current[2])  # the lowest the gripper has been since the plan was made
            if dtm.height_m(current[2]) < dtm.height_m(self.mark) - STALL_M:  # it went 1 mm lower: not stalled
                self.mark, self.still = current[2], 0
            self.ntraj, self.progress = remaining_plan(self.plan, self.progress, current, obs["state"][6], self.deepest,
                                                       stalled=self.still >= STALL_STEPS)
            at_lowest = self.progress >= np.argmin(self.plan[:, 2]) - 0.25  # its place is the plan's lowest point
            self.still = self.still + 1 if at_lowest else 0
        self.t += 1
        return self.runner.act(obs["rgb_static"], obs["rgb_gripper"], obs["state"], traj=self.ntraj)


def remaining_plan(plan, progress, current, opening, deepest, stalled=False, window=PLAN_WINDOW):
    """p_{t:T} from a plan made at an earlier step: the rest of the plan from where the gripper is now.

    plan (N, 3): normalised points (pixel, height), evenly spaced in time as make_labels' are; progress: the
    fractional plan index reached so far; current (3,): the gripper's point now. The gripper's place on the
    plan is the point nearest `current` among indices [progress, progress + window]: it only moves forward,
    so a path that comes back over itself (pressing the button: down, then up through the same points) is
    not cut short. Its place stops at the plan's lowest point, where the task acts, until the act is done: a
    lift's fingers have closed on the block (`opening`, obs["state"][6], between EMPTY_M and OPEN_M), or, for a
    button, a handle, a push, the gripper has been down at that height (`deepest`, the lowest h since the plan
    was made, within REACHED_M) or can go no lower (`stalled`: held there STALL_STEPS steps without going STALL_M
    lower, as under a plan a few millimetres below a slider's handle). Descent and ascent pass through the
    same points; a gripper still open above the block, or not yet down on the button, is never fed the way back
    up. From its place to the end, the plan is resampled to N points and the first one is `current`, as the label
    of a recorded path starts at the current point. Returns (ntraj (N, 3) float32, the new progress)."""
    plan = np.asarray(plan, dtype=np.float64)
    n, lowest = len(plan), int(np.argmin(plan[:, 2]))
    hi = min(progress + window, n - 1.0)
    not_yet_down = dtm.height_m(deepest) > dtm.height_m(plan[lowest, 2]) + REACHED_M
    holding = EMPTY_M < opening <= OPEN_M  # closed on a block
    if progress <= lowest and (opening > OPEN_M or (not_yet_down and not holding and not stalled)):
        hi = max(progress, min(hi, float(lowest)))
    candidates = np.linspace(progress, hi, int(round((hi - progress) * 8)) + 1)  # 1/8-point steps
    progress = float(candidates[np.argmin(np.linalg.norm(dtm.interpolate_path(plan, candidates) - current, axis=1))])
    rest = dtm.interpolate_path(plan, np.linspace(progress, n - 1.0, n))  # (N, 3)
    rest[0] = current
    return rest.astype(np.float32), progress


def dtm_planner(model, vocab, steps):
    """The DTM as PolicyAgent's planner: one DDIM sample p_{t:T} for one frame, (H, W, 3) uint8 -> (N, 3)
    normalised points, with the known first point `start` (3,) inpainted and the initial noise from `seed`."""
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
    """Run `agent` in `env` on the evaluation chains (seeds offset + 0 .. n_chains-1; EVAL_SEED_OFFSET's are disjoint
    from the demonstrations'), one line per chain, the first chain as a GIF at gif_path. An agent with a
    start_chain(chain, seed) method is told each chain before it starts (tools/diagnose.py's ExpertPathAgent replays it).
    Returns summarise's results dict."""
    if n_chains < 1:
        raise ValueError(f"--chains must be >= 1, got {n_chains}")
    chains, frames, t0 = [], {"rgb_static": []}, time.time()
    for i in range(n_chains):
        chain = sim.sample_chain(offset + i)
        if hasattr(agent, "start_chain"):
            agent.start_chain(chain, offset + i)
        subtasks = sim.run_chain(env, chain, agent, seed=offset + i, record=frames if gif_path and i == 0 else None)
        success = [s["success"] for s in subtasks]
        chains.append({"n_done": sum(success), "tasks": list(chain.tasks), "success": success})
        eta = (time.time() - t0) / (i + 1) * (n_chains - i - 1)
        print(f"chain {i + 1}/{n_chains}: {sum(success)}/5 done  (running Avg. Len. "
              f"{np.mean([c['n_done'] for c in chains]):.2f}, ETA {eta:.0f} s)", flush=True)
    save_gif(frames["rgb_static"], gif_path)  # no frames were recorded without a gif_path: writes nothing
    return summarise(chains, seconds=time.time() - t0, scene=env.scene, step_budget=sim.STEP_BUDGET)


def success_table(attempts):
    """attempts: (task, success) pairs -> [per_task, per_category], {name: {"attempts", "successes", "rate"}} sorted."""
    tables = ({}, {})
    for task, ok in attempts:
        for table, key in zip(tables, (task, sim.TASKS[task].category)):
            table.setdefault(key, []).append(bool(ok))
    return [{key: {"attempts": len(oks), "successes": sum(oks), "rate": sum(oks) / len(oks)}
             for key, oks in sorted(table.items())} for table in tables]


def summarise(chains, **extra):
    """chains: {"n_done", "tasks", "success"} each; extra: fields to record beside them. Returns the results dict:
    success per task and per category of the attempted subtasks, and per category of the first ones (what SR@1 counts)."""
    n_done = [c["n_done"] for c in chains]
    per_task, per_category = success_table((task, ok) for c in chains for task, ok in zip(c["tasks"], c["success"]))
    first_per_category = success_table((c["tasks"][0], c["success"][0]) for c in chains)[1]
    return {"success_rates": count_success(n_done), "avg_len": float(np.mean(n_done)), "per_task": per_task,
            "per_category": per_category, "first_per_category": first_per_category, "n_chains": len(chains), **extra,
            "chains": chains}


# 4. reporting ------------------------------------------------------------------------------------
def format_table(rows):
    """rows: {name: results}. Returns the paper's table as text: SR@1..5 (tasks completed in a row), Avg. Len."""
    head = f"{'':<12} | {'1':>5} {'2':>5} {'3':>5} {'4':>5} {'5':>5} | Avg. Len.\n{'-' * 13}+{'-' * 31}+{'-' * 10}"
    return "\n".join([head] + [f"{name:<12} | {' '.join(f'{x:5.3f}' for x in r['success_rates'])} | {r['avg_len']:.2f}"
                               for name, r in rows.items()])


def print_results(results, name="policy"):
    """Print evaluate_chains' results: the table, then the success per category and per task."""
    print(f"\n{results['n_chains']} chains, scene {results['scene']}, {results['seconds']:.0f} s")
    print(format_table({name: results}))
    print_success(results["per_category"], "per category (attempted subtasks only)")
    print_success(results["per_task"], "per task")


def print_success(table, title):
    """table: one of success_table's; prints `title`, then successes/attempts and rate, one line per name."""
    print("\n".join([f"\n{title}:"] + [f"  {name:<28} {e['successes']:>4}/{e['attempts']:<4} {e['rate']:6.1%}"
                                       for name, e in table.items()]))


def write_json(results, path):
    """Write the numbers to path atomically. Returns path."""
    return sim.atomic_write(path, lambda tmp: pathlib.Path(tmp).write_text(json.dumps(results, indent=1)))


def save_figure(fig, path):
    fig.tight_layout()
    sim.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)


def plot_success(runs_dir=RUNS):
    """SR@1..5 of every eval_{expert,dtp,baseline}.json in runs_dir, in one plot, runs_dir/eval_success.png; returns its path."""
    path = os.path.join(runs_dir, "eval_success.png")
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
    save_figure(fig, path)
    return path


# The paper's Table II rows without pre-training (CALVIN, 1000 chains each), quoted beside ours for scale only.
PAPER_ROWS = [("GR-1 baseline (the paper's)", "ABC -> D", [0.815, 0.651, 0.498, 0.392, 0.297], 2.65),
              ("DTP (the paper's)", "ABC -> D", [0.869, 0.751, 0.636, 0.549, 0.465], 3.27),
              ("GR-1 baseline (the paper's)", "10 % ABCD -> D", [0.698, 0.415, 0.223, 0.133, 0.052], 1.52),
              ("DTP (the paper's)", "10 % ABCD -> D", [0.742, 0.511, 0.372, 0.269, 0.188], 2.08)]
ROW_ORDER = ("A-A", "ABC-D", "10pct", "expert")  # tools/table2.py's rows, then the expert's
POLICY_NAMES = {"baseline": "GR-1 baseline (no pre-training)", "dtp": "DTP (no pre-training)",
                "dtp_expert_path": "DTP given the expert's path (first subtasks)", "expert": "scripted expert (upper bound)"}


def load_results(paths):
    """tools/table2.py's result files -> {(row, policy, eval_scene): [result, one per seed]}, in ROW_ORDER."""
    groups = {}
    for path in paths:
        try:
            r = json.loads(pathlib.Path(path).read_text())
            need = {"row", "policy", "eval_scene", "success_rates", "avg_len", "per_category"}
            missing = need - r.keys() | ({"preset", "seed", "train_data"} - r.keys() if r.get("row") != "expert" else set())
            if missing or r["row"] not in ROW_ORDER or r["policy"] not in POLICY_NAMES or len(r["success_rates"]) not in (1, 5):
                raise ValueError(f"missing {', '.join(sorted(missing))}" if missing else "unknown row, policy or rates")
        except (OSError, ValueError, TypeError, AttributeError) as err:
            raise sim.FileError(f"{path} is not a result file of tools/table2.py ({err}); remove it or run its row again")
        groups.setdefault((r["row"], r["policy"], r["eval_scene"]), []).append(r)
    presets = sorted({r["preset"] for rs in groups.values() for r in rs if r["row"] != "expert"})
    if len(presets) > 1:
        raise sim.FileError(f"the files hold rows of the presets {', '.join(presets)}; give one preset's files "
                            f"(docs/results/{presets[0]}_*.json docs/results/expert_*.json)")
    return dict(sorted(groups.items(), key=lambda kv: (ROW_ORDER.index(kv[0][0]), list(POLICY_NAMES).index(kv[0][1]))))


def spread(values, digits):
    """mean, and (min-max) where the values differ: the table's cells."""
    mean, low, high = (f"{x:.{digits}f}" for x in (np.mean(values), min(values), max(values)))
    return mean if low == high else f"{mean} ({low}-{high})"


def results_table(groups):
    """The README's results table (markdown) from load_results' groups: tasks completed in a row 1..5 and Avg. Len.,
    the mean and min-max over seeds, the paper's rows below for scale."""
    lines = ["| method | data | seeds | 1 | 2 | 3 | 4 | 5 | Avg. Len. |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for (row, policy, scene), rs in groups.items():
        rates = np.array([r["success_rates"] for r in rs])  # (seeds, 5), or (seeds, 1): first subtasks only
        cells = [spread(rates[:, i], 3) if i < rates.shape[1] else "-" for i in range(5)]
        avg = spread([r["avg_len"] for r in rs], 2) if rs[0]["avg_len"] is not None else "-"
        data = f"{rs[0]['train_data']} -> {scene}" if row != "expert" else f"-> {scene}"
        seeds = ", ".join(str(r["seed"]) for r in rs) if rs[0].get("seed") is not None else "-"
        lines.append(f"| {POLICY_NAMES[policy]} | {data} | {seeds} | {' | '.join(cells)} | {avg} |")
    lines += [f"| {name} | {setting} | - | {' | '.join(f'{x:.3f}' for x in rates)} | {avg:.2f} |"
              for name, setting, rates, avg in PAPER_ROWS]
    return "\n".join(lines)


def results_details(groups):
    """What the README reads the table with: the DTP/baseline ratio of Avg. Len. per row, the success per category
    (mean over seeds), the commits the numbers come from."""
    lines = []
    for (row, policy, scene), rs in groups.items():
        if policy == "dtp" and (row, "baseline", scene) in groups:
            base = np.mean([r["avg_len"] for r in groups[row, "baseline", scene]])
            dtp = np.mean([r["avg_len"] for r in rs])
            lines.append(f"{row}: DTP Avg. Len. {dtp:.2f} / baseline {base:.2f} = "
                         + (f"{dtp / base:.2f}x" if base > 0 else "baseline completes nothing"))
    categories = sorted({c for rs in groups.values() for r in rs for c in r["per_category"]})

    def by_category(title, cells):  # cells(policy, results) -> one string per category, or None: no line
        out = [f"\n{title}:\n", "| method | data | " + " | ".join(categories) + " |", "| --- | --- |" + " --- |" * len(categories)]
        return out + [f"| {POLICY_NAMES[policy]} | {row}, {scene} | " + " | ".join(c) + " |"
                      for (row, policy, scene), rs in groups.items() if (c := cells(policy, rs)) is not None]

    def rates(policy, rs):  # the mean over seeds of the success rate of attempted subtasks
        return [f"{np.mean([r['per_category'][c]['rate'] for r in rs if c in r['per_category']]):.2f}"
                if any(c in r["per_category"] for r in rs) else "-" for c in categories]

    def firsts(policy, rs):  # successes / attempts of the chains' first subtasks, summed over seeds
        f = [r.get("first_per_category") for r in rs]
        if not all(f):
            return None
        return [f"{sum(x[c]['successes'] for x in f if c in x)}/{sum(x[c]['attempts'] for x in f if c in x)}"
                for c in categories]

    lines += by_category("success per category (attempted subtasks, mean over seeds)", rates)
    lines += by_category("first subtasks per category (what SR@1 counts; successes / attempts over all seeds)", firsts)
    commits = sorted({r.get("commit", "?") for rs in groups.values() for r in rs})
    return "\n".join(lines + [f"\ncommits: {', '.join(commits)}"])


def plot_table2(groups, path):
    """SR@1..5 per row, the DTP against the baseline (mean, the seeds' min-max shaded), the expert dashed, the DTP
    given the expert's path as a star at 1. Returns path."""
    rows = [row for row in ROW_ORDER[:-1] if any(key[0] == row for key in groups)]
    fig, axes = plt.subplots(1, max(1, len(rows)), figsize=(3.6 * max(1, len(rows)), 3.3), squeeze=False)
    for ax, row in zip(axes[0], rows):
        for (r_row, policy, scene), rs in groups.items():
            rates = np.array([r["success_rates"] for r in rs])
            if policy == "expert" and any(k[0] == row and k[2] == scene for k in groups if k[1] != "expert"):
                ax.plot(range(1, 6), rates.mean(0), "--", color="grey", label="expert")
            elif r_row == row and policy == "dtp_expert_path":
                ax.plot([1], [rates.mean()], "*", color="C1", ms=11, label="DTP, expert's path")
            elif r_row == row:
                color, x = ("C1" if policy == "dtp" else "C0"), range(1, 6)
                label = f"{POLICY_NAMES[policy].split(' (')[0]} ({len(rs)} seed{'s' * (len(rs) > 1)})"
                ax.plot(x, rates.mean(0), "o-", color=color, label=label)
                ax.fill_between(x, rates.min(0), rates.max(0), color=color, alpha=0.2)
        key = next(k for k in groups if k[0] == row)
        ax.set(title=f"{row}: {groups[key][0]['train_data']} -> {key[2]}", xticks=range(1, 6),
               xlabel="tasks completed in a row", ylim=(0, 1.02))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("success rate")
    save_figure(fig, path)
    return path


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
    save_figure(fig, path)
    return path


def save_gif(frames, path, scale=4):
    """frames: (H, W, 3) uint8 images -> a 20 fps GIF at `path`, upscaled `scale` times (nearest neighbour)."""
    images = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST) for f in frames]
    if images:
        sim.atomic_write(path, lambda tmp: images[0].save(tmp, save_all=True, append_images=images[1:], duration=50, loop=0))


# 5. command line ---------------------------------------------------------------------------------
def make_agent(policy, *, scene, runs_dir, device, replan):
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
    return env, PolicyAgent(PolicyRunner(model, vocab, device=device), env.camera, planner, replan=replan)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chains", type=int, default=20, help="number of evaluation chains (default 20)")
    parser.add_argument("--policy", choices=["dtp", "baseline", "expert"], default="dtp")
    parser.add_argument("--scene", choices=sim.SCENES, default="A", help="evaluation scene (default A)")
    parser.add_argument("--replan", type=int, default=0, help="DTP: also a new DTM plan every K steps (default 0: "
                        "one per subtask, from its first frame); the policy gets the rest of the latest plan")
    parser.add_argument("--runs", default=RUNS, help="folder with the checkpoints; results are written there too")
    parser.add_argument("--json", default=None, help="where to write the numbers (default runs/eval_<policy>.json)")
    parser.add_argument("--gif", default=None, help="save a rollout GIF of the first chain here")
    parser.add_argument("--device", default="auto", help="auto (cuda, mps, cpu), or force one")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: fastest at batch 1)")
    parser.add_argument("--table", nargs="+", metavar="JSON", help="instead: print the results table of tools/table2.py's "
                        "result files (docs/results/*.json)")
    parser.add_argument("--figure", help="with --table: also draw SR@1..5 per row here (docs/table2.png)")
    args = parser.parse_args(argv)
    if args.table:
        try:
            groups = load_results(args.table)
        except sim.FileError as err:
            raise SystemExit(f"error: {err}") from None
        print(results_table(groups) + "\n\n" + results_details(groups))
        if args.figure:
            print(f"wrote {plot_table2(groups, args.figure)}")
        return groups
    if args.chains < 1 or args.replan < 0:
        parser.error(f"--chains must be >= 1 and --replan >= 0 (got {args.chains} and {args.replan})")
    torch.set_num_threads(args.threads)  # batch 1: a second thread's hand-off costs more than its share of the work
    try:
        env, agent = make_agent(args.policy, scene=args.scene, runs_dir=args.runs, device=dtm.pick_device(args.device),
                                replan=args.replan)
    except sim.FileError as err:  # a missing, stale or corrupt checkpoint: one line that says what to do
        raise SystemExit(f"error: {err}") from None
    results = evaluate_chains(env, agent, n_chains=args.chains, gif_path=args.gif)
    results.update(policy=args.policy, replan=args.replan)
    print_results(results, name=args.policy)
    written = [write_json(results, args.json or os.path.join(args.runs, f"eval_{args.policy}.json")),
               plot_success(args.runs)]
    if isinstance(agent, PolicyAgent) and agent.generated:
        written.append(plot_generated(agent.generated, os.path.join(args.runs, f"eval_{args.policy}_trajectories.png")))
    print("wrote " + ", ".join(written + ([args.gif] if args.gif else [])))
    return results


if __name__ == "__main__":
    main()
