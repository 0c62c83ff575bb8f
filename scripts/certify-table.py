#!/usr/bin/env python3
"""The certificate side by side for several policies, as a Markdown table.

Usage: scripts/certify-table.py LABEL=report.json [LABEL=report.json ...] > table.md

Each report is `stac certify ... --json report.json`. Rows: every constant of the tight
column (worst sample) in its tight form for every policy, the paper and sound forms for the
first policy, then the flown loop (local, worst and mean over the samples) and the observed
spread of rollouts from one start under different noise. Written for the README's
certificate table (issue 13); the numbers are the JSON's, nothing is recomputed.
"""
import json
import math
import sys


def fmt(v):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    if isinstance(v, float) and math.isinf(v):
        return "∞"
    if v == 0:
        return "0"
    return f"{v:.2e}".replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")


def main(argv):
    if len(argv) < 2 or any("=" not in a for a in argv[1:]):
        sys.exit(__doc__)
    reports = []
    for arg in argv[1:]:
        label, path = arg.split("=", 1)
        try:
            with open(path) as f:
                reports.append((label, json.load(f)))
        except (OSError, json.JSONDecodeError) as e:
            sys.exit(f"cannot read {path}: {e} (write it with `stac certify --json {path}`)")
    first_label, first = reports[0]
    head = ["constant (worst sample)", f"{first_label}: paper", f"{first_label}: sound"] + [f"{l}: tight" for l, _ in reports]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    names = [r["name"] for r in first["tight"]["rows"]]
    for i, name in enumerate(names):
        r0 = first["tight"]["rows"][i]
        cells = [name, fmt(r0.get("paper")), fmt(r0.get("sound"))]
        for _, rep in reports:
            row = next((r for r in rep["tight"]["rows"] if r["name"] == name), None)
            cells.append(fmt(row["tight"]) if row else "—")
        print("| " + " | ".join(cells) + " |")
    orders = ["orders remaining log₁₀(γ/(1 − ρ)), static form", fmt(None), f"{first['tight']['sound_static_orders_remaining']:.1f}"]
    orders += [f"{rep['tight']['static_orders_remaining']:.1f} (sound {rep['tight']['sound_static_orders_remaining']:.1f})" for _, rep in reports]
    print("| " + " | ".join(orders) + " |")
    certified = ["samples certified (static form)", "", ""] + [f"{rep['tight']['static_certified']} / {rep['samples']}" for _, rep in reports]
    print("| " + " | ".join(certified) + " |")
    print()
    head = ["flown loop and observed"] + [l for l, _ in reports]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    local_rows = [
        ("local 1 − ρ in the DRE metric (worst / mean)", lambda L: (1 - L["rho"]["max"], 1 - L["rho"]["mean"])),
        ("local γ, network → next state (worst / mean)", lambda L: (L["gamma"]["max"], L["gamma"]["mean"])),
        ("local one-step noise gain (worst / mean)", lambda L: (L["noise_gain"]["max"], L["noise_gain"]["mean"])),
        ("ρ(whole step: state and history) (worst / mean)", lambda L: (L["loop_spectral_radius"]["max"], L["loop_spectral_radius"]["mean"])),
    ]
    for name, f in local_rows:
        cells = [name]
        for _, rep in reports:
            a, b = f(rep["local"])
            cells.append(f"{fmt(a)} / {fmt(b)}")
        print("| " + " | ".join(cells) + " |")
    cells = ["samples with ρ(whole step) < 1"] + [f"{rep['local']['loop_stable']} / {rep['local']['samples']}" for _, rep in reports]
    print("| " + " | ".join(cells) + " |")
    for name, key in [("observed spread, max over time [m] (mean / max)", "max_spread_m"), ("observed spread, final [m] (mean / max)", "final_spread_m")]:
        cells = [name] + [f"{rep['loop_spread'][key]['mean']:.3f} / {rep['loop_spread'][key]['max']:.3f}" for _, rep in reports]
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv)
