#!/usr/bin/python3
"""Fleet mode on loopback (docs/fleet.md): three NATS servers with JetStream
clustered, three robocsed nodes (tools/cluster), real sockets throughout.

- kill -9 of the trainer while 3 writers stream and 2 clients query: another
  node trains within a bounded time, every acknowledged observation is in
  every store exactly once, versions never go backwards for a client, and
  queries keep being answered;
- kill -9 of one NATS server: ingest goes on, and nothing is lost;
- a batch resent with the same (source, batch_id) to another node is stored
  once;
- NATS without a quorum, and a full stream, are `unavailable` errors that
  acknowledge nothing.

    /usr/bin/python3 tests/python/fleet_test.py BIN_DIR SOURCE_DIR
"""

import importlib.machinery
import importlib.util
import os
import sys
import threading
import time
import unittest

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.join(SOURCE_DIR, "examples", "python"))

from robocse_client import Client, RobocseError, Unavailable  # noqa: E402


def load_cluster():
    path = os.path.join(SOURCE_DIR, "tools", "cluster")
    loader = importlib.machinery.SourceFileLoader("robocse_cluster", path)
    spec = importlib.util.spec_from_loader("robocse_cluster", loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


cluster_mod = load_cluster()

# Small models: the fleet's behaviour, not the model, is under test.
NODE_ARGS = ["--dim", "16", "--epochs", "20", "--publish-every-seconds", "0.2", "--nats-timeout", "3"]
LEASE_S = 3.0  # the default --lease-seconds


def stats(endpoint, timeout=2.0):
    with Client(endpoint, timeout=timeout, retries=0) as c:
        return c.stats()


def wait_for(pred, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if pred():
                return
        except RobocseError:
            pass
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


Writer, Reader = cluster_mod.Writer, cluster_mod.Reader


class FleetTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.cluster = cluster_mod.Cluster(BIN_DIR, nodes=3, servers=3, extra=NODE_ARGS).start()
        cls.endpoints = cls.cluster.endpoints

    @classmethod
    def tearDownClass(cls):
        cls.cluster.stop()

    def live(self):
        return [n for n in self.cluster.nodes if n.running()]

    def trainer(self):
        for n in self.live():
            try:
                if stats(n.endpoint)["fleet"]["trainer"]:
                    return n
            except RobocseError:
                pass
        return None

    def settle(self, expected, timeout=30):
        """Every live node's store holds `expected` observations."""
        wait_for(lambda: all(stats(n.endpoint)["observations"] == expected for n in self.live()), timeout,
                 f"every store at {expected} observations")

    def test_1_trainer_killed_while_writers_stream_and_clients_query(self):
        c = Client(self.endpoints, timeout=2.0)
        c.observe([("w0_o0", "atLocation", "room0")], batch_id="seed")
        base = stats(self.cluster.nodes[0].endpoint)["observations"]
        wait_for(lambda: all(stats(n.endpoint)["version"] for n in self.live()), 60, "a served model everywhere")
        old = self.trainer()
        self.assertIsNotNone(old, "no node holds the trainer lease")
        writers = [Writer(self.endpoints, i) for i in range(3)]
        readers = [Reader(self.endpoints) for _ in range(2)]
        for t in writers + readers:
            t.start()
        time.sleep(1.5)
        old.kill()  # kill -9
        killed = time.monotonic()
        new = None

        def taken():
            nonlocal new
            new = self.trainer()
            return new is not None

        wait_for(taken, 30, "another node to take the trainer lease")
        takeover = time.monotonic() - killed
        # The new trainer publishes a version of its own.
        before = stats(new.endpoint)["version"] or 0
        wait_for(lambda: (stats(new.endpoint)["version"] or 0) > before, 30, "a version from the new trainer")
        time.sleep(1.0)
        for t in writers + readers:
            t.stop.set()
        for t in writers + readers:
            t.join(30)
        acked = sum(w.acked for w in writers)
        distinct = set().union(*(w.triples for w in writers))
        print(f"\ntrainer {old.name} killed; {new.name} trains after {takeover:.2f} s (lease {LEASE_S} s); "
              f"{sum(w.batches for w in writers)} batches acknowledged ({acked} observations, "
              f"{sum(w.retries for w in writers)} resends, {sum(w.duplicates for w in writers)} answered "
              f"duplicate); queries: {sum(len(r.versions) for r in readers)} answered, "
              f"{sum(r.errors for r in readers)} errors, longest gap {max(r.longest_gap for r in readers):.2f} s",
              file=sys.stderr)
        # A bound on a stuck takeover, not a speed target (docs/fleet.md
        # has the figure): the lease lapses after LEASE_S.
        self.assertLess(takeover, LEASE_S + 7)
        # Every acknowledged observation is in every store exactly once:
        # the writers resent until acknowledged, so the counts are exact.
        self.assertEqual(len(distinct), acked)
        self.settle(base + acked)
        for n in self.live():
            s = stats(n.endpoint)
            self.assertEqual(s["unique_triples"], stats(new.endpoint)["unique_triples"])
        # Versions never go backwards for a client.
        for r in readers:
            self.assertTrue(r.versions, "a reader got no answer")
            self.assertEqual(r.versions, sorted(r.versions), "a client saw a version go backwards")
        # Queries kept being answered through the change: the trainer
        # serves no version that no follower has, so the followers answer
        # while the lease lapses (the gap stays below the lease's life).
        self.assertLess(max(r.longest_gap for r in readers), LEASE_S)
        # The killed node comes back as a follower and catches up.
        old.start()
        self.settle(base + acked)
        self.assertFalse(stats(old.endpoint)["fleet"]["trainer"])

    def test_2_a_nats_server_killed_and_back_loses_nothing(self):
        before = stats(self.live()[0].endpoint)["observations"]
        writer = Writer(self.endpoints, 7)
        writer.start()
        time.sleep(1.0)
        victim = self.cluster.servers[0]
        at_kill = writer.acked
        victim.kill()
        killed = time.monotonic()
        # The stream's leader may have been on it: JetStream elects another
        # in a few seconds, then ingest goes on through the other two.
        wait_for(lambda: writer.acked >= at_kill + 200, 30, "ingest going on with one of three NATS servers down")
        resumed = time.monotonic() - killed
        victim.start()
        wait_for(victim.healthy, 30, "the NATS server back")
        time.sleep(1.0)
        writer.stop.set()
        writer.join(30)
        print(f"\none NATS server killed and restarted: 200 more observations acknowledged {resumed:.2f} s "
              f"after the kill; {writer.acked} in all, {writer.retries} resends", file=sys.stderr)
        self.settle(before + writer.acked)

    def test_3_a_batch_resent_to_another_node_is_stored_once(self):
        a, b = self.live()[0], self.live()[1]
        before = stats(a.endpoint)["observations"]
        triples = [("resent_mug", "atLocation", "kitchen"), ("resent_cup", "atLocation", "kitchen")]
        with Client(a.endpoint, timeout=5, retries=0, source="robot-r") as ca, \
                Client(b.endpoint, timeout=5, retries=0, source="robot-r") as cb:
            first = ca.observe(triples, batch_id="same-batch")
            again = cb.observe(triples, batch_id="same-batch")
        self.assertFalse(first.duplicate)
        self.assertTrue(again.duplicate)
        self.assertEqual(again.seq, first.seq)
        self.settle(before + 2)

    def test_4_no_quorum_is_unavailable_and_acknowledges_nothing(self):
        before = stats(self.live()[0].endpoint)["observations"]
        down = self.cluster.servers[1:]
        for s in down:
            s.kill()
        try:
            with Client(self.live()[0].endpoint, timeout=10, retries=0, source="robot-q") as c:
                with self.assertRaises(RobocseError) as e:
                    c.observe([("quorum_mug", "atLocation", "kitchen")], batch_id="q1")
            self.assertEqual(e.exception.code, "unavailable")
            self.assertIn("replicated log", e.exception.message)
            self.assertIn("same batch_id", e.exception.message)
        finally:
            for s in down:
                s.start()
            for s in down:
                wait_for(s.healthy, 30, "NATS back")
        # Resent after the quorum is back, it is stored once (the first try
        # may or may not have reached the log: either way, once).
        def resend():
            with Client(self.endpoints, timeout=3, retries=2, source="robot-q") as c:
                c.observe([("quorum_mug", "atLocation", "kitchen")], batch_id="q1")
            return True

        wait_for(resend, 60, "the batch accepted once the quorum is back")
        self.settle(before + 1, timeout=60)


class FullStreamTest(unittest.TestCase):
    def test_a_full_stream_is_unavailable_and_acknowledges_nothing(self):
        cl = cluster_mod.Cluster(BIN_DIR, nodes=1, servers=1, extra=NODE_ARGS + ["--nats-max-bytes", "4000"]).start()
        try:
            ep = cl.nodes[0].endpoint
            acked = 0
            with Client(ep, timeout=5, retries=0, source="robot-f") as c:
                with self.assertRaises(RobocseError) as e:
                    for i in range(200):
                        acked += c.observe([(f"full_{i}", "atLocation", "kitchen")] * 1, batch_id=f"f{i}").accepted
            self.assertEqual(e.exception.code, "unavailable")
            self.assertIn("refused", e.exception.message)
            self.assertGreater(acked, 0)
            wait_for(lambda: stats(ep)["observations"] == acked, 10, "the store at what was acknowledged")
            time.sleep(0.5)
            self.assertEqual(stats(ep)["observations"], acked)
            self.assertGreaterEqual(stats(ep)["fleet"]["publish_errors"], 1)
        finally:
            cl.stop()


class CurveFleetTest(unittest.TestCase):
    def test_followers_fetch_the_trainers_snapshots_over_curve(self):
        import subprocess
        import tempfile
        with tempfile.TemporaryDirectory() as keys:
            def keygen(name):
                out = subprocess.run([os.path.join(BIN_DIR, "robocse"), "keygen", "--out",
                                      os.path.join(keys, name + ".key")], capture_output=True, text=True, check=True)
                return out.stdout.strip()
            server_pub = keygen("server")
            robot_pub = keygen("robot")
            with open(os.path.join(keys, "fleet.keys"), "w") as f:
                f.write(server_pub + "\n" + robot_pub + "\n")
            args = NODE_ARGS + ["--curve-secret-key-file", os.path.join(keys, "server.key"),
                                "--allow-keys", os.path.join(keys, "fleet.keys")]
            cl = cluster_mod.Cluster(BIN_DIR, nodes=2, servers=1, extra=args).start()
            try:
                follower = cl.nodes[1]
                with Client(cl.endpoints, timeout=5, retries=1, server_key=server_pub,
                            key_file=os.path.join(keys, "robot.key")) as c:
                    c.observe([("mug", "atLocation", "kitchen"), ("cup", "atLocation", "sink")], batch_id="c1")

                    def served():
                        with Client(follower.endpoint, timeout=2, retries=0, server_key=server_pub,
                                    key_file=os.path.join(keys, "robot.key")) as f:
                            s = f.stats()
                            return s["fleet"]["installed"] >= 1 and s["version"]
                    wait_for(served, 60, "the follower serving a version fetched over CURVE")
                # Without the key, nothing answers.
                with Client(follower.endpoint, timeout=0.5, retries=0) as plain:
                    with self.assertRaises(Unavailable):
                        plain.ping()
            finally:
                cl.stop()


if __name__ == "__main__":
    unittest.main(argv=[sys.argv[0]], verbosity=2)
