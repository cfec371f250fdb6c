#!/usr/bin/python3
"""Plots bench_soak's soak.json: resident memory and the store's size on
disk, query p50/p99, ack-to-served lag p50/p99 and the ingest rate against
the observations streamed.

    /usr/bin/python3 tools/plot_soak.py OUT/soak.json docs/figures/soak.png [--title TITLE]
"""

import argparse
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def daemon_flags(command):
    """The daemon's command line without its folders: the binary's name and
    the flags that set what was measured (not --db and --bind)."""
    words = command.split()
    if not words:
        return ""
    out = [os.path.basename(words[0])]
    skip = False
    for w in words[1:]:
        if skip:
            skip = False
        elif w in ("--db", "--bind"):
            skip = True
        elif not w.startswith(("--db=", "--bind=")):
            out.append(w)
    return " ".join(out)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("soak")
    p.add_argument("png")
    p.add_argument("--title", default="")
    a = p.parse_args()
    with open(a.soak) as f:
        r = json.load(f)
    rows = r["rows"]
    x = [row["observations"] / 1e6 for row in rows]
    mib = 1 << 20

    fig, ax = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    m = ax[0][0]
    m.plot(x, [row["rss_bytes"] / mib for row in rows], "o-", label="daemon RSS")
    m.plot(x, [row["model_bytes"] / mib for row in rows], "s--", label="retained snapshots (of RSS)")
    m.plot(x, [row["store_dir_bytes"] / mib for row in rows], "^-", label="store folder on disk")
    m.set_ylabel("MiB")
    m.set_title("memory and disk")
    m.legend(fontsize=8)

    q = ax[0][1]
    q.plot(x, [row["query_p50_ms"] for row in rows], "o-", label="p50")
    q.plot(x, [row["query_p99_ms"] for row in rows], "s-", label="p99")
    q.set_ylabel("ms")
    q.set_title("query latency")
    q.legend(fontsize=8)

    lag = ax[1][0]
    lag.plot(x, [row["lag_p50_s"] for row in rows], "o-", label="p50")
    lag.plot(x, [row["lag_p99_s"] for row in rows], "s-", label="p99")
    lag.set_ylabel("s")
    lag.set_title("ack -> served lag")
    lag.set_xlabel("observations streamed (millions)")
    lag.legend(fontsize=8)

    ing = ax[1][1]
    ing.plot(x, [row["ingest_per_s"] / 1000 for row in rows], "o-", label="ingest (k obs/s)")
    ing.plot(x, [row["entities"] / 1000 for row in rows], "s--", label="entities (k)")
    ing.set_title("ingest rate and vocabulary")
    ing.set_xlabel("observations streamed (millions)")
    ing.legend(fontsize=8)

    fig.suptitle(a.title or "bench_soak: " + daemon_flags(r.get("command", "")))
    fig.tight_layout()
    fig.savefig(a.png, dpi=110)


if __name__ == "__main__":
    main()
