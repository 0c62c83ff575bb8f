#!/usr/bin/env python3
"""Final error against the tight certificate's orders short (results/regime §12).

Usage: scripts/plot-frontier.py results/regime/frontier-obstacle.json results/regime/frontier-obstacle.png

Reads the measured points (held-out final error with its 95 % interval, orders short from
`stac certify`) and draws them. The grey band is fixed-mpc's interval, the dashed line the
lower bound on the orders short of any network that computes the near-target schedule, and
crosses mark networks that crashed in some episodes.
"""
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

if len(sys.argv) != 3:
    sys.exit(__doc__)
data = json.load(open(sys.argv[1]))
style = {
    "shipped": ("k", "s", "shipped checkpoints"),
    "clone": ("tab:blue", "o", "clone of the schedule"),
    "capped": ("tab:orange", "v", "fit capped from stac's weights"),
    "shrunk": ("tab:green", "^", "clone shrunk from above"),
    "ppo": ("tab:red", "D", "PPO from the clone (30 its.)"),
    "budget": ("tab:purple", "*", "stac, budget 10^6, from the shrunk clone"),
    "budget-vanilla": ("tab:brown", "P", "vanilla from the shrunk clone"),
    "budget-tighter": ("tab:pink", "*", "stac, budget 10^5 or 10^4, from the shrunk clone"),
}
fig, ax = plt.subplots(figsize=(8, 5))
lo, hi = data["fixed_mpc"]["final_error_m"][1:]
ax.axhspan(lo, hi, color="0.85", label="fixed-mpc, 95 % interval")
ax.axvline(data["lower_bound_orders_short"], ls="--", color="0.4", label="lower bound for the schedule")
seen = set()
for p in data["points"]:
    colour, marker, name = style[p["kind"]]
    e, l, h = p["final_error_m"]
    crashed = p["crashes"] > 0
    y = min(e, 0.12)
    label = name if p["kind"] not in seen else None
    seen.add(p["kind"])
    if crashed:
        ax.scatter([p["orders_short"]], [y], marker="x", color=colour, s=60, label=label)
        ax.annotate(f"{p['crashes']} crashes", (p["orders_short"], y), textcoords="offset points", xytext=(4, 6 if p["kind"] == "shrunk" else -12), fontsize=7, color=colour)
    else:
        ax.errorbar([p["orders_short"]], [e], yerr=[[e - l], [h - e]], fmt=marker, color=colour, ms=8 if marker == "*" else 6, capsize=2, label=label)
ax.set_xlabel("tight certificate: orders of magnitude short (log10 γ/(1 − ρ))")
ax.set_ylabel("held-out final error [m] (points above 0.12 drawn at 0.12)")
ax.set_ylim(0.028, 0.125)
ax.set_title("obstacle: what the final error costs the certificate")
ax.legend(fontsize=7, loc="center", bbox_to_anchor=(0.45, 0.55))
fig.tight_layout()
fig.savefig(sys.argv[2], dpi=110)
print(f"wrote {sys.argv[2]}")
