#!/usr/bin/env python3
"""Copy the best run of each policy of a `stac reproduce` directory into checkpoints/.

    scripts/ship-checkpoints.py runs/reproduce [checkpoints] [--tag TAG]

For every (scenario, policy, seed) in results.json's `best_seeds` (the best run by the
evaluation in the first loop: fewest collisions and crashes, then the smallest mean final
error), copies <out>/train/<policy>-<scenario>-seed<k>/ to <dest>/<policy>-<scenario>-cpu/
with its preset (config.toml, checkpoint/preset.toml), command (run.json), metrics and
learning curve. optim.bpk is left out (evaluation and certification only) except for
stac-reach-cpu, which stays resumable. With --tag TAG the directories are named
<policy>-TAG-<scenario>-cpu (a variant's runs, e.g. `--tag certified` for a reproduce run
with the certifiable preset fields). An existing destination is replaced only after the
copy is complete (copy to a temporary directory, then rename).
"""
import json
import shutil
import sys
from pathlib import Path


def main() -> int:
    args = sys.argv[1:]
    tag = None
    if "--tag" in args:
        i = args.index("--tag")
        if i + 1 >= len(args):
            print("error: --tag needs a name", file=sys.stderr)
            return 2
        tag = args[i + 1]
        del args[i : i + 2]
    if len(args) not in (1, 2):
        print(__doc__.strip(), file=sys.stderr)
        return 2
    out = Path(args[0])
    dest = Path(args[1]) if len(args) == 2 else Path("checkpoints")
    results = out / "results.json"
    if not results.is_file():
        print(f"error: {results} not found: run `stac reproduce --out {out}` first", file=sys.stderr)
        return 1
    report = json.loads(results.read_text())
    for scenario, policy, seed in report["best_seeds"]:
        src = out / "train" / f"{policy}-{scenario}-seed{seed}"
        name = f"{policy}-{tag}-{scenario}-cpu" if tag else f"{policy}-{scenario}-cpu"
        target = dest / name
        tmp = dest / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        keep_optim = name == "stac-reach-cpu"
        shutil.copytree(src, tmp, ignore=lambda d, files: [f for f in files if f == ".lock" or (f == "optim.bpk" and not keep_optim)])
        old = dest / f".{name}.old"
        shutil.rmtree(old, ignore_errors=True)
        if target.exists():
            target.rename(old)
        tmp.rename(target)
        shutil.rmtree(old, ignore_errors=True)
        print(f"{target}: {src} (seed {seed}){' with optim.bpk' if keep_optim else ''}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
