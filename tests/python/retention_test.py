#!/usr/bin/python3
"""Pinned versions through a real robocsed: a version a client keeps using
stays retained after more than --retain newer versions were published.

    /usr/bin/python3 tests/python/retention_test.py BIN_DIR SOURCE_DIR
"""

import os
import sys
import unittest

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.join(SOURCE_DIR, "examples", "python"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from daemon import Daemon, wait_for  # noqa: E402
from robocse_client import Client, RobocseError  # noqa: E402

HOUSEHOLD = [
    ("mug", "atLocation", "kitchen"), ("mug", "hasMaterial", "ceramic"), ("plate", "atLocation", "kitchen"),
    ("towel", "atLocation", "bathroom"), ("soap", "atLocation", "bathroom"), ("pillow", "atLocation", "bedroom"),
]


def first_model(c: Client) -> int:
    def ready():
        try:
            return c.query(h="mug", r="atLocation", k=3).version
        except RobocseError as e:
            if e.code == "not_ready":
                return None
            raise
    v = wait_for(ready, timeout=60)
    if v is None:
        raise AssertionError("no model within 60 s")
    return v


class PinnedVersions(unittest.TestCase):
    def publish_past(self, c: Client, pinned: int, data: bytes, publishes: int) -> int:
        """Restores `data` `publishes` times (each one a new version), querying `pinned` in between."""
        latest = pinned
        for _ in range(publishes):
            latest = c.restore(data)
        self.assertGreaterEqual(latest - pinned, publishes)
        return latest

    def test_a_pinned_version_outlives_retain_publishes(self):
        # With --retain 2 alone, version v was gone after two newer ones
        # (unknown_version) although a client was still scanning with it.
        with Daemon(BIN_DIR, "--retain", "2") as d, Client(d.endpoint, timeout=10.0) as c:
            c.observe(HOUSEHOLD)
            v = first_model(c)
            pinned_answer = c.query(h="mug", r="atLocation", k=3, version=v)
            _, data = c.export(v)
            latest = v
            for _ in range(4):  # a long scan: every request pins v, publishes go on
                latest = self.publish_past(c, v, data, 2)
                again = c.query(h="mug", r="atLocation", k=3, version=v)
                self.assertEqual(again.version, v)
                self.assertEqual(again.results, pinned_answer.results)
                self.assertEqual(c.score([("mug", "atLocation", "kitchen")], version=v)[0], v)
            self.assertGreaterEqual(latest - v, 8)
            listed = [s.version for s in c.snapshots()]
            self.assertIn(v, listed)
            self.assertIn(latest, listed)
            self.assertGreater(c.stats()["snapshots_retained"], 2)

    def test_retain_seconds_0_keeps_the_count_alone(self):
        with Daemon(BIN_DIR, "--retain", "2", "--retain-seconds", "0") as d, Client(d.endpoint, timeout=10.0) as c:
            c.observe(HOUSEHOLD)
            v = first_model(c)
            _, data = c.export(v)
            self.publish_past(c, v, data, 3)
            with self.assertRaises(RobocseError) as e:
                c.query(h="mug", r="atLocation", version=v)
            self.assertEqual(e.exception.code, "unknown_version")

    def test_the_memory_budget_bounds_the_versions_kept_by_time(self):
        # A budget of 0 MiB: only the --retain newest stay.
        with Daemon(BIN_DIR, "--retain", "2", "--retain-memory-mb", "0") as d, \
                Client(d.endpoint, timeout=10.0) as c:
            c.observe(HOUSEHOLD)
            v = first_model(c)
            _, data = c.export(v)
            latest = self.publish_past(c, v, data, 3)
            self.assertEqual(c.stats()["snapshots_retained"], 2)
            self.assertEqual(c.query(h="mug", r="atLocation", version=latest).version, latest)
            with self.assertRaises(RobocseError) as e:
                c.query(h="mug", r="atLocation", version=v)
            self.assertEqual(e.exception.code, "unknown_version")


if __name__ == "__main__":
    unittest.main(argv=sys.argv[:1], verbosity=2)
