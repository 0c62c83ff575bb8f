#!/usr/bin/env python3
"""Copy the best run of each policy of a `stac reproduce` directory into checkpoints/.

    scripts/ship-checkpoints.py runs/reproduce [checkpoints] [--tag TAG] [--only P,Q] [--rename SRC=DST ...]

For every (scenario, policy, seed) in results.json's `best_seeds` (the best run by the
evaluation in the first loop: fewest collisions and crashes, then the smallest mean final
error), copies <out>/train/<policy>-<scenario>-seed<k>/ to <dest>/<policy>-<scenario>-cpu/
with its preset (config.toml, checkpoint/preset.toml), command (run.json), metrics and
learning curve. optim.bpk is left out (evaluation and certification only) except for
stac-reach-cpu, which stays resumable. With --tag TAG the directories are named
<policy>-TAG-<scenario>-cpu (a variant's runs, e.g. `--tag certified` for a reproduce run
with the certifiable preset fields). An existing destination is replaced only after the
copy is complete (copy to a temporary directory, then rename). `--only` ships only the
named policies; `--rename SRC=DST` ships policy SRC's run under DST's name (e.g. a preset
that has since become the default: `--rename stac-two-adam=stac`). Adam's states
(optim.bpk, and optim-reg.bpk of two-adam runs) travel together or not at all.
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
    only, rename = None, {}
    while "--only" in args:
        i = args.index("--only")
        only = set(args[i + 1].split(","))
        del args[i : i + 2]
    while "--rename" in args:
        i = args.index("--rename")
        src, _, dst = args[i + 1].partition("=")
        if not dst:
            print("error: --rename needs SRC=DST", file=sys.stderr)
            return 2
        rename[src] = dst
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
        if only is not None and policy not in only:
            continue
        src = out / "train" / f"{policy}-{scenario}-seed{seed}"
        shipped = rename.get(policy, policy)
        name = f"{shipped}-{tag}-{scenario}-cpu" if tag else f"{shipped}-{scenario}-cpu"
        target = dest / name
        tmp = dest / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        keep_optim = name == "stac-reach-cpu"
        shutil.copytree(src, tmp, ignore=lambda d, files: [f for f in files if f == ".lock" or (f in ("optim.bpk", "optim-reg.bpk") and not keep_optim)])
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
