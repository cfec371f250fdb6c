#!/usr/bin/python3
"""Fleet mode's figures on this machine (docs/fleet.md), in one run:

- query throughput served by 1, 2 and 3 followers (robocse_load against
  each follower at once), with the CPU seconds the followers used, so a
  CPU-bound machine's figure reads per core as well;
- ingest through the replicated log (observe on a fleet node: JetStream
  with 3 replicas, then every node's store) beside direct ingest (a lone
  robocsed's store), same batches, same run;
- --kills N: the trainer killed (-9) N times while 3 writers stream and 2
  clients query; each takeover's time, and at the end every store checked
  to hold every acknowledged observation exactly once.

    /usr/bin/python3 tools/bench/fleet.py                 # ~3 minutes
    /usr/bin/python3 tools/bench/fleet.py --kills 10 --json
"""

import argparse
import importlib.machinery
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "examples", "python"))

from robocse_client import Client, RobocseError  # noqa: E402


def load_cluster():
    path = os.path.join(ROOT, "tools", "cluster")
    loader = importlib.machinery.SourceFileLoader("robocse_cluster", path)
    spec = importlib.util.spec_from_loader("robocse_cluster", loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


cl = load_cluster()


def cpu_seconds(pid):
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def stats(endpoint):
    with Client(endpoint, timeout=5, retries=1) as c:
        return c.stats()


def load(bin_dir, endpoint, seconds, names, mix, clients, batch=1):
    cmd = [os.path.join(bin_dir, "robocse_load"), "--connect", endpoint, "--clients", str(clients), "--seconds",
           str(seconds), "--mix", mix, "--names", names, "--observe-batch", str(batch), "--json"]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def observe_file(endpoint, path, batch=500):
    rows = [line.rstrip("\n").split("\t")[:3] for line in open(path) if line.strip()]
    with Client(endpoint, timeout=30, retries=2, source="bench-base") as c:
        for i in range(0, len(rows), batch):
            c.observe(rows[i:i + batch], batch_id=f"base-{i}")
    return len(rows)


def throughput(a, cluster, names):
    """Queries/s with 1, 2, 3 followers loaded at once."""
    followers = cluster.nodes[1:]
    out = []
    for f in range(1, len(followers) + 1):
        used = followers[:f]
        before = [cpu_seconds(n.proc.pid) for n in used]
        t0 = time.monotonic()
        procs = [load(a.bin, n.endpoint, a.seconds, names, "query=1", a.clients) for n in used]
        results = [json.loads(p.communicate()[0]) for p in procs]
        wall = time.monotonic() - t0
        cpu = sum(cpu_seconds(n.proc.pid) - b for n, b in zip(used, before))
        qps = sum(r["throughput_rps"] for r in results)
        errors = sum(r["errors"] for r in results)
        p99 = max(r["latency_us"]["p99"] for r in results) / 1000
        row = {"followers": f, "queries_per_s": qps, "follower_cpu_s": cpu, "wall_s": wall,
               "cores_used": cpu / wall, "queries_per_core_s": qps / max(cpu / wall, 1e-9), "p99_ms": p99,
               "errors": errors}
        print(f"  {f} follower(s): {qps:,.0f} queries/s, followers used {cpu / wall:.2f} cores "
              f"({row['queries_per_core_s']:,.0f} queries/s per core), p99 {p99:.2f} ms, {errors} errors",
              file=sys.stderr)
        out.append(row)
    return out


def ingest(a, endpoint, names, what):
    p = load(a.bin, endpoint, a.seconds, names, "observe=1", a.writers, a.batch)
    r = json.loads(p.communicate()[0])
    obs = r["throughput_rps"] * a.batch
    p99 = r["latency_us"]["p99"] / 1000
    print(f"  {what}: {obs:,.0f} observations/s ({r['throughput_rps']:,.0f} batches of {a.batch}/s, "
          f"p99 {p99:.2f} ms, {r['errors']} errors)", file=sys.stderr)
    return {"observations_per_s": obs, "batches_per_s": r["throughput_rps"], "p99_ms": p99, "errors": r["errors"]}


def kills(a, cluster):
    """Kills the trainer a.kills times under load; takeover times, and the
    exactly-once check at the end."""
    writers = [cl.Writer(cluster.endpoints, i) for i in range(3)]
    readers = [cl.Reader(cluster.endpoints) for _ in range(2)]
    # The count before: every store settled on the same one (the ingest
    # before may still be applying on the nodes that did not acknowledge).
    stream_last = max(stats(n.endpoint)["fleet"]["stream_last_seq"] for n in cluster.nodes)
    cl.wait_for(lambda: all(stats(n.endpoint)["fleet"]["applied_stream_seq"] >= stream_last for n in cluster.nodes),
                120, "every store at the log's end")
    counts = {stats(n.endpoint)["observations"] for n in cluster.nodes}
    if len(counts) != 1:
        raise RuntimeError(f"the stores disagree before the kills: {sorted(counts)}")
    base = counts.pop()
    for t in writers + readers:
        t.start()
    takeovers = []
    kill_times = []
    for k in range(a.kills):
        time.sleep(2.0)
        trainer = next(n for n in cluster.nodes if n.running() and stats(n.endpoint)["fleet"]["trainer"])
        trainer.kill()
        t0 = time.monotonic()
        while True:
            live = [n for n in cluster.nodes if n.running()]
            if any(stats(n.endpoint)["fleet"]["trainer"] for n in live):
                break
            time.sleep(0.05)
        takeovers.append(time.monotonic() - t0)
        kill_times.append(t0)
        print(f"  kill {k + 1}: {trainer.name} killed, another node trains after {takeovers[-1]:.2f} s",
              file=sys.stderr)
        trainer.start()
    time.sleep(2.0)
    for t in writers + readers:
        t.stop.set()
    for t in writers + readers:
        t.join(60)
    acked = sum(w.acked for w in writers)
    expected = base + acked
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        counts = [stats(n.endpoint)["observations"] for n in cluster.nodes]
        if all(c == expected for c in counts):
            break
        time.sleep(0.2)
    distinct = len(set().union(*(w.triples for w in writers)))
    monotone = all(r.versions == sorted(r.versions) for r in readers)
    out = {"kills": a.kills, "takeover_s": takeovers, "takeover_max_s": max(takeovers),
           "acknowledged": acked, "distinct_acknowledged": distinct, "store_counts": counts, "expected": expected,
           "exactly_once": all(c == expected for c in counts) and distinct == acked,
           "versions_monotone": monotone, "queries_answered": sum(len(r.versions) for r in readers),
           "query_errors": sum(r.errors for r in readers), "longest_gap_s": max(r.longest_gap for r in readers),
           "query_error_codes": [r.error_codes for r in readers],
           "gap_end_after_kill_s": [min((r.gap_end - t for t in kill_times if r.gap_end >= t), default=None)
                                    for r in readers]}
    print(f"  takeover max {out['takeover_max_s']:.2f} s; {acked} observations acknowledged, every store at "
          f"{counts} (expected {expected}): exactly once {out['exactly_once']}; versions monotone {monotone}; "
          f"queries {out['queries_answered']} answered, {out['query_errors']} errors, longest gap "
          f"{out['longest_gap_s']:.2f} s", file=sys.stderr)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bin", default=os.path.join(ROOT, "build", "bin"))
    ap.add_argument("--base", default=os.path.join(ROOT, "..", "shared", "data", "robocse-thor-u", "train.txt"))
    ap.add_argument("--seconds", type=float, default=10, help="seconds of each load")
    ap.add_argument("--clients", type=int, default=4, help="query clients per follower")
    ap.add_argument("--writers", type=int, default=4, help="observe clients")
    ap.add_argument("--batch", type=int, default=100, help="observations per observe batch")
    ap.add_argument("--kills", type=int, default=3, help="trainer kills (0: none)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    args = ["--dim", "200", "--publish-every-seconds", "0.5"]
    report = {"base": a.base, "seconds": a.seconds, "cores": os.cpu_count()}

    print("fleet: 3 NATS servers (JetStream, 3 replicas), a trainer and 3 followers on loopback", file=sys.stderr)
    cluster = cl.Cluster(a.bin, nodes=4, servers=3, extra=args).start()
    try:
        n = observe_file(cluster.nodes[0].endpoint, a.base)
        cl.wait_for(lambda: all(stats(x.endpoint)["observations"] == n and stats(x.endpoint)["version"]
                                for x in cluster.nodes), 600, "the base graph served everywhere")
        cl.wait_for(lambda: stats(cluster.nodes[0].endpoint)["training"]["caught_up"], 600, "the trainer idle")
        time.sleep(2)
        print(f"query throughput ({a.clients} clients per follower, k = 10):", file=sys.stderr)
        report["throughput"] = throughput(a, cluster, a.base)
        print(f"ingest ({a.writers} clients, batches of {a.batch}):", file=sys.stderr)
        report["ingest_fleet"] = ingest(a, cluster.nodes[1].endpoint, a.base, "through the replicated log")
        if a.kills:
            print(f"trainer killed {a.kills} times under load:", file=sys.stderr)
            report["kills"] = kills(a, cluster)
    finally:
        cluster.stop()
    # Direct ingest: one robocsed, no NATS, the same load.
    with tempfile.TemporaryDirectory(prefix="robocse-lone-") as folder:
        endpoint = f"tcp://127.0.0.1:{cl.free_port()}"
        with open(os.path.join(folder, "robocsed.log"), "ab") as log:
            proc = subprocess.Popen([os.path.join(a.bin, "robocsed"), "--db", os.path.join(folder, "db"), "--bind",
                                     endpoint, *args], stdout=subprocess.PIPE, stderr=log)
            proc.stdout.readline()
            try:
                report["ingest_direct"] = ingest(a, endpoint, a.base, "direct (one robocsed, no NATS)")
            finally:
                proc.terminate()
                proc.wait(60)
                proc.stdout.close()
    f, d = report["ingest_fleet"]["observations_per_s"], report["ingest_direct"]["observations_per_s"]
    report["ingest_fleet_vs_direct"] = f / d if d else 0
    print(f"  through the replicated log / direct = {report['ingest_fleet_vs_direct']:.2f}", file=sys.stderr)
    if a.json:
        print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
