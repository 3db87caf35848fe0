"""The paper's Table II in miniature (Section IV-C, its ablation: the rows without pre-training): one command per row runs its
collection, both stages for the DTP and the GR-1 baseline over the policy seeds, the evaluations and the
expert, and writes the row's numbers to docs/results/ as small JSON files, one per policy and seed.

    python tools/table2.py --row A-A                    # 3 policy seeds of DTP and baseline, tiny preset
    python tools/table2.py --row ABC-D --seeds 0        # the unseen scene D, one seed
    python tools/table2.py --row 10pct --seeds 0        # a tenth of A-A's demonstration chains
    python evaluate.py --table docs/results/tiny_*.json docs/results/expert_*.json --figure docs/table2.png

The rows share one recipe. Collection and the DTM (one per row) come first, with all cores; then the
DTP and the baseline of every seed, and their 100-chain evaluations, run as one-thread jobs side by side
(`--jobs`, 2 for a 2-core machine). Each row also plays the DTP with the expert's own path on the same first
subtasks (tools/diagnose.py's oracle: what the DTM's plans cost) and the expert on its evaluation scene (the
upper bound). Work happens in rows/<preset>/<row>/ (logs in its logs/): a job whose output is there already
is skipped, so running the command again after an interruption carries on, a killed training job from its
last checkpoint (train.py --resume). Delete the folder to start a row again.
"""
import argparse
import dataclasses
import datetime
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import dtm  # noqa: E402
import evaluate  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Row:
    scenes: tuple  # scenes the demonstrations are played in (dtm.DTMConfig.scenes)
    fraction: float  # of the preset's demonstration chains (dtm.DTMConfig.n_chains)
    eval_scene: str  # where the 100 evaluation chains are played
    paper: str  # the paper's name for the setting


ROWS = {"A-A": Row(("A",), 1.0, "A", "D -> D"),
        "ABC-D": Row(("A", "B", "C"), 1.0, "D", "ABC -> D"),
        "10pct": Row(("A",), 0.1, "A", "10 % ABCD -> D")}
# Seconds a job takes on 2 cores, for the time estimate only. tiny: measured with 120 chains (dtm: collection plus
# its steps, with both cores to itself; the rest: one thread each, beside another row's job); table2: its per-step
# costs times its steps, the evaluations guessed.
ESTIMATE_S = {"tiny": dict(dtm=630, dtp=190, baseline=155, eval_dtp=250, eval_baseline=150, oracle=60, expert=128),
              "table2": dict(dtm=1800, dtp=1330, baseline=1030, eval_dtp=300, eval_baseline=200, oracle=100, expert=100)}


@dataclasses.dataclass
class Job:
    name: str  # also its log file's name
    kind: str  # a key of ESTIMATE_S
    cmd: list  # argv, run in cwd
    cwd: str
    output: str  # the file the job makes: it is skipped when this exists
    needs: tuple = ()  # names of jobs that must end first (an evaluation's: the training it evaluates)
    threads: int = 1
    seed: int = None  # a policy seed: cwd is work/seed<s>/, linked to the row's data and DTM (link_seed_folder)
    result: str = ""  # the policy its numbers go to docs/results/ under ("": none)
    resume: str = ""  # a training job's resume checkpoint: when it exists, the job carries on from it


def n_chains(row, preset):
    """The row's demonstration chains: its fraction of the preset's (at least 2, so one can be held out)."""
    return max(2, round(ROWS[row].fraction * dtm.DTMConfig(**dtm.DTM_PRESETS[preset]).n_chains))


