"""Robust rows of two ``camnet bench outliers`` runs on the same draws, trial by trial:

    python benchmarks/results/outliers/bp/paired.py before/trials.csv after/trials.csv

Per case: mean W_al (trials with W_al > 1) of each run, the mean paired difference after -
before with its standard error, the oracle's mean W_al, the outlier recall (all outliers)
and the median time per trial of each run.
"""

import csv
import sys

import numpy as np


def load(path):
    rows = {}
    for r in csv.DictReader(open(path)):
        key = (r["topology"], r["noise"], float(r["p"]), int(r["trial"]), r["method"])
        rows[key] = r
    return rows


def recall(rows, keys):
    total = sum(int(rows[k]["outliers"]) for k in keys)
    found = sum(int(rows[k]["found"] or 0) for k in keys)
    return found / total if total else float("nan")


def main(path_a, path_b):
    a, b = load(path_a), load(path_b)
    topo_order = ["grid", "triangular", "rgg"]
    cases = sorted({k[:3] for k in a}, key=lambda k: (topo_order.index(k[0]), k[1], k[2]))
    print("case | before | after | paired | oracle | recall before / after | time ms")
    for case in cases:
        keys = [k for k in a if k[:3] == case and k[4] == "robust"]
        wa = np.array([float(a[k]["W_al"]) for k in keys])
        wb = np.array([float(b[k]["W_al"]) for k in keys])
        d = wb - wa
        se = d.std(ddof=1) / np.sqrt(d.size)
        oracle = np.mean([float(a[k[:4] + ("oracle",)]["W_al"]) for k in keys])
        ta = np.median([float(a[k]["time_s"]) for k in keys]) * 1e3
        tb = np.median([float(b[k]["time_s"]) for k in keys]) * 1e3
        print(
            f"{case[0]} {case[1]} {case[2]:g} | {wa.mean():.3f} ({(wa > 1).sum()}) | "
            f"{wb.mean():.3f} ({(wb > 1).sum()}) | {d.mean():+.3f} +- {se:.3f} | {oracle:.3f} | "
            f"{recall(a, keys):.2f} / {recall(b, keys):.2f} | {ta:.1f} / {tb:.1f}"
        )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
