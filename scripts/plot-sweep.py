#!/usr/bin/env python3
"""Plot and tabulate issue 24's regime sweep (scripts/sweep-regime.sh).

Usage: scripts/plot-sweep.py RUNS_DIR OUT_STEM
  e.g. scripts/plot-sweep.py runs/sweep-reach results/regime/sweep-reach
Writes OUT_STEM.png (approx-KL per iteration of every run, one panel per cost map, and the
return's change against the median KL) and OUT_STEM.md (one row per run).
"""
import glob
import json
import os
import statistics as st
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

runs_dir, stem = sys.argv[1], sys.argv[2]
runs = {}
for d in sorted(glob.glob(os.path.join(runs_dir, "*", "metrics.jsonl"))):
    name = os.path.basename(os.path.dirname(d))
    runs[name] = [json.loads(line) for line in open(d)]
if not runs:
    sys.exit(f"no runs with metrics.jsonl under {runs_dir}")

maps = ["ours", "metres", "authors"]
fig, axes = plt.subplots(1, 4, figsize=(18, 4.2))
for ax, m in zip(axes, maps):
    for name, ms in runs.items():
        if name.split("_")[0] != m:
            continue
        ax.semilogy([r["iteration"] for r in ms], [max(r["approx_kl"], 1e-5) for r in ms], label=name.split("_", 1)[1])
    ax.axhspan(0.005, 0.05, color="green", alpha=0.12, label="sane band 0.005-0.05")
    ax.set_title(f"cost map: {m}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("approx-KL")
    ax.legend(fontsize=7)
ax = axes[3]
rows = []
for name, ms in runs.items():
    kl = st.median(r["approx_kl"] for r in ms)
    r0, r1 = ms[0]["episode_return"], st.mean(r["episode_return"] for r in ms[-3:])
    term = lambda r: r.get("termination_rate", r.get("crash_rate"))  # the old files' name
    c0, c1 = term(ms[0]), st.mean(term(r) for r in ms[-3:])
    rows.append((name, kl, max(r["approx_kl"] for r in ms), st.median(r["clip_fraction"] for r in ms), r0, r1, c0, c1))
    ax.scatter(kl, r1 - r0, marker={"ours": "o", "metres": "s", "authors": "^"}[name.split("_")[0]])
    ax.annotate(name, (kl, r1 - r0), fontsize=6)
ax.set_xscale("log")
ax.axvspan(0.005, 0.05, color="green", alpha=0.12)
ax.set_xlabel("median approx-KL")
ax.set_ylabel("return: last 3 iterations - first")
ax.set_title("movement vs PPO health")
fig.suptitle(f"regime sweep ({runs_dir}): cost map x learning rate x initial log sigma")
fig.tight_layout()
fig.savefig(stem + ".png", dpi=90)
with open(stem + ".md", "w") as f:
    f.write(f"Regime sweep from `{runs_dir}` (scripts/sweep-regime.sh; vanilla, 100 Adam steps per iteration).\n\n")
    f.write("| run | median KL | max KL | median clip | return first -> last 3 | terminated first -> last 3 |\n| --- | --- | --- | --- | --- | --- |\n")
    for name, kl, klmax, cf, r0, r1, c0, c1 in rows:
        f.write(f"| {name} | {kl:.4f} | {klmax:.3f} | {cf:.2f} | {r0:.1f} -> {r1:.1f} | {c0:.2f} -> {c1:.2f} |\n")
print(f"wrote {stem}.png, {stem}.md")
