#!/usr/bin/env python3
"""Frame-blind references for the PRM's alignment (`pthink report`'s inside % / Spearman /
mean error), on the expert paths of a split written by `pthink sim generate`:

  clock       knows the path's length T: k_hat = round(t / (T - 1), tenths) x L, as a perfect
              numeric PRM's "40 %" text would read;
  step index  knows only the step t and the split's mean path length: k_hat = min(t / (mean T
              - 1), 1) x L (no frame, no path length).

Decision points every 3 actions, k_true interpolated inside the sub-instruction being carried
out, as `pthink_sim::instruction::true_progress` does.

  pthink sim generate --split val_seen --out /tmp/vs --episodes 200
  python3 scripts/progress_baselines.py /tmp/vs/val_seen/val_seen_gt.json.gz
"""
import gzip
import json
import sys


def ranks(x):
    order = sorted(range(len(x)), key=lambda i: x[i])
    r = [0.0] * len(x)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and x[order[j + 1]] == x[order[i]]:
            j += 1
        for k in range(i, j + 1):
            r[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return r


def pearson(a, b):
    n = len(a)
    ma, mb = sum(a) / n, sum(b) / n
    c = sum((x - ma) * (y - mb) for x, y in zip(a, b))
    va = sum((x - ma) ** 2 for x in a)
    vb = sum((y - mb) ** 2 for y in b)
    return c / (va * vb) ** 0.5


def score(gt, k_hat, chunk=3):
    inside = n = 0
    err = 0.0
    kh, kt = [], []
    for v in gt.values():
        subs = v["sub_instructions"]
        big_t = len(v["actions"])
        length = subs[-1]["tokens"][1]
        for t in range(0, big_t, chunk):
            s = next((s for s in subs if s["steps"][0] <= t < s["steps"][1]), subs[-1])
            (a, b), (ta, tb) = s["steps"], s["tokens"]
            k_true = ta + (tb - ta) * min((t - a) / max(b - a, 1), 1.0)
            k = k_hat(t, big_t, length)
            inside += ta <= k <= tb
            err += abs(k - k_true)
            kh.append(k)
            kt.append(k_true)
            n += 1
    return 100 * inside / n, pearson(ranks(kh), ranks(kt)), err / n, n


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    with gzip.open(sys.argv[1]) as f:
        gt = json.load(f)
    mean_t = sum(len(v["actions"]) for v in gt.values()) / len(gt)
    rows = {
        "clock (knows T)": lambda t, T, L: round(round(10 * t / max(T - 1, 1)) / 10 * L),
        f"step index (mean T {mean_t:.1f})": lambda t, T, L: round(min(t / (mean_t - 1), 1) * L),
    }
    print(f"{len(gt)} episodes")
    for name, f in rows.items():
        inside, rho, err, n = score(gt, f)
        print(f"{name}: inside {inside:.1f}%  Spearman {rho:.3f}  mean error {err:.2f} tokens ({n} points)")


if __name__ == "__main__":
    main()