def plan_jobs(row, preset, seeds, chains, work, threads):
    """The row's jobs in order of need. work: the row's folder; each seed gets work/seed<s>/ with links to the row's
    data/ and runs/dtm.pt, so its two policies and evaluations find them as train.py and evaluate.py expect."""
    spec, py = ROWS[row], sys.executable
    script = lambda name: os.path.join(ROOT, name)  # noqa: E731
    on_chains = ["--chains", str(chains), "--scene", spec.eval_scene]  # the row's evaluation chains
    runs = lambda cwd, name: os.path.join(cwd, "runs", name)  # noqa: E731
    jobs = [Job("dtm", "dtm", [py, script("train.py"), "--stage", "dtm", "--preset", preset,
                               f"--n_chains={n_chains(row, preset)}", f"--scenes={','.join(spec.scenes)}"], work,
                runs(work, "dtm.pt"), threads=threads, resume=runs(work, "dtm_resume.pt")),
            Job("expert", "expert", [py, script("evaluate.py"), "--policy", "expert", *on_chains, "--json",
                                     "runs/eval_expert.json"], work, runs(work, "eval_expert.json"), ("dtm",),
                result="expert")]
    for s in seeds:
        cwd = os.path.join(work, f"seed{s}")
        for policy, flags, checkpoint in (("dtp", [], "policy"), ("baseline", ["--no-traj"], "policy_baseline")):
            jobs.append(Job(f"{policy}_s{s}", policy, [py, script("train.py"), "--stage", "policy", "--preset", preset,
                                                       *flags, f"--seed={s}"], cwd, runs(cwd, f"{checkpoint}.pt"),
                            ("dtm",), seed=s, resume=runs(cwd, f"{checkpoint}_resume.pt")))
            jobs.append(Job(f"eval_{policy}_s{s}", f"eval_{policy}", [py, script("evaluate.py"), "--policy", policy,
                                                                      *on_chains, "--json", f"runs/eval_{policy}.json"],
                            cwd, runs(cwd, f"eval_{policy}.json"), (f"{policy}_s{s}",), seed=s, result=policy))
        # the DTM's cost: the same first subtasks given the expert's own path (in A-A's table; in the others, a diagnosis)
        jobs.append(Job(f"oracle_s{s}", "oracle", [py, script("tools/diagnose.py"), "--trajectory", "oracle", *on_chains,
                                                   "--json", "runs/eval_oracle.json"], cwd, runs(cwd, "eval_oracle.json"),
                        (f"dtp_s{s}",), seed=s, result="dtp_expert_path"))
    return jobs


def link_seed_folder(cwd):
    """A seed's folder cwd: cwd/data -> ../data and cwd/runs/dtm.pt -> the row's, made once the DTM exists."""
    os.makedirs(os.path.join(cwd, "runs"), exist_ok=True)
    for link, target in ((os.path.join(cwd, "data"), os.path.join("..", "data")),
                         (os.path.join(cwd, "runs", "dtm.pt"), os.path.join("..", "..", "runs", "dtm.pt"))):
        if not os.path.lexists(link):
            os.symlink(target, link)


def git_commit():
    """The code's commit, marked +dirty when tracked files other than docs/results/ (what rows write) differ from it."""
    run = lambda *a: subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()  # noqa: E731
    commit = run("rev-parse", "--short", "HEAD") or "unknown"
    return commit + ("+dirty" if run("status", "--porcelain", "--untracked-files=no", "--", ".", ":!docs/results") else "")


def machine():
    return (f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, torch {torch.__version__}, "
            f"{'cuda' if torch.cuda.is_available() else 'no GPU'}")


def result_path(job, row, preset, results_dir):
    """Where an evaluation job's numbers go: docs/results/<preset>_<row>_<policy>_s<seed>.json, or expert_<scene>.json."""
    name = f"expert_{ROWS[row].eval_scene}" if job.result == "expert" else f"{preset}_{row}_{job.result}_s{job.seed}"
    return os.path.join(results_dir, f"{name}.json")


def write_result(job, row, preset, seconds, results_dir, meta):
    """The job's evaluation JSON (evaluate.py's or tools/diagnose.py's) -> result_path's small file, the numbers the
    table reads without the per-chain lists. Returns its path."""
    r, spec = json.loads(pathlib.Path(job.output).read_text()), ROWS[row]
    out = {"row": "expert"} if job.result == "expert" else {
        "row": row, "preset": preset, "seed": job.seed, "train_data": f"{n_chains(row, preset)} chains, "
        f"{''.join(spec.scenes)}", "paper_setting": spec.paper}
    out |= {"policy": job.result, "eval_scene": spec.eval_scene, "seconds": seconds, **meta,
            **{k: r.get(k) for k in ("n_chains", "success_rates", "avg_len", "per_category", "first_per_category")}}
    return evaluate.write_json(out, result_path(job, row, preset, results_dir))


