#!/usr/bin/python3
"""robocse_load, briefly: its echo floor, and a real robocsed under a mixed load,
with the JSON report checked field by field; errors are counted per code.

    /usr/bin/python3 tests/python/load_test.py BIN_DIR SOURCE_DIR
"""

import json
import os
import socket
import subprocess
import sys
import tempfile
import unittest

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.join(SOURCE_DIR, "examples", "python"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from daemon import Daemon, wait_for  # noqa: E402
from robocse_client import Client, RobocseError  # noqa: E402

LOAD = os.path.join(BIN_DIR, "robocse_load")
HOUSEHOLD = [
    ("mug", "atLocation", "kitchen"), ("mug", "hasMaterial", "ceramic"), ("plate", "atLocation", "kitchen"),
    ("plate", "hasMaterial", "ceramic"), ("towel", "atLocation", "bathroom"), ("towel", "hasMaterial", "fabric"),
    ("pillow", "atLocation", "bedroom"), ("pillow", "hasMaterial", "fabric"), ("book", "atLocation", "bedroom"),
]


def load(*args, timeout=60):
    """Runs robocse_load --json; returns (exit code, parsed JSON or None, stderr)."""
    p = subprocess.run([LOAD, *args, "--json"], capture_output=True, text=True, timeout=timeout)
    try:
        report = json.loads(p.stdout) if p.stdout.strip() else None
    except json.JSONDecodeError:
        report = None
    return p.returncode, report, p.stderr


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ReportChecks:
    def check_latency(self, lat, count):
        self.assertEqual(lat["count"], count)
        if count:
            self.assertGreater(lat["p50"], 0)
            self.assertLessEqual(lat["p50"], lat["p90"])
            self.assertLessEqual(lat["p90"], lat["p99"])
            self.assertLessEqual(lat["p99"], lat["max"])
            self.assertLessEqual(lat["mean"], lat["max"])
            self.assertLess(lat["max"], 10e6, "a reply took more than 10 s")

    def check_report(self, r, ops):
        """The fields every report has, consistent with each other, and no error."""
        for key in ("endpoint", "socket", "clients", "in_flight", "threads", "mix", "elapsed_s", "requests", "ok",
                    "errors", "error_codes", "throughput_rps", "latency_us", "ops", "client_cpu_s"):
            self.assertIn(key, r)
        self.assertEqual(sorted(r["ops"]), sorted(ops))
        self.assertEqual(r["errors"], 0, r["error_codes"])
        self.assertEqual(r["error_codes"], {})
        self.assertGreater(r["ok"], 0)
        self.assertEqual(r["requests"], r["ok"] + r["errors"])
        self.assertEqual(sum(o["requests"] for o in r["ops"].values()), r["requests"])
        self.assertGreater(r["elapsed_s"], 0)
        self.assertAlmostEqual(r["throughput_rps"], r["ok"] / r["elapsed_s"], delta=1e-6 * r["throughput_rps"] + 1e-9)
        self.check_latency(r["latency_us"], r["ok"])
        for name, o in r["ops"].items():
            self.assertGreater(o["ok"], 0, f"no {name} was answered")
            self.check_latency(o["latency_us"], o["ok"])
            self.assertGreater(o["reply_bytes_mean"], 0)


class EchoFloor(unittest.TestCase, ReportChecks):
    def test_req_clients_for_a_time(self):
        code, r, err = load("--echo", "--clients", "4", "--seconds", "1")
        self.assertEqual(code, 0, err)
        self.assertTrue(r["echo"])
        self.check_report(r, ["query"])
        self.assertEqual((r["socket"], r["clients"], r["in_flight"]), ("req", 4, 1))
        self.assertGreaterEqual(r["elapsed_s"], 0.9)
        self.assertLess(r["elapsed_s"], 5)
        # The echo answers with a k=10 query reply: ten names with scores.
        self.assertGreater(r["ops"]["query"]["reply_bytes_mean"], 300)

    def test_dealer_clients_for_a_count(self):
        code, r, err = load("--echo", "--socket", "dealer", "--clients", "2", "--in-flight", "8",
                            "--requests", "3000", "--k", "3")
        self.assertEqual(code, 0, err)
        self.check_report(r, ["query"])
        self.assertEqual(r["requests"], 3000)
        self.assertEqual(r["in_flight"], 8)
        self.assertLess(r["ops"]["query"]["reply_bytes_mean"], 300)

    def test_bad_arguments(self):
        for args in (["--mix", "query=1,fly=2"], ["--mix", "query=-1"], ["--mix", "query=0"],
                     ["--in-flight", "4"], ["--mix", "restore=1"], ["--socket", "pub"]):
            p = subprocess.run([LOAD, "--echo", "--requests", "10", *args], capture_output=True, text=True,
                               timeout=30)
            self.assertEqual(p.returncode, 2, (args, p.stdout, p.stderr))

    def test_no_daemon_is_unavailable(self):
        code, r, err = load("--connect", f"tcp://127.0.0.1:{free_port()}", "--timeout-ms", "300",
                            "--requests", "10")
        self.assertEqual(code, 3, err)
        self.assertIn("unavailable", err)
        # Without names to read (ping only), every request times out, and is counted.
        code, r, err = load("--connect", f"tcp://127.0.0.1:{free_port()}", "--timeout-ms", "200",
                            "--requests", "3", "--mix", "ping=1")
        self.assertEqual(code, 3, err)
        self.assertEqual((r["ok"], r["errors"], r["error_codes"]), (0, 3, {"timeout": 3}))


class AgainstDaemon(unittest.TestCase, ReportChecks):
    @classmethod
    def setUpClass(cls):
        cls.daemon = Daemon(BIN_DIR).start()
        cls.tmp = tempfile.TemporaryDirectory()
        with Client(cls.daemon.endpoint, timeout=5.0) as c:
            c.observe(HOUSEHOLD, env="house1")

            def ready():
                try:
                    return c.query(h="book", r="atLocation", k=3)
                except RobocseError as e:
                    if e.code in ("not_ready", "unknown_entity"):
                        return None
                    raise
            if not wait_for(ready):
                raise RuntimeError("no model was published")

    @classmethod
    def tearDownClass(cls):
        cls.daemon.kill()
        cls.daemon.tmp.cleanup()
        cls.tmp.cleanup()

    def test_mixed_load_with_the_daemons_names(self):
        code, r, err = load("--connect", self.daemon.endpoint, "--clients", "3", "--seconds", "1.5",
                            "--mix", "query=8,score=1,stats=1,observe=0")
        self.assertEqual(code, 0, err)
        self.assertFalse(r["echo"])
        self.check_report(r, ["query", "score", "stats"])
        self.assertEqual(r["endpoint"], self.daemon.endpoint)
        q, s = r["ops"]["query"], r["ops"]["score"]
        self.assertGreater(q["requests"], s["requests"], "query has 8 times the weight of score")

    def test_pipelined_dealer_clients_with_observes(self):
        before = Client(self.daemon.endpoint).stats()["observations"]
        code, r, err = load("--connect", self.daemon.endpoint, "--socket", "dealer", "--clients", "2",
                            "--in-flight", "4", "--requests", "400", "--mix", "query=1,observe=1,ping=1")
        self.assertEqual(code, 0, err)
        self.check_report(r, ["query", "observe", "ping"])
        self.assertEqual(r["requests"], 400)
        after = Client(self.daemon.endpoint).stats()["observations"]
        self.assertEqual(after - before, r["ops"]["observe"]["ok"], "every acknowledged observe was stored")

    def test_error_replies_are_counted_per_code(self):
        names = os.path.join(self.tmp.name, "ghosts.tsv")
        with open(names, "w") as f:
            f.write("ghost\tatLocation\tkitchen\nmug\tflewTo\tmoon\n")
        code, r, err = load("--connect", self.daemon.endpoint, "--names", names, "--requests", "200",
                            "--mix", "query=1")
        self.assertEqual(code, 1, err)
        self.assertIn("200 of 200 requests failed", err)
        self.assertEqual(r["errors"], 200)
        self.assertEqual(r["ok"], 0)
        codes = r["ops"]["query"]["error_codes"]
        self.assertEqual(sorted(codes), ["unknown_entity", "unknown_relation"])
        self.assertEqual(sum(codes.values()), 200)
        self.assertEqual(r["error_codes"], codes)
        self.check_latency(r["latency_us"], 0)


if __name__ == "__main__":
    unittest.main(argv=[sys.argv[0], "-v"])
