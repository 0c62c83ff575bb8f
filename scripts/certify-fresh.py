#!/usr/bin/env python3
"""Set a certificate against a fresh, larger sample (issue 25).

    scripts/certify-fresh.py DEFAULT.json FRESH.json

Both are `stac certify --json` reports of the same checkpoint and preset, the second with
another `--seed` and more `--samples` (the same `--steps` and `--snapshots`, so a run means
the same thing). For every sampled verdict it prints what the first report claims (HOLDS or
FAILS, and the 95 % bound ε on a fresh run's failure probability) and what the fresh sample
measured (failing runs, their fraction, its own bound). A HOLDS is contradicted when the
fresh sample's failing fraction lies above ε with a one-sided 95 % lower confidence bound
(Clopper–Pearson) above ε, i.e. more failures than a rate of ε makes plausible. Exits 1 if
any HOLDS is contradicted.
"""
import json
import math
import sys


def binom_cdf(k, n, p):
    if k >= n or p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 0.0
    return sum(math.comb(n, i) * p**i * (1 - p) ** (n - i) for i in range(k + 1))


def lower_bound(k, n, confidence=0.95):
    """One-sided Clopper-Pearson lower bound: the p with P(X >= k | p) = 1 - confidence."""
    if k == 0:
        return 0.0
    lo, hi = 0.0, k / n
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if 1.0 - binom_cdf(k - 1, n, mid) < 1.0 - confidence:
            lo = mid
        else:
            hi = mid
    return lo


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    a, b = (json.load(open(p)) for p in sys.argv[1:])
    fresh = {v["name"]: v for v in b["verdicts"]}
    contradicted = 0
    print(f"| verdict | first: verdict, runs failing, ε | fresh: runs failing, fraction, lower bound | |")
    print("| --- | --- | --- | --- |")
    for v in a["verdicts"]:
        r = v.get("runs")
        w = fresh.get(v["name"])
        if r is None or w is None or w.get("runs") is None:
            continue
        f = w["runs"]
        frac = f["failing"] / f["runs"] if f["runs"] else float("nan")
        lb = lower_bound(f["failing"], f["runs"]) if f["runs"] else 0.0
        bad = v["holds"] and lb > r["rate_upper"]
        contradicted += bad
        mark = "**contradicted**" if bad else ("consistent" if v["holds"] else "")
        print(
            f"| {v['name']} | {'HOLDS' if v['holds'] else 'FAILS'}, {r['failing']}/{r['runs']}, ≤ {100 * r['rate_upper']:.1f} % "
            f"| {f['failing']}/{f['runs']}, {100 * frac:.1f} %, ≥ {100 * lb:.1f} % | {mark} |"
        )
    sys.exit(1 if contradicted else 0)


if __name__ == "__main__":
    main()
