#!/usr/bin/python3
"""robocsed's Prometheus endpoint (--metrics-bind) against real requests:
the exposition passes `promtool check metrics`, its counters move as the
requests did, and a real Prometheus server scrapes it and answers a query.

    /usr/bin/python3 tests/python/metrics_test.py BIN_DIR SOURCE_DIR

Exits 77 (ctest's SKIP_RETURN_CODE) when promtool or prometheus is not
installed (Debian's package prometheus; tools/setup installs it).
"""

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import unittest
import urllib.parse
import urllib.request

import zmq

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.join(SOURCE_DIR, "examples", "python"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from daemon import Daemon, wait_for, wait_model  # noqa: E402
from robocse_client import Client, RobocseError  # noqa: E402

PROMTOOL = shutil.which("promtool")
PROMETHEUS = shutil.which("prometheus")
SKIP = 77

SAMPLE = re.compile(r'^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{(.*)\})? (\S+)$')
LABEL = re.compile(r'([a-zA-Z_][a-zA-Z0-9_]*)="((?:[^"\\]|\\.)*)"')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scrape(url: str) -> str:
    with urllib.request.urlopen(url, timeout=5) as r:
        return r.read().decode()


def parse(text: str) -> dict:
    """{(name, frozenset(labels)): value} of every sample in an exposition."""
    samples = {}
    for line in text.splitlines():
        if not line or line.startswith("#"):
            continue
        m = SAMPLE.match(line)
        assert m, f"not a sample line: {line!r}"
        labels = frozenset(LABEL.findall(m.group(3) or ""))
        samples[(m.group(1), labels)] = float(m.group(4))
    return samples


def value(samples: dict, name: str, **labels) -> float:
    return samples.get((name, frozenset(labels.items())), 0.0)


def garbage_request(endpoint: str) -> dict:
    """A frame that is not one msgpack map; returns the decoded error reply."""
    import msgpack
    ctx = zmq.Context()
    try:
        s = ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVTIMEO, 5000)
        s.connect(endpoint)
        s.send(b"\x01 not a request")
        return msgpack.unpackb(s.recv())
    finally:
        ctx.destroy()


