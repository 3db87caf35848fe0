"""The paper's Table II in miniature (Section IV-C, rows without pre-training). One command per row trains its DTM and,
for policy seeds 0, 1, 2, the DTP and the GR-1 baseline, then evaluates them, the DTP given the expert's path and the
expert on 100 chains into docs/results/. Jobs run side by side (--jobs) in rows/tiny/<row>/; finished ones are skipped.

    python tools/table2.py --row A-A                    # 120 chains of scene A -> 100 chains of A
    python tools/table2.py --table docs/results/tiny_*.json docs/results/expert_*.json --figure docs/table2.png
"""
import argparse
import collections
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import matplotlib.pyplot as plt
import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import dtm  # noqa: E402
import evaluate  # noqa: E402  (it sets matplotlib's Agg backend)

# a row: its demonstrations' scenes (DTMConfig.scenes), its fraction of the preset's chains, its evaluation scene
Row = collections.namedtuple("Row", "scenes fraction eval_scene paper")  # paper: the paper's name for the setting
ROWS = {"A-A": Row(("A",), 1.0, "A", "D -> D"),
        "ABC-D": Row(("A", "B", "C"), 1.0, "D", "ABC -> D"),
        "10pct": Row(("A",), 0.1, "A", "10 % ABCD -> D")}
SEEDS, PRESET, CHAINS = (0, 1, 2), "tiny", 100  # policy seeds per row; both stages' preset; evaluation chains

# a job: its name (also its log's), argv run in cwd, its output (skipped when this exists), the jobs it needs first, its
# threads, its policy seed (cwd: work/seed<s>/), the policy it writes results for ("": none), its resume checkpoint
Job = collections.namedtuple("Job", "name cmd cwd output needs threads seed result resume",
                             defaults=((), 1, None, "", ""))


def n_chains(row, preset):
    """The row's fraction of the preset's demonstration chains (at least 2, so one can be held out)."""
    return max(2, round(ROWS[row].fraction * dtm.DTMConfig(**dtm.DTM_PRESETS[preset]).n_chains))


def plan_jobs(row, preset, seeds, chains, work, threads):
    """The row's jobs in order of need, in its folder `work`; each seed's in work/seed<s>/."""
    script = lambda name, *args: [sys.executable, os.path.join(ROOT, name), *args]  # noqa: E731
    runs = lambda cwd, name: os.path.join(cwd, "runs", name)  # noqa: E731
    on_chains = ["--chains", str(chains), "--scene", ROWS[row].eval_scene]  # the row's evaluation chains
    dtm_cmd = script("train.py", "--stage", "dtm", "--preset", preset, f"--n_chains={n_chains(row, preset)}",
                     f"--scenes={','.join(ROWS[row].scenes)}")
    expert_cmd = script("evaluate.py", "--policy", "expert", *on_chains, "--json", "runs/eval_expert.json")
    jobs = [Job("dtm", dtm_cmd, work, runs(work, "dtm.pt"), threads=threads, resume=runs(work, "dtm_resume.pt")),
            Job("expert", expert_cmd, work, runs(work, "eval_expert.json"), ("dtm",), result="expert")]
    for s in seeds:
        cwd = os.path.join(work, f"seed{s}")
        for policy, flags, checkpoint in (("dtp", [], "policy"), ("baseline", ["--no-traj"], "policy_baseline")):
            train_cmd = script("train.py", "--stage", "policy", "--preset", preset, *flags, f"--seed={s}")
            eval_cmd = script("evaluate.py", "--policy", policy, *on_chains, "--json", f"runs/eval_{policy}.json")
            jobs.append(Job(f"{policy}_s{s}", train_cmd, cwd, runs(cwd, f"{checkpoint}.pt"), ("dtm",), seed=s,
                            resume=runs(cwd, f"{checkpoint}_resume.pt")))
            jobs.append(Job(f"eval_{policy}_s{s}", eval_cmd, cwd, runs(cwd, f"eval_{policy}.json"),
                            (f"{policy}_s{s}",), seed=s, result=policy))
        # the DTM's cost: the same policy's first subtasks given the expert's own path instead of the DTM's plans
        oracle = script("tools/diagnose.py", "--trajectory", "oracle", *on_chains, "--json", "runs/eval_oracle.json")
        jobs.append(Job(f"oracle_s{s}", oracle, cwd, runs(cwd, "eval_oracle.json"), (f"dtp_s{s}",), seed=s,
                        result="dtp_expert_path"))
    return jobs


def git_commit():
    """The code's commit, marked +dirty when tracked files other than docs/results/ (what rows write) differ."""
    run = lambda *a: subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()  # noqa: E731
    dirty = run("status", "--porcelain", "--untracked-files=no", "--", ".", ":!docs/results")
    return (run("rev-parse", "--short", "HEAD") or "unknown") + ("+dirty" if dirty else "")


def result_path(job, row, preset, results_dir):
    """docs/results/<preset>_<row>_<policy>_s<seed>.json, or expert_<scene>.json."""
    name = f"expert_{ROWS[row].eval_scene}" if job.result == "expert" else f"{preset}_{row}_{job.result}_s{job.seed}"
    return os.path.join(results_dir, f"{name}.json")


