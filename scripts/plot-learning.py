#!/usr/bin/env python3
"""Learning curves of every policy of one or more `stac reproduce` runs on one figure.

Usage: scripts/plot-learning.py OUT.png SCENARIO TRAIN_DIR [TRAIN_DIR ...]
  e.g. scripts/plot-learning.py results/regime/learning-reach.png reach runs/regime-reach/train
Reads TRAIN_DIR/<policy>-<scenario>-seed<k>/metrics.jsonl; per policy, the mean over seeds
with a band from the smallest to the largest seed, for the episode return, the crash rate,
approx-KL, the clip fraction, PPO's share of the step, log10(-s_min) of the
regulariser's margin (while negative) and, when a run moved it (`ppo.lr_schedule =
"kl-adaptive"`), the learning rate. The legend gives each policy's seeds and mean wall
time per run (rollout + update).
"""
import collections
import glob
import json
import math
import os
import re
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

out, scenario, dirs = sys.argv[1], sys.argv[2], sys.argv[3:]
runs = collections.defaultdict(list)
for d in dirs:
    for path in sorted(glob.glob(os.path.join(d, f"*-{scenario}-seed*", "metrics.jsonl"))):
        name = os.path.basename(os.path.dirname(path))
        policy = re.sub(rf"-{scenario}-seed\d+$", "", name)
        runs[policy].append([json.loads(line) for line in open(path)])
if not runs:
    sys.exit(f"no {scenario} runs under {dirs}")

def neg_log(m):
    s = m.get("margin_min")
    return math.log10(-s) if isinstance(s, (int, float)) and s is not None and s < 0 else float("nan")

panels = [
    ("episode return", lambda m: m["episode_return"]),
    ("termination rate (crash or collision)", lambda m: m.get("termination_rate", m.get("crash_rate"))),
    ("approx-KL", lambda m: m["approx_kl"]),
    ("clip fraction", lambda m: m["clip_fraction"]),
    ("PPO share of the step", lambda m: m.get("ppo_share", float("nan"))),
    ("log10(-s_min), regulariser margin", neg_log),
]
# The learning rate when some run moved it (ppo.lr_schedule = "kl-adaptive").
def lr(m):
    v = m.get("learning_rate")
    return v if isinstance(v, (int, float)) else float("nan")
if len({lr(m) for seeds in runs.values() for s in seeds for m in s if not math.isnan(lr(m))}) > 1:
    panels.append(("learning rate", lr))
cols = 3 if len(panels) <= 6 else 4
fig, axes = plt.subplots(2, cols, figsize=(16 if cols == 3 else 21, 8))
for ax in list(axes.flat)[len(panels):]:
    ax.set_visible(False)
for ax, (label, f) in zip(axes.flat, panels):
    for policy, seeds in sorted(runs.items()):
        n = min(len(s) for s in seeds)
        xs = [seeds[0][i]["iteration"] for i in range(n)]
        vals = [[f(s[i]) if f(s[i]) is not None else float("nan") for s in seeds] for i in range(n)]
        def clean(v):
            return [x for x in v if isinstance(x, (int, float)) and not math.isnan(x)]
        mean = [sum(clean(v)) / len(clean(v)) if clean(v) else float("nan") for v in vals]
        lo = [min(clean(v)) if clean(v) else float("nan") for v in vals]
        hi = [max(clean(v)) if clean(v) else float("nan") for v in vals]
        wall = sum(sum(m["rollout_s"] + m["update_s"] for m in s) for s in seeds) / len(seeds)
        (line,) = ax.plot(xs, mean, label=f"{policy} ({len(seeds)} seeds, {wall / 60:.1f} min/run)")
        ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.2)
    if label in ("approx-KL", "learning rate"):
        ax.set_yscale("log")
    if label == "approx-KL":
        ax.axhspan(0.005, 0.05, color="green", alpha=0.08)
    ax.set_title(label)
    ax.set_xlabel("iteration")
axes.flat[0].legend(fontsize=8)
fig.suptitle(f"{scenario}: learning curves, mean over seeds, band = min..max ({', '.join(dirs)})")
fig.tight_layout()
fig.savefig(out, dpi=85)
print(f"wrote {out}")
