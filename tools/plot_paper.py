#!/usr/bin/python3
"""Draws the figures of `robocse experiment` results in the RoboCSE paper's style.

    tools/plot_paper.py OUT/results.json [...] --out docs/figures

For each results.json (named after its folder, e.g. tg-thor-icra2019.png):
  triple-generalization       bars per relation and query side, one per method,
                              with error bars (sample std over folds): Hits@5* above, MRR* below;
  environment-generalization  trend lines of Hits@5* and MRR* against training rooms per
                              type, robocse (solid) and frequency (dashed) per query side,
                              with the spread over folds as error bars;
  memory                      measured bytes against (|E|+|R|) x d x 8 and x 4, log-log.
Uses Debian's python3-matplotlib (run with /usr/bin/python3).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

METHODS = [("robocse", "RoboCSE (ANALOGY)", "#1f77b4"),
           ("frequency", "frequency count", "#ff7f0e"),
           ("type_chance", "type-specific chance (DL bound)", "#2ca02c"),
           ("random", "random", "#7f7f7f")]
METRICS = [("hits5", "Hits@5*"), ("mrr", "MRR*")]
SIDES = [("head", "(?,r,t)"), ("relation", "(h,?,t)"), ("tail", "(h,r,?)")]


def bars(ax, groups: list, key: str) -> None:
    width = 0.8 / len(METHODS)
    for k, (m, name, color) in enumerate(METHODS):
        xs = [i + (k - (len(METHODS) - 1) / 2) * width for i in range(len(groups))]
        ys = [g["methods"][m][key]["mean"] for g in groups]
        es = [g["methods"][m][key]["std"] for g in groups]
        ax.bar(xs, ys, width, yerr=es, capsize=2, label=name, color=color, error_kw={"elinewidth": 0.8})
    ax.set_ylim(0, 1.05)
    ax.grid(axis="y", alpha=0.3)


def triple_generalization_by_side(j: dict, out: Path) -> None:
    """Many relations: one row per metric and query side, bars per relation."""
    relations = [r for r in j["relations"]] + ["all"]
    fig, axes = plt.subplots(6, 1, figsize=(max(10, 0.75 * len(relations) + 2), 15))
    nfolds = len(j["folds"])
    row = 0
    for key, title in METRICS:
        for side, side_name in SIDES:
            by_rel = {g["relation"]: g for g in j["groups"] if g["side"] == side}
            groups = [by_rel[r] for r in relations if r in by_rel]
            ax = axes[row]
            bars(ax, groups, key)
            ax.set_ylabel(f"{title}\n{side_name}")
            ax.set_xticks(range(len(groups)))
            ax.set_xticklabels([g["relation"] for g in groups], fontsize=8)
            row += 1
    axes[0].set_title(f"Triple generalization on {j['data']['name']} (mean ± std over {nfolds} "
                      f"fold{'s' if nfolds != 1 else ''})", fontsize=10)
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=8, ncol=4, loc="upper center")
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(out, dpi=110)
    plt.close(fig)


def triple_generalization(j: dict, out: Path) -> None:
    groups = j["groups"]
    if len(groups) > 15:
        triple_generalization_by_side(j, out)
        return
    labels = [f"{g['relation']}\n{g['side_name']}" for g in groups]
    fig, axes = plt.subplots(2, 1, figsize=(max(8, 0.9 * len(groups) + 2), 7), sharex=True)
    width = 0.8 / len(METHODS)
    for ax, (key, title) in zip(axes, METRICS):
        for k, (m, name, color) in enumerate(METHODS):
            xs = [i + (k - (len(METHODS) - 1) / 2) * width for i in range(len(groups))]
            ys = [g["methods"][m][key]["mean"] for g in groups]
            es = [g["methods"][m][key]["std"] for g in groups]
            ax.bar(xs, ys, width, yerr=es, capsize=2, label=name, color=color,
                   error_kw={"elinewidth": 0.8})
        ax.set_ylabel(title)
        ax.set_ylim(0, 1.05)
        ax.grid(axis="y", alpha=0.3)
        nfolds = len(j["folds"])
        ax.set_title(f"{title}, triple generalization on {j['data']['name']} "
                     f"(mean ± std over {nfolds} fold{'s' if nfolds != 1 else ''})", fontsize=10)
    axes[-1].set_xticks(range(len(groups)))
    axes[-1].set_xticklabels(labels, fontsize=8)
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, fontsize=8, ncol=4, loc="upper center")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(out, dpi=120)
    plt.close(fig)


def selection(j: dict, out: Path) -> None:
    """Validation score of every setting tried per fold (--grid); the kept one hatched."""
    folds = j["selection"]
    names = [s["setting"] for s in folds[0]["settings"]]
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(folds) * len(names) / 2 + 2), 3.2))
    width = 0.8 / len(names)
    cmap = plt.get_cmap("tab10")
    for k, name in enumerate(names):
        xs = [i + (k - (len(names) - 1) / 2) * width for i in range(len(folds))]
        ys = [f["settings"][k]["score"] for f in folds]
        bars_ = ax.bar(xs, ys, width, label=name, color=cmap(k % 10))
        for f, b in zip(folds, bars_):
            if f["chosen"] == k:
                b.set_hatch("//")
                b.set_edgecolor("black")
    lo = min(s["score"] for f in folds for s in f["settings"])
    hi = max(s["score"] for f in folds for s in f["settings"])
    ax.set_ylim(max(0.0, lo - 0.05), min(1.0, hi + 0.03))
    ax.set_xticks(range(len(folds)))
    ax.set_xticklabels([f"fold {f['fold']}" for f in folds])
    ax.set_ylabel("validation score\n(mean MRR* of 3 sides)")
    ax.set_title(f"Settings selected on validation triples, {j['data']['name']} (hatched: kept)",
                 fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, ncol=min(3, len(names)))
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def environment_generalization(j: dict, out: Path) -> None:
    trend = j["trend"]
    rooms = [p["rooms"] for p in trend]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    colors = {"head": "#d62728", "relation": "#2ca02c", "tail": "#1f77b4"}
    for ax, (key, title) in zip(axes, METRICS):
        for side, side_name in SIDES:
            for m, style in (("robocse", "-"), ("frequency", "--")):
                ys = [p["sides"][side]["macro"][m][key]["mean"] for p in trend]
                es = [p["sides"][side]["macro"][m][key]["std"] for p in trend]
                ax.errorbar(rooms, ys, yerr=es, linestyle=style, marker="o" if m == "robocse" else "s",
                            markersize=3, capsize=2, color=colors[side],
                            label=f"{'RoboCSE' if m == 'robocse' else 'frequency'} {side_name}")
        ax.set_xscale("log")
        ax.set_xticks(rooms)
        ax.set_xticklabels([str(r) for r in rooms])
        ax.set_xlabel("training rooms per room type")
        ax.set_ylabel(title)
        ax.set_ylim(0, 1.05)
        ax.grid(alpha=0.3)
        ax.set_title(f"{title}, environment generalization ({j['data']['name']})", fontsize=10)
    axes[1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def memory(j: dict, out: Path) -> None:
    rows = j["rows"]
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    dims = sorted({r["dim"] for r in rows})
    for k, dim in enumerate(dims):
        color = f"C{k}"
        rs = sorted((r for r in rows if r["dim"] == dim), key=lambda r: r["entities"])
        n = [r["entities"] + r["relations"] for r in rs]
        ax.plot(n, [r["paper_formula_bytes"] for r in rs], ":", color=color, alpha=0.6)
        ax.plot(n, [r["float32_formula_bytes"] for r in rs], "--", color=color, alpha=0.6,
                label=f"(|E|+|R|)·{dim}·4")
        ax.plot(n, [max(r["model_heap_bytes"], 1) for r in rs], "os^v"[k % 4], color=color,
                label=f"measured heap, d={dim}")
    ax.plot([], [], ":", color="gray", label="paper: (|E|+|R|)·d·8 (dotted, per d)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("|E| + |R|")
    ax.set_ylabel("bytes")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    ax.set_title(f"Model memory, measured ({j['data']['name']} and synthetic sizes)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", help="results.json files written by robocse experiment")
    ap.add_argument("--out", required=True, help="folder for the PNG files")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    draw = {"triple-generalization": triple_generalization,
            "environment-generalization": environment_generalization,
            "memory": memory}
    for path in map(Path, args.results):
        with open(path) as f:
            j = json.load(f)
        kind = j.get("experiment")
        if kind not in draw:
            print(f"plot_paper: {path}: not a paper experiment ({kind}); skipped", file=sys.stderr)
            continue
        png = out / f"{path.parent.name}.png"
        draw[kind](j, png)
        print(f"plot_paper: wrote {png}")
        if kind == "triple-generalization" and len(j.get("selection", [])) > 1:
            png = out / f"{path.parent.name}-selection.png"
            selection(j, png)
            print(f"plot_paper: wrote {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