def write_result(job, row, preset, seconds, results_dir, meta):
    """The job's evaluation JSON -> result_path's small file: the numbers the table reads, not the per-chain lists."""
    r, spec = json.loads(pathlib.Path(job.output).read_text()), ROWS[row]
    out = {"row": "expert"} if job.result == "expert" else {"row": row, "preset": preset, "seed": job.seed,
           "train_data": f"{n_chains(row, preset)} chains, {''.join(spec.scenes)}", "paper_setting": spec.paper}
    out |= {"policy": job.result, "eval_scene": spec.eval_scene, "seconds": seconds, **meta,
            **{k: r.get(k) for k in ("n_chains", "success_rates", "avg_len", "per_category", "first_per_category")}}
    return evaluate.write_json(out, result_path(job, row, preset, results_dir))


def run(jobs, workers, on_done, log_dir):
    """Run jobs, needs first, `workers` at once, each in its cwd with its threads, logging to log_dir/<name>.log and
    skipping those whose output exists; on_done(job, seconds) after each. Stops at the first failure, naming its log."""
    os.makedirs(log_dir, exist_ok=True)
    done = {j.name for j in jobs if os.path.exists(j.output)}
    left, running = [j for j in jobs if j.name not in done], {}
    for name in sorted(done):
        print(f"  skip {name}: its output exists", flush=True)
    while left or running:
        for j in [j for j in left if set(j.needs) <= done][:workers - len(running)]:
            left.remove(j)
            os.makedirs(os.path.join(j.cwd, "runs"), exist_ok=True)
            if j.seed is not None:  # a seed's folder: data/ and runs/dtm.pt are the row's, where train.py looks
                for link, target in (("data", "../data"), ("runs/dtm.pt", "../../runs/dtm.pt")):
                    if not os.path.lexists(os.path.join(j.cwd, link)):
                        os.symlink(target, os.path.join(j.cwd, link))
            cmd = j.cmd + (["--resume"] if j.resume and os.path.exists(j.resume) else [])
            env = dict(os.environ, OMP_NUM_THREADS=str(j.threads), MKL_NUM_THREADS=str(j.threads))
            print(f"  start {j.name}{' (resumed)' if '--resume' in cmd else ''}", flush=True)
            with open(os.path.join(log_dir, f"{j.name}.log"), "w") as log:  # the child keeps its own handle
                proc = subprocess.Popen(cmd, cwd=j.cwd, env=env, stdout=log, stderr=subprocess.STDOUT)
            running[j.name] = (j, proc, time.time())
        time.sleep(1)
        for name, (j, proc, t0) in list(running.items()):
            if proc.poll() is None:
                continue
            del running[name]
            if proc.returncode != 0:
                for _, other, _ in running.values():
                    other.terminate()
                raise SystemExit(f"error: job {name} failed (exit {proc.returncode}); see "
                                 f"{os.path.join(log_dir, name + '.log')}, then run the same command again to carry on")
            done.add(name)
            print(f"  done  {name} in {time.time() - t0:.0f} s", flush=True)
            on_done(j, time.time() - t0)


# the table: the result files -> the README's Table II and docs/table2.png; the paper's rows (CALVIN, 1000 chains) ---
PAPER_ROWS = [("GR-1 baseline (the paper's)", "ABC -> D", [0.815, 0.651, 0.498, 0.392, 0.297], 2.65),
              ("DTP (the paper's)", "ABC -> D", [0.869, 0.751, 0.636, 0.549, 0.465], 3.27),
              ("GR-1 baseline (the paper's)", "10 % ABCD -> D", [0.698, 0.415, 0.223, 0.133, 0.052], 1.52),
              ("DTP (the paper's)", "10 % ABCD -> D", [0.742, 0.511, 0.372, 0.269, 0.188], 2.08)]
ROW_ORDER = (*ROWS, "expert")  # the rows, then the expert's
POLICY_NAMES = {"baseline": "GR-1 baseline (no pre-training)", "dtp": "DTP (no pre-training)",
                "dtp_expert_path": "DTP given the expert's path (first subtasks)",
                "expert": "scripted expert (upper bound)"}


def load_results(paths):
    """write_result's files -> {(row, policy, eval_scene): [one result per seed]} in ROW_ORDER; exits on a bad file."""
    groups = {}
    for path in paths:
        try:
            r = json.loads(pathlib.Path(path).read_text())
            missing = {"row", "policy", "eval_scene", "success_rates", "avg_len", "per_category"} - r.keys()
            missing |= {"preset", "seed", "train_data"} - r.keys() if r.get("row") != "expert" else set()
            if missing:
                raise ValueError(f"missing {', '.join(sorted(missing))}")
            if r["row"] not in ROW_ORDER or r["policy"] not in POLICY_NAMES or len(r["success_rates"]) not in (1, 5):
                raise ValueError("unknown row, policy or rates")
        except (OSError, ValueError, TypeError, AttributeError) as err:
            raise SystemExit(f"error: {path} is not a result file of tools/table2.py ({err}); remove it or run its "
                             "row again") from None
        groups.setdefault((r["row"], r["policy"], r["eval_scene"]), []).append(r)
    return dict(sorted(groups.items(), key=lambda kv: (ROW_ORDER.index(kv[0][0]), list(POLICY_NAMES).index(kv[0][1]))))


