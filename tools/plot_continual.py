#!/usr/bin/python3
"""Figures of a `robocse experiment continual` result (continual.json).

    /usr/bin/python3 tools/plot_continual.py OUT/continual.json docs/figures/continual-thor-u \
        --title "robocse-thor-u"

writes PREFIX-matrix.png (the MRR accuracy matrices, mean over repeats),
PREFIX-seen.png (mean MRR over the sessions seen so far, after each session)
and PREFIX-compute.png (SGD updates against final ACC).
"""
import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

ORDER = ["replay", "finetune", "retrain"]
COLOURS = {"replay": "tab:blue", "finetune": "tab:red", "retrain": "tab:green"}


def mean_matrix(repeats, method, key):
    """The lower-triangular matrix averaged over repeats (NaN above the diagonal)."""
    n = len(repeats[0]["methods"][method][key])
    out = np.full((n, n), np.nan)
    for i in range(n):
        for j in range(i + 1):
            out[i, j] = np.mean([r["methods"][method][key][i][j] for r in repeats])
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("json")
    p.add_argument("prefix")
    p.add_argument("--title", default="")
    a = p.parse_args()
    with open(a.json) as f:
        res = json.load(f)
    repeats = res["repeats"]
    methods = [m for m in ORDER if m in repeats[0]["methods"]]
    os.makedirs(os.path.dirname(a.prefix) or ".", exist_ok=True)
    title = a.title or res.get("data", "")
    nrep = len(repeats)
    suffix = f" (mean of {nrep} runs)" if nrep > 1 else ""

    # Accuracy matrices.
    fig, axes = plt.subplots(1, len(methods), figsize=(4 * len(methods), 3.6), squeeze=False)
    mats = {m: mean_matrix(repeats, m, "mrr") for m in methods}
    vmax = max(np.nanmax(x) for x in mats.values())
    for ax, m in zip(axes[0], methods):
        x = mats[m]
        im = ax.imshow(x, vmin=0, vmax=vmax, cmap="viridis")
        n = x.shape[0]
        for i in range(n):
            for j in range(i + 1):
                ax.text(j, i, f"{x[i, j]:.2f}", ha="center", va="center", fontsize=8,
                        color="white" if x[i, j] < 0.6 * vmax else "black")
        ax.set_xticks(range(n), [str(k + 1) for k in range(n)])
        ax.set_yticks(range(n), [str(k + 1) for k in range(n)])
        ax.set_xlabel("test of session j")
        ax.set_ylabel("after session i")
        s = res["summary"][m]
        ax.set_title(f"{m}: ACC {s['acc_mrr']['mean']:.3f}, BWT {s['bwt_mrr']['mean']:+.3f}", fontsize=10)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="filtered MRR")
    fig.suptitle(f"{title}: MRR accuracy matrix{suffix}", fontsize=11)
    fig.savefig(a.prefix + "-matrix.png", dpi=110, bbox_inches="tight")
    plt.close(fig)

    # Mean MRR over the sessions seen so far.
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for m in methods:
        x = mats[m]
        n = x.shape[0]
        seen = [np.nanmean(x[i, : i + 1]) for i in range(n)]
        ax.plot(range(1, n + 1), seen, marker="o", label=m, color=COLOURS.get(m))
        first = [x[i, 0] for i in range(n)]
        ax.plot(range(1, n + 1), first, ls="--", lw=1, color=COLOURS.get(m), alpha=0.7,
                label=f"{m}: session-1 test")
    ax.set_xlabel("after session")
    ax.set_ylabel("filtered MRR")
    ax.set_xticks(range(1, n + 1))
    ax.set_title(f"{title}: mean MRR on the tests seen so far{suffix}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(a.prefix + "-seen.png", dpi=110, bbox_inches="tight")
    plt.close(fig)

    # Compute against final ACC.
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for m in methods:
        s = res["summary"][m]
        ax.bar(m, s["updates"]["mean"] / 1e6, color=COLOURS.get(m))
        ax.text(m, s["updates"]["mean"] / 1e6, f"ACC {s['acc_mrr']['mean']:.3f}\n"
                f"{s['train_seconds']['mean']:.1f} s", ha="center", va="bottom", fontsize=8)
    ax.set_ylabel("SGD updates, all sessions (millions)")
    ax.set_title(f"{title}: compute{suffix}", fontsize=10)
    ax.margins(y=0.2)
    fig.savefig(a.prefix + "-compute.png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    print("wrote", a.prefix + "-{matrix,seen,compute}.png")


if __name__ == "__main__":
    main()
