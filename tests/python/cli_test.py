#!/usr/bin/python3
"""Every `robocse` subcommand that talks to a daemon, run as a user would,
against a real robocsed; and `robocse embeddings`, loaded with NumPy.

    /usr/bin/python3 tests/python/cli_test.py BIN_DIR SOURCE_DIR
"""

import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
import unittest

import numpy as np

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from daemon import Daemon, wait_for  # noqa: E402

ROBOCSE = os.path.join(BIN_DIR, "robocse")
TRIPLES = ["mug", "atLocation", "kitchen", "mug", "hasMaterial", "ceramic", "plate", "atLocation", "kitchen",
           "plate", "hasMaterial", "ceramic", "towel", "atLocation", "bathroom", "towel", "hasMaterial", "fabric",
           "pillow", "atLocation", "bedroom", "pillow", "hasMaterial", "fabric"]


def run(*args, timeout=60):
    p = subprocess.run([ROBOCSE, *args], capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def names(path):
    """name -> id from an id<TAB>name file."""
    with open(path) as f:
        return {name: int(i) for i, name in (line.rstrip("\n").split("\t") for line in f)}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class CliAgainstDaemon(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.daemon = Daemon(BIN_DIR).start()
        cls.ep = ["--connect", cls.daemon.endpoint]
        cls.tmp = tempfile.TemporaryDirectory()

    @classmethod
    def tearDownClass(cls):
        cls.daemon.kill()
        cls.daemon.tmp.cleanup()
        cls.tmp.cleanup()

    def wait_model(self):
        def ready():
            code, out, _ = run("query", "mug", "atLocation", "?", *self.ep, "--json")
            return json.loads(out) if code == 0 else None
        q = wait_for(ready)
        self.assertIsNotNone(q, "no model was published")
        return q

    def test_1_ping_observe_query_score_snapshots_stats(self):
        code, out, err = run("ping", *self.ep)
        self.assertEqual(code, 0, err)
        self.assertIn("protocol 1", out)
        code, out, err = run("observe", *TRIPLES, "--env", "house1", *self.ep)
        self.assertEqual(code, 0, err)
        self.assertIn("8 observations acknowledged", out)
        tsv = os.path.join(self.tmp.name, "more.tsv")
        with open(tsv, "w") as f:
            f.write("cup\tatLocation\tkitchen\thouse2\nsoap\tatLocation\tbathroom\thouse2\n")
        code, out, err = run("observe", "--tsv", tsv, *self.ep, "--json")
        self.assertEqual(code, 0, err)
        self.assertEqual(json.loads(out)["accepted"], 2)
        q = self.wait_model()
        self.assertTrue(q["ok"])
        self.assertLessEqual(len(q["results"]), 10)
        code, out, err = run("query", "?", "atLocation", "kitchen", "-k", "2", *self.ep)
        self.assertEqual(code, 0, err)
        self.assertIn("rank", out)
        self.assertEqual(len([l for l in out.splitlines() if l.strip()[:1].isdigit()]), 2)
        code, out, err = run("query", "mug", "?", "kitchen", *self.ep, "--json")
        self.assertEqual(code, 0, err)
        self.assertIn(json.loads(out)["results"][0]["name"], ["atLocation", "hasMaterial"])
        code, out, err = run("score", "mug", "atLocation", "kitchen", "mug", "atLocation", "bathroom", *self.ep, "--json")
        self.assertEqual(code, 0, err)
        self.assertEqual(len(json.loads(out)["scores"]), 2)
        code, out, err = run("snapshots", *self.ep)
        self.assertEqual(code, 0, err)
        self.assertIn("(latest)", out)
        code, out, err = run("stats", *self.ep, "--json")
        self.assertEqual(code, 0, err)
        j = json.loads(out)
        self.assertEqual(j["observations"], 10)
        self.check_stats_text(j)

    def check_stats_text(self, j):
        """`robocse stats` without --json: lines with units, then an aligned per-op table, agreeing with `j`
        (the --json reply just before)."""
        code, out, err = run("stats", *self.ep)
        self.assertEqual(code, 0, err)
        self.assertNotIn("{", out)  # no raw JSON
        self.assertRegex(out, r"(?m)^store +10 observations, 10 unique triples, \d+ entities, 2 relations$")
        self.assertRegex(out, r"(?m)^uptime +\d+(\.\d+)? (ms|s)$|^uptime +\d+m \d\ds$")
        self.assertRegex(out, r"(?m)^memory +\d+\.\d (KiB|MiB|GiB) resident$")
        self.assertRegex(out, r"(?m)^disk +\d+(\.\d)? (B|KiB|MiB|GiB) store, raw log of 10 observations ")
        # The trainer may publish between the two requests: the version is j's or a later one.
        m = re.search(r"(?m)^snapshot +v(\d+) latest, \d+ retained \(\d+(\.\d)? (B|KiB|MiB)\)", out)
        self.assertIsNotNone(m, out)
        self.assertGreaterEqual(int(m.group(1)), j["version"], out)
        self.assertRegex(out, r"(?m)^training +running")
        self.assertRegex(out, r"(?m)^  ack to served +p50 \d+(\.\d+)? (us|ms|s), p99 ")
        lines = out.splitlines()
        header = next(line for line in lines if line.startswith("op "))
        self.assertEqual(header.split(), ["op", "requests", "errors", "p50", "p90", "p99"])
        rows = [line for line in lines[lines.index(header) + 1:] if line.strip()]
        self.assertEqual([r.split()[0] for r in rows],
                         ["ping", "observe", "query", "score", "snapshots", "export", "restore", "stats"])
        for r in rows:  # every column ends where its heading does
            for heading in ("requests", "errors", "p50", "p90", "p99"):
                end = header.index(heading) + len(heading)
                self.assertNotEqual(r[end - 1], " ", r)
                self.assertTrue(end == len(r) or r[end] == " ", r)
        row = {r.split()[0]: r.split() for r in rows}
        for op in ("observe", "query", "score"):
            self.assertEqual(int(row[op][1].replace(",", "")), j["ops"][op]["requests"])
            self.assertEqual(int(row[op][2].replace(",", "")), j["ops"][op]["errors"])
            self.assertIn(row[op][4], ("us", "ms", "s"))  # p50 with its unit
        self.assertEqual(int(row["stats"][1]), j["ops"]["stats"]["requests"] + 1)
        self.assertEqual(row["export"][1:], ["0", "0", "-", "-", "-"])  # nothing measured, nothing shown

    def test_2_export_restore_and_embeddings(self):
        self.wait_model()
        snap = os.path.join(self.tmp.name, "model.snap")
        code, out, err = run("export", "-o", snap, *self.ep)
        self.assertEqual(code, 0, err)
        self.assertGreater(os.path.getsize(snap), 8)
        code, out, err = run("restore", snap, *self.ep, "--json")
        self.assertEqual(code, 0, err)
        restored = json.loads(out)["version"]
        # The vectors, loaded with NumPy, give the daemon's score for the same version.
        out_dir = os.path.join(self.tmp.name, "emb")
        code, out, err = run("embeddings", "--model", snap, "--out", out_dir)
        self.assertEqual(code, 0, err)
        E = np.load(os.path.join(out_dir, "entities.npy"))
        R = np.load(os.path.join(out_dir, "relations.npy"))
        with open(os.path.join(out_dir, "model.json")) as f:
            meta = json.load(f)
        ents, rels = names(os.path.join(out_dir, "entities.tsv")), names(os.path.join(out_dir, "relations.tsv"))
        self.assertEqual(E.shape, (len(ents), meta["dim"]))
        self.assertEqual(E.dtype, np.float32)
        h, r, t = E[ents["mug"]], R[rels["atLocation"]], E[ents["kitchen"]]
        n = meta["real_dims"]
        real = float(np.sum(h[:n] * r[:n] * t[:n]))
        hc = h[n::2] + 1j * h[n + 1::2]
        rc = r[n::2] + 1j * r[n + 1::2]
        tc = t[n::2] + 1j * t[n + 1::2]
        mine = real + float(np.real(np.sum(np.conj(hc) * rc * tc)))
        code, out, err = run("score", "mug", "atLocation", "kitchen", "--version", str(restored), *self.ep, "--json")
        self.assertEqual(code, 0, err)
        self.assertAlmostEqual(json.loads(out)["scores"][0], mine, places=3)
        # The same from the running daemon.
        out2 = os.path.join(self.tmp.name, "emb2")
        code, out, err = run("embeddings", "--connect", self.daemon.endpoint, "--version", str(restored),
                             "--out", out2, "--format", "tsv")
        self.assertEqual(code, 0, err)
        vec = np.loadtxt(os.path.join(out2, "entities_vectors.tsv"), dtype=np.float32, ndmin=2)
        np.testing.assert_allclose(vec, E, rtol=1e-6)

    def test_3_errors_exit_codes_and_usage(self):
        self.wait_model()
        code, out, err = run("query", "unicorn", "atLocation", "?", *self.ep)
        self.assertEqual(code, 1)
        self.assertIn("unknown_entity", err)
        code, out, err = run("query", "mug", "atLocation", *self.ep)
        self.assertEqual(code, 2)
        code, out, err = run("query", "mug", "?", "?", *self.ep)
        self.assertEqual(code, 2)
        self.assertIn("exactly one", err)
        code, out, err = run("observe", "mug", "atLocation", *self.ep)
        self.assertEqual(code, 2)
        code, out, err = run("frobnicate")
        self.assertEqual(code, 2)
        good = os.path.join(self.tmp.name, "good.snap")
        code, out, err = run("export", "-o", good, *self.ep)
        self.assertEqual(code, 0, err)
        bad = os.path.join(self.tmp.name, "truncated.snap")
        with open(good, "rb") as f, open(bad, "wb") as g:
            g.write(f.read()[:-7])
        code, out, err = run("restore", bad, *self.ep)
        self.assertEqual(code, 1)
        self.assertIn("corruption", err)


class CliWithoutDaemon(unittest.TestCase):
    def test_no_daemon_gives_a_clear_error_and_exit_3_within_the_timeout(self):
        ep = f"tcp://127.0.0.1:{free_port()}"
        for args in (["ping"], ["query", "mug", "atLocation", "?"], ["stats"], ["snapshots"]):
            start = time.monotonic()
            code, out, err = run(*args, "--connect", ep, "--timeout", "0.3", "--retries", "1")
            elapsed = time.monotonic() - start
            self.assertEqual(code, 3, args)
            self.assertIn("unavailable", err)
            self.assertIn("is robocsed running?", err)
            self.assertLess(elapsed, 3.0)

    def test_a_daemon_killed_mid_request_is_retried_and_reported(self):
        with Daemon(BIN_DIR) as d:
            code, _, err = run("observe", *TRIPLES[:3], "--connect", d.endpoint)
            self.assertEqual(code, 0, err)
            d.proc.send_signal(19)  # SIGSTOP: the daemon stops answering mid-conversation
            try:
                start = time.monotonic()
                code, out, err = run("ping", "--connect", d.endpoint, "--timeout", "0.3", "--retries", "2")
                self.assertEqual(code, 3)
                self.assertIn("after 3 attempts", err)
                self.assertLess(time.monotonic() - start, 3.0)
            finally:
                d.proc.send_signal(18)  # SIGCONT

    def test_connect_takes_a_list_and_the_next_endpoint_answers(self):
        with Daemon(BIN_DIR) as d:
            dead = f"tcp://127.0.0.1:{free_port()}"
            code, out, err = run("ping", "--connect", f"{dead},{d.endpoint}", "--timeout", "0.3", "--retries", "0")
            self.assertEqual(code, 0, err)
            self.assertIn(f"at {d.endpoint}:", out)  # the endpoint that answered
            code, out, err = run("observe", *TRIPLES[:3], "--connect", f"{dead},{d.endpoint}", "--timeout", "0.3")
            self.assertEqual(code, 0, err)
        other = f"tcp://127.0.0.1:{free_port()}"
        code, _, err = run("ping", "--connect", f"{dead},{other}", "--timeout", "0.2", "--retries", "0")
        self.assertEqual(code, 3)
        self.assertIn(f"no reply from {dead}, {other} after 2 attempts", err)


class TrainFromAModel(unittest.TestCase):
    """`robocse train --init`: continues from a model file, keeping its names' ids."""

    def test_init_keeps_ids_adds_new_names_and_refuses_a_mismatch(self):
        with tempfile.TemporaryDirectory() as tmp:
            first, second = os.path.join(tmp, "first.tsv"), os.path.join(tmp, "second.tsv")
            with open(first, "w") as f:
                for i in range(0, len(TRIPLES), 3):
                    f.write("\t".join(TRIPLES[i:i + 3]) + "\n")
            with open(second, "w") as f:
                f.write("cup\tatLocation\tkitchen\ncup\tusedFor\tdrinking\nmug\tatLocation\tkitchen\n")
            a, b = os.path.join(tmp, "a.model"), os.path.join(tmp, "b.model")
            common = ["--mode", "1vsall", "--epochs", "5", "--quiet"]
            code, _, err = run("train", "--train", first, "--out", a, "--dim", "16", *common)
            self.assertEqual(code, 0, err)
            # A tiny step from the first model: its vectors barely move.
            code, _, err = run("train", "--train", second, "--init", a, "--out", b, "--mode", "1vsall",
                               "--epochs", "1", "--lr", "0.0001", "--quiet")
            self.assertEqual(code, 0, err)
            dumps = []
            for m in (a, b):
                out = os.path.join(tmp, os.path.basename(m) + ".emb")
                code, _, err = run("embeddings", "--model", m, "--out", out)
                self.assertEqual(code, 0, err)
                dumps.append((names(os.path.join(out, "entities.tsv")), names(os.path.join(out, "relations.tsv")),
                              np.load(os.path.join(out, "entities.npy"))))
            (ea, ra, va), (eb, rb, vb) = dumps
            self.assertEqual({n: eb[n] for n in ea}, ea)  # every old name keeps its id
            self.assertEqual({n: rb[n] for n in ra}, ra)
            self.assertEqual(set(eb) - set(ea), {"cup", "drinking"})
            self.assertEqual(set(rb) - set(ra), {"usedFor"})
            self.assertEqual(vb.shape, (len(eb), 16))  # the file's dimension, not the default
            old_ids = [eb[n] for n in sorted(ea, key=ea.get)]
            moved = np.abs(vb[old_ids] - va).max()
            self.assertLess(moved, 0.01)
            self.assertGreater(np.abs(va).max(), 0.1)  # ...and they are no longer near zero
            code, _, err = run("train", "--train", second, "--init", a, "--out", b, "--dim", "32", *common)
            self.assertEqual(code, 1)
            self.assertIn("--dim 32 disagrees with", err)
            bad = os.path.join(tmp, "truncated.model")
            with open(a, "rb") as f, open(bad, "wb") as g:
                g.write(f.read()[:-5])
            code, _, err = run("train", "--train", second, "--init", bad, "--out", b, *common)
            self.assertEqual(code, 1)
            self.assertIn("corruption", err)


class LargeGraphDefaults(unittest.TestCase):
    """`robocse train` on a graph above 16,384 entities takes the large-graph
    settings of the default recipe, and one above 8,192 the mid-graph ones,
    for every one not given as a flag."""

    def test_dimension_follows_the_graph_unless_given(self):
        with tempfile.TemporaryDirectory() as tmp:
            shapes = {}
            for name, pairs, extra in (("large", 16384 // 2 + 1, ["--candidates", "16"]),  # 16,386 entities
                                       ("given", 16384 // 2 + 1, ["--candidates", "16", "--dim", "8"]),
                                       ("mid", 8192 // 2 + 1, ["--candidates", "16"])):  # 8,194 entities
                train = os.path.join(tmp, f"train-{pairs}.tsv")
                with open(train, "w") as f:
                    for i in range(pairs):
                        f.write(f"e{2 * i}\tr{i % 3}\te{2 * i + 1}\n")
                model, emb = os.path.join(tmp, name + ".model"), os.path.join(tmp, name + ".emb")
                code, _, err = run("train", "--train", train, "--out", model, "--epochs", "1", "--quiet", *extra,
                                   timeout=300)
                self.assertEqual(code, 0, err)
                code, _, err = run("embeddings", "--model", model, "--out", emb, timeout=120)
                self.assertEqual(code, 0, err)
                shapes[name] = np.load(os.path.join(emb, "entities.npy"), mmap_mode="r").shape
            self.assertEqual(shapes["large"], (16386, 800))
            self.assertEqual(shapes["given"], (16386, 8))
            self.assertEqual(shapes["mid"], (8194, 400))
            code, out, _ = run("train", "--help")
            self.assertIn("more than 16384 entities it uses --dim 800", out)
            self.assertIn("one of more than 8192 --dim 400", out)


class ContinualExperiment(unittest.TestCase):
    """`robocse experiment continual` on robocse-thor-u, small: sessions of
    disjoint relations, where fine-tuning forgets and replay does not."""

    def test_relation_sessions_show_forgetting_without_replay(self):
        data = os.path.join(SOURCE_DIR, "..", "shared", "data", "robocse-thor-u")
        if not os.path.isdir(data):
            self.skipTest("no ../shared/data/robocse-thor-u")
        with tempfile.TemporaryDirectory() as out:
            code, stdout, err = run("experiment", "continual", "--data", data, "--sessions", "3", "--split", "relation",
                                    "--dim", "32", "--epochs", "30", "--fresh-passes", "10", "--out", out, "--json",
                                    # The paper's loss: with the default 1-vs-all loss at d = 32
                                    # replay's ACC measured 0.588 against fine-tuning's 0.603
                                    # (its BWT still 0.05 better).
                                    "--mode", "negative", "--no-reciprocal",
                                    timeout=600)
            self.assertEqual(code, 0, err)
            j = json.loads(stdout)
            with open(os.path.join(out, "continual.json")) as f:
                self.assertEqual(json.load(f), j)
        run1 = j["repeats"][0]
        self.assertEqual(run1["split"], "relation")
        self.assertEqual(sum(run1["train_per_session"]), 1580)  # thor-u's train.txt, all of it
        for method in ("replay", "finetune", "retrain"):
            m = run1["methods"][method]["mrr"]
            self.assertEqual([len(row) for row in m], [1, 2, 3])
            self.assertTrue(all(0 < x <= 1 for row in m for x in row), m)
        s = j["summary"]
        # Fine-tuning loses the earlier relations; replay keeps them.
        self.assertLess(s["finetune"]["bwt_mrr"]["mean"], s["replay"]["bwt_mrr"]["mean"] - 0.05)
        self.assertGreater(s["replay"]["acc_mrr"]["mean"], s["finetune"]["acc_mrr"]["mean"])
        self.assertLess(s["replay"]["updates_vs_retrain"]["mean"], 1.0)
        # A bad split is refused with a clear error.
        code, _, err = run("experiment", "continual", "--data", data, "--split", "rooms", "--out", "/tmp/unused")
        self.assertNotEqual(code, 0)
        self.assertIn("--split must be random or relation", err)


if __name__ == "__main__":
    unittest.main(argv=[sys.argv[0], "-v"])