def run(jobs, workers, estimate, on_done, log_dir):
    """Run jobs with their needs met, at most `workers` at once, each with its threads, logging to log_dir/<name>.log;
    jobs whose output exists are skipped. on_done(job, seconds) after each. Stops at the first failure, naming its log."""
    left = [j for j in jobs if not os.path.exists(j.output)]
    for j in jobs:
        if os.path.exists(j.output):
            print(f"  skip {j.name}: {os.path.relpath(j.output, ROOT)} exists", flush=True)
    running, done, t0 = {}, {j.name for j in jobs if os.path.exists(j.output)}, time.time()
    os.makedirs(log_dir, exist_ok=True)
    while left or running:
        for j in [j for j in left if set(j.needs) <= done]:
            if len(running) >= workers:
                break
            if j.seed is not None:
                link_seed_folder(j.cwd)
            os.makedirs(os.path.join(j.cwd, "runs"), exist_ok=True)
            cmd = j.cmd + (["--resume"] if j.resume and os.path.exists(j.resume) else [])
            env = dict(os.environ, OMP_NUM_THREADS=str(j.threads), MKL_NUM_THREADS=str(j.threads))
            log = open(os.path.join(log_dir, f"{j.name}.log"), "w")
            running[j.name] = (j, subprocess.Popen(cmd, cwd=j.cwd, env=env, stdout=log, stderr=subprocess.STDOUT), time.time(), log)
            left.remove(j)
            eta = (sum(estimate[k.kind] for k in left) + sum(estimate[r[0].kind] for r in running.values())) / workers
            print(f"[{(time.time() - t0) / 60:5.1f} min] start {j.name}{' (resumed)' if '--resume' in cmd else ''}; "
                  f"about {eta / 60:.0f} min of the row left", flush=True)
        time.sleep(2)
        for name, (j, proc, start, log) in list(running.items()):
            if proc.poll() is None:
                continue
            log.close()
            del running[name]
            if proc.returncode != 0:
                for other in running.values():
                    other[1].terminate()
                raise SystemExit(f"error: job {name} failed (exit {proc.returncode}); see {log.name}, then run the "
                                 f"same command again to carry on")
            done.add(name)
            print(f"[{(time.time() - t0) / 60:5.1f} min] done  {name} in {time.time() - start:.0f} s", flush=True)
            on_done(j, time.time() - start)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--row", required=True, choices=list(ROWS))
    parser.add_argument("--preset", default="tiny", choices=list(dtm.DTM_PRESETS), help="both stages' preset")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="policy seeds (default 0 1 2)")
    parser.add_argument("--chains", type=int, default=100, help="evaluation chains (default 100)")
    parser.add_argument("--jobs", type=int, default=2, help="jobs side by side, one thread each (default 2)")
    parser.add_argument("--work", default=os.path.join(ROOT, "rows"), help="where the rows' files go (default rows/)")
    parser.add_argument("--results", default=os.path.join(ROOT, "docs", "results"), help="where the JSON goes")
    args = parser.parse_args(argv)
    if args.jobs < 1 or args.chains < 1 or min(args.seeds) < 0:
        parser.error("--jobs and --chains must be >= 1 and --seeds >= 0")
    work = os.path.abspath(os.path.join(args.work, args.preset, args.row))
    os.makedirs(work, exist_ok=True)
    jobs = plan_jobs(args.row, args.preset, args.seeds, args.chains, work, threads=args.jobs)
    meta = {"commit": git_commit(), "date": datetime.date.today().isoformat(), "machine": machine()}
    print(f"row {args.row} ({ROWS[args.row].paper} in the paper), preset {args.preset}, seeds {args.seeds}, "
          f"{len(jobs)} jobs in {work}; commit {meta['commit']}", flush=True)
    seconds, t0 = {}, time.time()

    def on_done(job, s):
        seconds[job.name] = round(s) if s is not None else None
        if job.result:
            parts = {k: seconds.get(k) for k in ("dtm", *job.needs, job.name)}  # None: done by an earlier run
            elapsed = {"row_elapsed_s": round(time.time() - t0)}  # this command's wall time so far, its jobs included
            print(f"  wrote {write_result(job, args.row, args.preset, parts, args.results, meta | elapsed)}", flush=True)

    run(jobs, args.jobs, ESTIMATE_S[args.preset], on_done, os.path.join(work, "logs"))
    for job in jobs:  # evaluations an earlier run finished but did not write up (interrupted, or results deleted)
        if job.result and not os.path.exists(result_path(job, args.row, args.preset, args.results)):
            on_done(job, None)
    print(f"row {args.row} done in {(time.time() - t0) / 60:.1f} min; "
          f"python evaluate.py --table {os.path.relpath(args.results)}/*.json")


if __name__ == "__main__":
    main()