def spread(values, digits):  # the table's cells: the mean, and (min-max) where the values differ
    mean, low, high = (f"{x:.{digits}f}" for x in (np.mean(values), min(values), max(values)))
    return mean if low == high else f"{mean} ({low}-{high})"


def results_table(groups):
    """The README's markdown table: SR@1..5 and Avg. Len., mean and min-max over seeds, the paper's rows for scale."""
    lines = ["| method | data | seeds | 1 | 2 | 3 | 4 | 5 | Avg. Len. |", "| --- " * 9 + "|"]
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
    """The DTP/baseline ratio of Avg. Len. per row, the first subtasks per category, the commits of the numbers."""
    lines = []
    for (row, policy, scene), rs in groups.items():
        if policy == "dtp" and (row, "baseline", scene) in groups:
            base, dtp = (np.mean([r["avg_len"] for r in g]) for g in (groups[row, "baseline", scene], rs))
            lines.append(f"{row}: DTP Avg. Len. {dtp:.2f} / baseline {base:.2f} = "
                         + (f"{dtp / base:.2f}x" if base > 0 else "baseline completes nothing"))
    categories = sorted({c for rs in groups.values() for r in rs for c in r["per_category"]})
    lines += ["\nfirst subtasks per category (what SR@1 counts; successes / attempts over all seeds):\n",
              "| method | data | " + " | ".join(categories) + " |", "| --- | --- |" + " --- |" * len(categories)]
    for (row, policy, scene), rs in groups.items():
        f = [r.get("first_per_category") for r in rs]  # summed over seeds; no line where a result file lacks them
        if all(f):
            cells = [f"{sum(x[c]['successes'] for x in f if c in x)}/{sum(x[c]['attempts'] for x in f if c in x)}"
                     for c in categories]
            lines.append(f"| {POLICY_NAMES[policy]} | {row}, {scene} | " + " | ".join(cells) + " |")
    commits = sorted({r.get("commit", "?") for rs in groups.values() for r in rs})
    return "\n".join(lines + [f"\ncommits: {', '.join(commits)}"])


def plot_table2(groups, path):
    """SR@1..5 per row: DTP and baseline (mean, seeds' min-max shaded), the expert dashed, the expert's path a star."""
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
    evaluate.save_figure(fig, path)
    return path


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    command = parser.add_mutually_exclusive_group(required=True)
    command.add_argument("--row", choices=list(ROWS), help="run this row's jobs")
    command.add_argument("--table", nargs="+", metavar="JSON", help="print the table of these docs/results/*.json")
    parser.add_argument("--figure", help="with --table: also draw SR@1..5 per row here (docs/table2.png)")
    parser.add_argument("--jobs", type=int, default=2,
                        help="jobs side by side at one thread; the DTM, alone, at this many (default 2)")
    args = parser.parse_args(argv)
    if args.table:
        groups = load_results(args.table)
        print(results_table(groups) + "\n\n" + results_details(groups))
        if args.figure:
            print(f"wrote {plot_table2(groups, args.figure)}")
        return groups
    if args.figure:
        parser.error("--figure goes with --table")
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    work, results = os.path.join(ROOT, "rows", PRESET, args.row), os.path.join(ROOT, "docs", "results")
    jobs = plan_jobs(args.row, PRESET, SEEDS, CHAINS, work, threads=args.jobs)
    machine = (f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}, "
               f"{'cuda' if torch.cuda.is_available() else 'no GPU'}")
    meta = {"commit": git_commit(), "date": time.strftime("%Y-%m-%d"), "machine": machine}
    print(f"row {args.row} ({ROWS[args.row].paper} in the paper), preset {PRESET}, seeds {SEEDS}, "
          f"{len(jobs)} jobs in {work}; commit {meta['commit']}", flush=True)
    seconds, t0 = {}, time.time()

    def on_done(job, s):  # s: None for a job an earlier run did
        seconds[job.name] = None if s is None else round(s)
        if job.result:
            parts = {k: seconds.get(k) for k in ("dtm", *job.needs, job.name)}
            elapsed = {"row_elapsed_s": round(time.time() - t0)}  # this command's wall time so far, its jobs included
            print(f"  wrote {write_result(job, args.row, PRESET, parts, results, meta | elapsed)}", flush=True)

    run(jobs, args.jobs, on_done, os.path.join(work, "logs"))
    for job in jobs:  # evaluations an earlier run finished but did not write up (interrupted, or results deleted)
        if job.result and not os.path.exists(result_path(job, args.row, PRESET, results)):
            on_done(job, None)
    print(f"row {args.row} done in {(time.time() - t0) / 60:.1f} min; "
          f"python tools/table2.py --table {os.path.relpath(results)}/*.json")


if __name__ == "__main__":
    main()