class MetricsEndpoint(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.daemon = Daemon(BIN_DIR, "--metrics-bind", "127.0.0.1:0").start()
        cls.client = Client(cls.daemon.endpoint, timeout=5)

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        cls.daemon.kill()
        cls.daemon.tmp.cleanup()

    def test_1_exposition_is_valid_and_counters_move_with_the_requests(self):
        self.assertTrue(self.daemon.metrics_url.startswith("http://127.0.0.1:"), self.daemon.metrics_url)
        self.client.observe([("mug", "atLocation", "kitchen"), ("plate", "atLocation", "kitchen")])
        self.assertIsNotNone(wait_model(self.client), "no model was published")
        before = parse(scrape(self.daemon.metrics_url))

        self.client.observe([("mug", "hasMaterial", "ceramic"), ("towel", "atLocation", "bathroom"),
                             ("towel", "hasMaterial", "fabric")])
        self.assertTrue(self.client.query(h="mug", r="atLocation", k=2).results)
        with self.assertRaises(RobocseError) as e:
            self.client.query(h="unicorn", r="atLocation", k=2)
        self.assertEqual(e.exception.code, "unknown_entity")
        reply = garbage_request(self.daemon.endpoint)
        self.assertEqual(reply["error"]["code"], "bad_request")

        text = scrape(self.daemon.metrics_url)
        with tempfile.NamedTemporaryFile("w", suffix=".prom") as f:
            f.write(text)
            f.flush()
            with open(f.name) as stdin:
                check = subprocess.run([PROMTOOL, "check", "metrics"], stdin=stdin, capture_output=True, text=True,
                                       timeout=30)
        self.assertEqual(check.returncode, 0, check.stdout + check.stderr)
        self.assertEqual((check.stdout + check.stderr).strip(), "", "promtool reported lint problems")
        after = parse(text)

        def delta(name, **labels):
            return value(after, name, **labels) - value(before, name, **labels)

        self.assertEqual(delta("robocse_requests_total", op="observe"), 1)
        self.assertEqual(delta("robocse_requests_total", op="query"), 2)
        self.assertEqual(delta("robocse_requests_total", op="undecoded"), 1)
        self.assertEqual(delta("robocse_request_errors_total", op="query", code="unknown_entity"), 1)
        self.assertEqual(delta("robocse_request_errors_total", op="undecoded", code="bad_request"), 1)
        self.assertEqual(delta("robocse_request_errors_total", op="observe", code="unknown_entity"), 0)
        self.assertEqual(delta("robocse_request_duration_seconds_count", op="query"), 2)
        self.assertGreater(delta("robocse_request_duration_seconds_sum", op="query"), 0)
        self.assertEqual(delta("robocse_observations_ingested_total"), 3)
        self.assertEqual(value(after, "robocse_store_observations"), 5)
        self.assertEqual(value(after, "robocse_store_entities"), 7)
        self.assertEqual(delta("robocse_observe_batches_total"), 1)
        self.assertGreater(value(after, "robocse_store_disk_bytes"), 0)
        self.assertGreaterEqual(value(after, "robocse_snapshot_version"), 1)
        self.assertGreaterEqual(value(after, "robocse_snapshot_publishes_total"), 1)
        self.assertEqual(value(after, "robocse_snapshot_persist_failures_total"), 0)
        self.assertGreater(value(after, "robocse_training_updates_total"), 0)
        self.assertEqual(value(after, "robocse_training_running"), 1)
        self.assertEqual(value(after, "robocse_build_info", protocol="1", server="robocsed 0.1.0"), 1)

        # Each histogram's buckets are cumulative and end at its count.
        for op in ("observe", "query", "undecoded"):
            buckets = sorted((float(dict(labels)["le"]), v) for (name, labels), v in after.items()
                             if name == "robocse_request_duration_seconds_bucket" and dict(labels)["op"] == op)
            self.assertEqual(len(buckets), 23)
            counts = [v for _, v in buckets]
            self.assertEqual(counts, sorted(counts))
            self.assertEqual(counts[-1], value(after, "robocse_request_duration_seconds_count", op=op))

        # The stats op reports the same request counts.
        ops = self.client.stats()["ops"]
        self.assertEqual(ops["query"]["requests"], value(after, "robocse_requests_total", op="query"))
        self.assertEqual(ops["query"]["errors"],
                         sum(v for (name, labels), v in after.items()
                             if name == "robocse_request_errors_total" and dict(labels)["op"] == "query"))

        # Every counter only grows.
        later = parse(scrape(self.daemon.metrics_url))
        for (name, labels), v in after.items():
            if name.endswith("_total"):
                self.assertGreaterEqual(later.get((name, labels), 0.0), v, name)

    def test_3_training_counters_keep_growing_across_a_restore(self):
        # A restore replaces the trainer; the counters still add up over the daemon's life.
        before = parse(scrape(self.daemon.metrics_url))
        self.assertGreater(value(before, "robocse_training_steps_total"), 0)
        _, data = self.client.export()
        restored = self.client.restore(data)
        after = parse(scrape(self.daemon.metrics_url))
        for name in ("robocse_training_steps_total", "robocse_training_updates_total",
                     "robocse_training_publishes_total", "robocse_training_step_seconds_total"):
            self.assertGreaterEqual(value(after, name), value(before, name), name)
        self.assertGreaterEqual(value(after, "robocse_snapshot_publishes_total"),
                                value(before, "robocse_snapshot_publishes_total") + 1)
        self.assertGreaterEqual(value(after, "robocse_snapshot_version"), restored)
        self.assertGreaterEqual(self.client.stats()["training"]["steps"], value(before, "robocse_training_steps_total"))

    def test_2_a_prometheus_server_scrapes_it(self):
        target = urllib.parse.urlparse(self.daemon.metrics_url)
        with tempfile.TemporaryDirectory(prefix="robocse-prometheus-") as tmp:
            config = os.path.join(tmp, "prometheus.yml")
            with open(config, "w") as f:
                f.write("global:\n  scrape_interval: 1s\n  evaluation_interval: 1s\n"
                        "scrape_configs:\n  - job_name: robocsed\n    metrics_path: /metrics\n"
                        f"    static_configs:\n      - targets: ['{target.netloc}']\n")
            port = free_port()
            log = open(os.path.join(tmp, "prometheus.log"), "w")
            prom = subprocess.Popen([PROMETHEUS, f"--config.file={config}", f"--storage.tsdb.path={tmp}/data",
                                     f"--web.listen-address=127.0.0.1:{port}"], stdout=log, stderr=log)
            try:
                api = f"http://127.0.0.1:{port}/api/v1/query?query="

                def query(expr):
                    try:
                        with urllib.request.urlopen(api + urllib.parse.quote(expr), timeout=2) as r:
                            body = json.load(r)
                    except OSError:
                        return None  # not up yet
                    self.assertEqual(body["status"], "success", body)
                    return body["data"]["result"] or None

                self.client.query(h="mug", r="atLocation", k=1)
                result = wait_for(lambda: query('robocse_requests_total{job="robocsed",op="query"}'), timeout=60,
                                  interval=0.2)
                with open(log.name) as f:
                    self.assertIsNotNone(result, "Prometheus never stored a robocse sample; its log:\n" + f.read())
                self.assertGreaterEqual(float(result[0]["value"][1]), 1)
                up = query('up{job="robocsed"}')
                self.assertEqual(up[0]["value"][1], "1")
            finally:
                prom.terminate()
                try:
                    prom.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    prom.kill()
                    prom.wait()
                log.close()


class MetricsBindOption(unittest.TestCase):
    def test_a_malformed_bind_is_refused_with_exit_2(self):
        with tempfile.TemporaryDirectory() as tmp:
            for bind in ("localhost:9100", "127.0.0.1", "127.0.0.1:70000", "127.0.0.1:9100,9200"):
                p = subprocess.run([os.path.join(BIN_DIR, "robocsed"), "--db", os.path.join(tmp, "db"),
                                    "--bind", "tcp://127.0.0.1:*", "--metrics-bind", bind],
                                   capture_output=True, text=True, timeout=30)
                self.assertEqual(p.returncode, 2, bind)
                self.assertIn("--metrics-bind", p.stderr)
                self.assertFalse(os.path.exists(os.path.join(tmp, "db")), "a refused start created the store")

    def test_the_config_file_key_turns_it_on(self):
        with tempfile.TemporaryDirectory() as tmp:
            config = os.path.join(tmp, "robocsed.json")
            with open(config, "w") as f:
                json.dump({"metrics_bind": "127.0.0.1:0", "train": False}, f)
            with Daemon(BIN_DIR, "--config", config) as d:
                line = d.proc.stdout.readline().decode()
                self.assertTrue(line.startswith("robocsed metrics on http://127.0.0.1:"), line)
                text = scrape(line.split()[-1])
                self.assertIn("robocse_requests_total{op=\"query\"} 0", text)
                self.assertNotIn("robocse_training_", text)  # no trainer, no training metrics

    def test_a_port_in_use_exits_1(self):
        with socket.socket() as s, tempfile.TemporaryDirectory() as tmp:
            s.bind(("127.0.0.1", 0))
            s.listen()
            p = subprocess.run([os.path.join(BIN_DIR, "robocsed"), "--db", os.path.join(tmp, "db"),
                                "--bind", "tcp://127.0.0.1:*", "--metrics-bind", f"127.0.0.1:{s.getsockname()[1]}"],
                               capture_output=True, text=True, timeout=30)
            self.assertEqual(p.returncode, 1)
            self.assertIn("cannot start the metrics endpoint", p.stderr)


if __name__ == "__main__":
    if not (PROMTOOL and PROMETHEUS):
        print("skipped: promtool and prometheus are not installed (Debian's prometheus; tools/setup)")
        sys.exit(SKIP)
    unittest.main(argv=[sys.argv[0], "-v"])
