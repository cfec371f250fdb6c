#!/usr/bin/python3
"""Draws reliability diagrams from `robocse eval --calibration --calibration-json` files.

    tools/plot_reliability.py NAME=FILE.json [NAME=FILE.json ...] --out docs/figures/reliability.png

One panel per file: for each of the 15 equal-width probability bins, the
accuracy of the top-1 answers whose probability fell in it (bars) against
the bin's mean probability (the diagonal is perfect calibration), the
served figure (top-1 over every entity) and the filtered one (other known
answers removed); the expected calibration error in the title.
Uses Debian's python3-matplotlib (run with /usr/bin/python3).
"""

from __future__ import annotations

import argparse
import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def panel(ax, name: str, report: dict) -> None:
    for key, label, colour, offset in (("served", "served", "#1f77b4", -0.25),
                                       ("filtered", "filtered", "#ff7f0e", 0.25)):
        part = report if key == "served" else report["filtered"]
        bins = part["bins"]
        width = bins[0]["hi"] - bins[0]["lo"]
        xs = [b["lo"] + width / 2 + offset * width / 2 for b in bins if b["count"] > 0]
        ys = [b["accuracy"] for b in bins if b["count"] > 0]
        ax.bar(xs, ys, width=width / 2, color=colour, alpha=0.8,
               label=f"{label} (ECE {part['ece']:.3f})")
    ax.plot([0, 1], [0, 1], color="black", linewidth=0.8, linestyle="--")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("probability of the top-1 answer")
    ax.set_ylabel("fraction true")
    ax.set_title(f"{name}: T = {report['temperature']:.3g}, {report['queries']} queries", fontsize=9)
    ax.legend(loc="upper left", fontsize=8)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("inputs", nargs="+", help="NAME=FILE.json")
    parser.add_argument("--out", required=True, help="PNG file to write")
    args = parser.parse_args()
    reports = []
    for item in args.inputs:
        name, sep, path = item.partition("=")
        if not sep:
            print(f"plot_reliability: '{item}' is not NAME=FILE.json", file=sys.stderr)
            return 2
        try:
            with open(path) as f:
                reports.append((name, json.load(f)))
        except (OSError, ValueError) as e:
            print(f"plot_reliability: {path}: {e}", file=sys.stderr)
            return 1
    fig, axes = plt.subplots(1, len(reports), figsize=(4.2 * len(reports), 4.2), squeeze=False)
    for ax, (name, report) in zip(axes[0], reports):
        panel(ax, name, report)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"plot_reliability: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
