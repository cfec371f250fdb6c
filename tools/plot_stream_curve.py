#!/usr/bin/python3
"""Plots bench_stream_curve's curve.json: the served model's test MRR
against wall time and against SGD updates, beside the reference MRR and
0.95 of it.

    /usr/bin/python3 tools/plot_stream_curve.py OUT/curve.json docs/figures/stream-curve-wn18rr.png \
        [--title TITLE] [--reference-label LABEL]
"""

import argparse
import json

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("curve")
    p.add_argument("png")
    p.add_argument("--title", default="")
    p.add_argument("--reference-label", default="offline recipe, same dimension")
    a = p.parse_args()
    with open(a.curve) as f:
        r = json.load(f)
    pts = r["curve"]
    minutes = [x["seconds"] / 60 for x in pts]
    updates = [x["sgd_updates"] / 1e6 for x in pts]
    mrr = [x["mrr"] for x in pts]
    ref = r.get("reference_mrr", 0)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, xs, label in ((axes[0], minutes, "minutes since the first observe"),
                          (axes[1], updates, "SGD updates (millions)")):
        ax.plot(xs, mrr, marker="o", ms=3, label="served model (robocsed defaults)")
        if ref > 0:
            ax.axhline(ref, color="gray", ls="--", label=f"{a.reference_label} ({ref:.4f})")
            ax.axhline(0.95 * ref, color="gray", ls=":", label=f"0.95 x reference ({0.95 * ref:.4f})")
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("filtered test MRR")
    axes[0].legend(loc="lower right", fontsize=8)
    if a.title:
        fig.suptitle(a.title)
    fig.tight_layout()
    fig.savefig(a.png, dpi=120)


if __name__ == "__main__":
    main()
