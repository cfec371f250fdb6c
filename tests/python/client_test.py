#!/usr/bin/python3
"""The Python client (examples/python/robocse_client.py) against a real robocsed.

    /usr/bin/python3 tests/python/client_test.py BIN_DIR SOURCE_DIR
"""

import os
import socket
import sys
import tempfile
import time
import unittest

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.join(SOURCE_DIR, "examples", "python"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from daemon import Daemon, wait_model  # noqa: E402
from robocse_client import Client, RobocseError, Unavailable  # noqa: E402

HOUSEHOLD = [
    ("mug", "atLocation", "kitchen"), ("mug", "hasMaterial", "ceramic"), ("mug", "hasAffordance", "fill"),
    ("plate", "atLocation", "kitchen"), ("plate", "hasMaterial", "ceramic"), ("cup", "hasAffordance", "fill"),
    ("towel", "atLocation", "bathroom"), ("towel", "hasMaterial", "fabric"), ("soap", "atLocation", "bathroom"),
    ("pillow", "atLocation", "bedroom"), ("pillow", "hasMaterial", "fabric"), ("book", "atLocation", "bedroom"),
]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ClientAgainstDaemon(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.daemon = Daemon(BIN_DIR).start()
        cls.c = Client(cls.daemon.endpoint, timeout=5.0)

    @classmethod
    def tearDownClass(cls):
        cls.c.close()
        cls.daemon.kill()
        cls.daemon.tmp.cleanup()

    def test_1_every_op_round_trips(self):
        c = self.c
        self.assertEqual(c.ping()["protocol"], 1)
        with self.assertRaises(RobocseError) as e:
            c.query(h="mug", r="atLocation")
        self.assertEqual(e.exception.code, "not_ready")
        ack = c.observe(HOUSEHOLD, env="house1_kitchen")
        self.assertEqual(ack.accepted, len(HOUSEHOLD))
        self.assertEqual(ack.seq, len(HOUSEHOLD))
        self.assertFalse(ack.duplicate)
        q = wait_model(c)
        self.assertIsNotNone(q, "no model was published")
        self.assertEqual(len(q.results), 3)
        self.assertTrue(all(0.0 <= x.confidence <= 1.0 for x in q.results))
        self.assertGreaterEqual(q.results[0].score, q.results[-1].score)
        # Probabilities are among every candidate: over all of them they sum
        # to 1, and they follow the ranking (schemas/query.reply.json).
        for slots in ({"h": "mug", "r": "atLocation"}, {"r": "atLocation", "t": "kitchen"},
                      {"h": "mug", "t": "kitchen"}):
            full = c.query(k=1000, version=q.version, **slots).results
            self.assertAlmostEqual(sum(x.probability for x in full), 1.0, places=4)
            probs = [x.probability for x in full]
            self.assertEqual(probs, sorted(probs, reverse=True))
        # The raw call carries the score op's calibrated probabilities.
        raw = c.call("score", triples=[["mug", "atLocation", "kitchen"]], version=q.version)
        self.assertEqual(len(raw["probabilities"]), 1)
        self.assertTrue(0.0 <= raw["probabilities"][0] <= 1.0)
        version, scores = c.score([("mug", "atLocation", "kitchen")], version=q.version)
        self.assertEqual(version, q.version)
        self.assertEqual(len(scores), 1)
        snaps = c.snapshots()
        self.assertIn(q.version, [s.version for s in snaps])
        v, data = c.export(q.version)
        self.assertEqual(v, q.version)
        self.assertEqual(data[:8], b"RBCSESNP")  # schemas/snapshot.md
        restored = c.restore(data)
        self.assertGreater(restored, q.version)
        st = c.stats()
        self.assertEqual(st["observations"], len(HOUSEHOLD))
        self.assertIn("training", st)

    def test_2_errors_have_stable_codes(self):
        c = self.c
        wait_model(c)
        with self.assertRaises(RobocseError) as e:
            c.query(h="unicorn", r="atLocation")
        self.assertEqual(e.exception.code, "unknown_entity")
        with self.assertRaises(RobocseError) as e:
            c.query(h="mug", r="isFriendOf")
        self.assertEqual(e.exception.code, "unknown_relation")
        with self.assertRaises(RobocseError) as e:
            c.query(h="mug", r="atLocation", version=10**9)
        self.assertEqual(e.exception.code, "unknown_version")
        with self.assertRaises(RobocseError) as e:
            c.query(h="mug", k=3)
        self.assertEqual(e.exception.code, "bad_request")
        with self.assertRaises(RobocseError) as e:
            c.restore(b"not a snapshot file")
        self.assertEqual(e.exception.code, "corruption")
        with self.assertRaises(RobocseError) as e:
            c.call("no_such_op")
        self.assertEqual(e.exception.code, "unknown_op")

    def test_3_a_retried_batch_is_not_stored_twice(self):
        c = self.c
        before = c.stats()["observations"]
        a = c.observe([("lamp", "atLocation", "bedroom")], batch_id="retry-1")
        b = c.observe([("lamp", "atLocation", "bedroom")], batch_id="retry-1")
        self.assertFalse(a.duplicate)
        self.assertTrue(b.duplicate)
        self.assertEqual(a.seq, b.seq)
        self.assertEqual(c.stats()["observations"], before + 1)

    def test_5_the_household_robot_example_runs(self):
        import subprocess
        p = subprocess.run(["/usr/bin/python3", os.path.join(SOURCE_DIR, "examples", "python", "household_robot.py"),
                            "--connect", self.daemon.endpoint], capture_output=True, text=True, timeout=120)
        self.assertEqual(p.returncode, 0, p.stderr)
        self.assertIn("task: fetch a towel", p.stdout)
        self.assertRegex(p.stdout, r"observations stored \(seq \d+\)")

    def test_4_exclude_known_drops_observed_completions(self):
        c = self.c
        wait_model(c)
        q = c.query(h="mug", r="atLocation", k=20, exclude_known=True)
        self.assertNotIn("kitchen", [x.name for x in q.results])


class ClientFailures(unittest.TestCase):
    def test_no_daemon_is_unavailable_within_the_timeout(self):
        c = Client(f"tcp://127.0.0.1:{free_port()}", timeout=0.3, retries=1)
        start = time.monotonic()
        with self.assertRaises(Unavailable) as e:
            c.ping()
        elapsed = time.monotonic() - start
        self.assertEqual(e.exception.code, "unavailable")
        self.assertLess(elapsed, 2.0)
        self.assertGreaterEqual(elapsed, 0.55)
        c.close()

    def test_a_daemon_killed_mid_stream_is_retried_then_reported(self):
        with tempfile.TemporaryDirectory() as tmp:
            db = os.path.join(tmp, "db")
            d = Daemon(BIN_DIR, db=db).start()
            self.addCleanup(d.tmp.cleanup)
            c = Client(d.endpoint, timeout=0.5, retries=2)
            c.observe(HOUSEHOLD[:3], batch_id="k-1")
            d.kill()
            start = time.monotonic()
            with self.assertRaises(Unavailable):
                c.observe(HOUSEHOLD[3:6], batch_id="k-2")
            self.assertLess(time.monotonic() - start, 3.0)
            c.close()
            # A restarted daemon has every acknowledged observation, and only those.
            d2 = Daemon(BIN_DIR, db=db).start()
            self.addCleanup(d2.tmp.cleanup)
            try:
                c2 = Client(d2.endpoint, timeout=5.0)
                self.assertEqual(c2.stats()["observations"], 3)
                self.assertTrue(c2.observe(HOUSEHOLD[:3], batch_id="k-1").duplicate)
                c2.close()
            finally:
                d2.kill()


class ClientFailover(unittest.TestCase):
    """Several endpoints: the next one is asked when one does not answer or refuses."""

    def test_a_dead_endpoint_fails_over_to_a_live_one(self):
        with Daemon(BIN_DIR) as d:
            dead = f"tcp://127.0.0.1:{free_port()}"
            for endpoints in (f"{dead}, {d.endpoint}", [dead, d.endpoint]):
                c = Client(endpoints, timeout=0.5, retries=0)
                self.assertEqual(c.endpoints, [dead, d.endpoint])
                self.assertEqual(c.endpoint, dead)
                start = time.monotonic()
                self.assertEqual(c.ping()["protocol"], 1)
                self.assertGreaterEqual(time.monotonic() - start, 0.45)  # the dead one had its attempt
                self.assertEqual(c.endpoint, d.endpoint)
                # It stays with the endpoint that answered.
                start = time.monotonic()
                c.ping()
                self.assertLess(time.monotonic() - start, 0.45)
                self.assertEqual(c.endpoint, d.endpoint)
                c.close()
        with self.assertRaises(ValueError):
            Client(f"{dead},,{dead}")

    def test_no_endpoint_answering_names_every_endpoint(self):
        a, b = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
        c = Client(f"{a},{b}", timeout=0.2, retries=0)
        with self.assertRaises(Unavailable) as e:
            c.ping()
        self.assertEqual(e.exception.message, f"no reply from {a}, {b} after 2 attempts of 200 ms each")
        c.close()

    def test_a_stopped_daemon_fails_over_to_a_live_one(self):
        with Daemon(BIN_DIR) as a, Daemon(BIN_DIR) as b:
            c = Client([a.endpoint, b.endpoint], timeout=0.5, retries=1)
            self.assertFalse(c.observe(HOUSEHOLD[:3], batch_id="f-1").duplicate)
            self.assertEqual(c.endpoint, a.endpoint)
            a.kill()
            ack = c.observe(HOUSEHOLD[3:6], batch_id="f-2")
            self.assertFalse(ack.duplicate)
            self.assertEqual(ack.seq, 3)
            self.assertEqual(c.endpoint, b.endpoint)
            # The batch went to B under the same (source, batch_id): resent, it is a duplicate.
            self.assertTrue(c.observe(HOUSEHOLD[3:6], batch_id="f-2").duplicate)
            self.assertEqual(c.stats()["observations"], 3)
            c.close()

    def test_min_version_is_sent_after_a_multi_endpoint_answer(self):
        with Daemon(BIN_DIR) as trainer:
            t = Client(trainer.endpoint, timeout=5.0)
            t.observe(HOUSEHOLD)
            q = wait_model(t)
            self.assertIsNotNone(q, "no model was published")
            _, data = t.export(q.version)
            t.close()
        with Daemon(BIN_DIR, "--train", "false") as a, Daemon(BIN_DIR, "--train", "false") as b:
            ca, cb = Client(a.endpoint, timeout=5.0), Client(b.endpoint, timeout=5.0)
            self.assertEqual([ca.restore(data) for _ in range(3)], [1, 2, 3])
            self.assertEqual(cb.restore(data), 1)
            c = Client([a.endpoint, b.endpoint], timeout=0.5, retries=0)
            self.assertEqual(c.query(h="mug", r="atLocation", k=3).version, 3)
            self.assertEqual(c.highest_version, 3)
            self.assertEqual(c.endpoint, a.endpoint)
            a.kill()
            # B serves version 1: asked with min_version 3 it refuses, and the client never sees 1.
            with self.assertRaises(RobocseError) as e:
                c.query(h="mug", r="atLocation", k=3)
            self.assertEqual(e.exception.code, "not_ready")
            self.assertIn("older than the request's min_version 3", e.exception.message)
            self.assertIn(f"(from {b.endpoint}); no reply from {a.endpoint}", e.exception.message)
            with self.assertRaises(RobocseError) as e:
                c.score([("mug", "atLocation", "kitchen")])
            self.assertEqual(e.exception.code, "not_ready")
            # A pinned version is the caller's choice; a client of B alone adds nothing.
            self.assertEqual(c.score([("mug", "atLocation", "kitchen")], version=1)[0], 1)
            self.assertEqual(cb.query(h="mug", r="atLocation", k=3).version, 1)
            self.assertIsNone(cb.highest_version)
            # Once B serves version 3, it answers.
            self.assertEqual([cb.restore(data) for _ in range(2)], [2, 3])
            self.assertEqual(c.query(h="mug", r="atLocation", k=3).version, 3)
            self.assertEqual(c.endpoint, b.endpoint)
            for x in (ca, cb, c):
                x.close()


if __name__ == "__main__":
    unittest.main(argv=[sys.argv[0], "-v"])
