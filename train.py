"""Training for both stages of the Diffusion Trajectory-guided Policy (paper Section III).

    python train.py --stage dtm                  # stage 1 (Sec. III-C): the Diffusion Trajectory Model -> runs/dtm.pt
    python train.py --stage policy               # stage 2 (Sec. III-D): the DTP policy                -> runs/policy.pt
    python train.py --stage policy --no-traj     # the GR-1 baseline (no trajectory tokens)          -> runs/policy_baseline.pt

Tiny CPU settings are the defaults; `--preset NAME` selects a bigger named preset and `--key=value`
overrides any field of the stage's config dataclass (unknown keys are rejected).
Demonstrations are collected through sim.py when data/demos_<preset>.npz does not exist yet.
"""
import argparse
import dataclasses
import os
import sys

import torch


# ---- shared helpers ----
def pick_device(name="auto"):
    """cuda, then mps, then cpu, unless `name` forces one."""
    if name != "auto":
        return torch.device(name)
    if torch.cuda.is_available():
        return torch.device("cuda")
    if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")


def atomic_save(obj, path):
    """torch.save to a temporary file, then rename: a crash never leaves a truncated checkpoint."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def apply_overrides(config, overrides):
    """Apply `--key=value` strings to a config dataclass, type-checked; unknown keys raise SystemExit."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    changes = {}
    for item in overrides:
        if not item.startswith("--") or "=" not in item:
            raise SystemExit(f"error: expected --key=value, got {item!r}")
        key, value = item[2:].split("=", 1)
        key = key.replace("-", "_")
        if key not in fields:
            raise SystemExit(f"error: unknown config key {key!r}; valid keys: {', '.join(sorted(fields))}")
        current = getattr(config, key)
        try:
            if isinstance(current, bool):
                if value.lower() not in ("true", "false", "1", "0"):
                    raise ValueError(value)
                changes[key] = value.lower() in ("true", "1")
            elif isinstance(current, tuple):
                changes[key] = tuple(type(current[0])(v) if current else v for v in value.split(",") if v)
            else:
                changes[key] = type(current)(value)
        except ValueError:
            raise SystemExit(f"error: --{key} expects a {type(current).__name__}, got {value!r}")
    return dataclasses.replace(config, **changes)  # re-runs __post_init__ checks


# ---- stage 1: dtm ----


# ---- stage 2: policy ----


# ---- command line ----
def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stage", required=True, choices=["dtm", "policy"])
    parser.add_argument("--preset", default="tiny", help="named preset of the stage's config (default: tiny)")
    parser.add_argument("--no-traj", action="store_true", help="stage policy: train the GR-1 baseline without trajectory tokens")
    parser.add_argument("--device", default="auto", help="auto (cuda, mps, cpu), or force one")
    args, overrides = parser.parse_known_args(argv)
    if args.stage == "dtm":
        if args.no_traj:
            parser.error("--no-traj only applies to --stage policy")
        train_dtm(args.preset, overrides, pick_device(args.device))
    else:
        train_policy(args.preset, overrides, pick_device(args.device), use_traj=not args.no_traj)


if __name__ == "__main__":
    main(sys.argv[1:])
