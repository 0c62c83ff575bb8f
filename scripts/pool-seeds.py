#!/usr/bin/env python3
"""Pools `stac eval` metrics over seeds: `scripts/pool-seeds.py METRICS.json [...]`.

Controllers named `<policy>-seed<k>` are grouped by `<policy>`; for each group it prints
the pooled final position error (mean of every episode, 95 % normal interval from the
pooled per-episode spread), crashes and collisions with Wilson intervals, and the return
per seed. Every seed must have flown the same number of episodes. The interval treats
the seeds' episodes as one sample: it does not carry the spread between seeds (three
seeds cannot estimate it), so read the per-seed returns beside it.
"""
import json
import math
import re
import sys
from collections import OrderedDict


def wilson(k, n, z=1.959964):
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def main(paths):
    if not paths:
        sys.exit(__doc__)
    for path in paths:
        with open(path) as f:
            d = json.load(f)
        groups = OrderedDict()
        for m in d["metrics"]:
            name = re.sub(r"-seed\d+$", "", m["controller"])
            groups.setdefault(name, []).append(m)
        print(f"{path}: {d['scenario']}, starts {d.get('starts', 'eval')}, seed {d['seed']}, {d['episodes']} episodes per controller")
        print(f"{'policy':28} {'N':>5} {'final error [m]':>26} {'crashes':>16} {'collisions':>16}  returns")
        for name, ms in groups.items():
            ns = [m["episodes"] for m in ms]
            if len(set(ns)) != 1:
                sys.exit(f"{name}: seeds flew different episode counts {ns}")
            n = sum(ns)
            mean = sum(m["final_pos_err_mean_m"] * m["episodes"] for m in ms) / n
            # Sum of squares from each seed's mean and (sample) standard deviation.
            ss = sum((m["episodes"] - 1) * m["final_pos_err_std_m"] ** 2 + m["episodes"] * m["final_pos_err_mean_m"] ** 2 for m in ms)
            sd = math.sqrt(max(0.0, (ss - n * mean * mean) / (n - 1)))
            h = 1.959964 * sd / math.sqrt(n)
            cr = sum(m["crashes"] for m in ms)
            co = sum(m["collisions"] for m in ms)
            lo1, hi1 = wilson(cr, n)
            lo2, hi2 = wilson(co, n)
            rets = ", ".join(f"{m['return_mean']:.0f}" for m in ms)
            print(f"{name:28} {n:>5} {mean:>8.4f} [{mean - h:.4f}, {mean + h:.4f}] {cr:>4} [{100 * lo1:.1f}, {100 * hi1:.1f} %] {co:>4} [{100 * lo2:.1f}, {100 * hi2:.1f} %]  {rets}")


if __name__ == "__main__":
    main(sys.argv[1:])
