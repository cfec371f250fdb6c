#!/usr/bin/python3
"""`robocse experiment lkge` on a small cut of lkge-fact (../shared/data), run
as a user would: the online trainer must keep the first snapshot's test
better than fine-tuning does, and the JSON must hold what the protocol
reports; a folder of the wrong layout is refused with a clear error.

    /usr/bin/python3 tests/python/lkge_test.py BIN_DIR SOURCE_DIR
"""

import collections
import json
import os
import subprocess
import sys
import tempfile
import unittest

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
ROBOCSE = os.path.join(BIN_DIR, "robocse")
LKGE_FACT = os.path.join(SOURCE_DIR, "..", "shared", "data", "lkge-fact")

# The cut: triples among the DENSE_ENTITIES entities of most train triples
# (a dense core learns in seconds), at most TRAIN_PER_SNAPSHOT train and
# TEST_PER_SNAPSHOT valid and test triples per snapshot.
DENSE_ENTITIES = 800
TRAIN_PER_SNAPSHOT = 600
TEST_PER_SNAPSHOT = 150


def read(path):
    with open(path) as f:
        return [line.rstrip("\n").split("\t") for line in f if line.strip()]


def write(path, triples):
    with open(path, "w") as f:
        for t in triples:
            f.write("\t".join(t) + "\n")


def make_cut(src, dst, snapshots=5):
    """Valid and test triples are kept only when the cut's train 0..i names
    their entities, so that more candidates can only lower a rank."""
    degree = collections.Counter()
    for i in range(snapshots):
        for h, _, t in read(os.path.join(src, str(i), "train.txt")):
            degree[h] += 1
            degree[t] += 1
    core = {e for e, _ in degree.most_common(DENSE_ENTITIES)}
    seen = set()
    for i in range(snapshots):
        os.makedirs(os.path.join(dst, str(i)))
        train = [x for x in read(os.path.join(src, str(i), "train.txt")) if x[0] in core and x[2] in core]
        train = train[:TRAIN_PER_SNAPSHOT]
        write(os.path.join(dst, str(i), "train.txt"), train)
        for h, _, t in train:
            seen.update((h, t))
        for name in ("valid.txt", "test.txt"):
            rows = [x for x in read(os.path.join(src, str(i), name)) if x[0] in seen and x[2] in seen]
            write(os.path.join(dst, str(i), name), rows[:TEST_PER_SNAPSHOT])


def run(*args, timeout=600):
    p = subprocess.run([ROBOCSE, "experiment", "lkge", *args], capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


class LkgeTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.cut = os.path.join(cls.tmp.name, "cut")
        make_cut(LKGE_FACT, cls.cut)
        # One training thread: the run is then the same on every run (Hogwild
        # threads race), so the comparison below cannot flip with the load.
        # A cut's snapshot is a burst of 600 triples on a trained model:
        # steps that adapt to it (--min-batch 32) learn it in small steps.
        rc, out, err = run("--data", cls.cut, "--json", "--seeds", "1", "--dim", "24", "--epochs", "20",
                           "--threads", "1", "--min-batch", "32")
        if rc != 0:
            raise AssertionError(f"robocse experiment lkge failed ({rc}): {err}")
        cls.result = json.loads(out)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_online_remembers_better_than_finetuning(self):
        # Replay keeps what earlier snapshots taught: after the last snapshot
        # the online method ranks better on the first snapshot's test and
        # over every snapshot's, and has the better backward transfer (seeds
        # 1-4: test 0 MRR 0.127-0.155 against 0.088-0.117, weighted MRR
        # 0.114-0.125 against 0.082-0.093, BWT 0.040-0.053 against
        # 0.013-0.024).
        seed = self.result["seeds"][0]["methods"]
        online, finetune = seed["online"], seed["finetune"]
        self.assertGreater(online["per_test"][0]["mrr"], finetune["per_test"][0]["mrr"],
                           f"test 0: online {online['per_test'][0]['mrr']}, finetune {finetune['per_test'][0]['mrr']}")
        self.assertGreater(online["weighted"]["mrr"], finetune["weighted"]["mrr"],
                           f"weighted MRR: online {online['weighted']['mrr']}, finetune {finetune['weighted']['mrr']}")
        self.assertGreater(online["bwt"], finetune["bwt"],
                           f"BWT: online {online['bwt']}, finetune {finetune['bwt']}")

    def test_the_json_holds_every_figure_of_the_protocol(self):
        r = self.result
        self.assertEqual(r["snapshots"], 5)
        self.assertEqual(r["train_per_snapshot"], [TRAIN_PER_SNAPSHOT] * 5)
        for method in ("online", "finetune", "retrain"):
            m = r["methods"][method]
            for key in ("weighted_mrr", "weighted_hits1", "weighted_hits10", "weighted_mrr_strict",
                        "weighted_hits1_strict", "weighted_hits10_strict", "bwt", "fwt"):
                self.assertIsNotNone(m[key], f"{method} {key}")
                self.assertEqual(len(m[key]["values"]), 1)
            mrr = m["weighted_mrr"]["mean"]
            self.assertGreater(mrr, 0.0)
            self.assertLessEqual(mrr, 1.0)
            self.assertLessEqual(m["weighted_hits1"]["mean"], m["weighted_hits10"]["mean"])
            # More candidates, the same filter: ranks can only go down.
            self.assertGreater(m["weighted_mrr_strict"]["mean"], 0.0)
            self.assertLessEqual(m["weighted_mrr_strict"]["mean"], mrr + 1e-9)
            self.assertGreater(m["compute"]["updates"]["mean"], 0)
            s = r["seeds"][0]["methods"][method]
            # The weighted mean lies between the smallest and largest test set's.
            per = [x["mrr"] for x in s["per_test"]]
            self.assertGreaterEqual(s["weighted_mrr"], min(per) - 1e-9)
            self.assertLessEqual(s["weighted_mrr"], max(per) + 1e-9)
            # BWT from the per-test figures.
            bwt = sum(s["per_test"][j]["mrr"] - s["right_after"][j]["mrr"] for j in range(4)) / 4
            self.assertAlmostEqual(s["bwt"], bwt, places=9)
        self.assertAlmostEqual(r["seeds"][0]["methods"]["retrain"]["compute"]["updates_vs_retrain"], 1.0)
        # Retraining's count derived from a full pass is its measured count.
        self.assertEqual(r["retrain_updates_source"], "measured")
        measured = r["seeds"][0]["methods"]["retrain"]["compute"]["updates"]
        self.assertAlmostEqual(r["retrain_updates_derived"] / measured, 1.0, places=9)

    def test_a_folder_of_another_layout_is_refused(self):
        with tempfile.TemporaryDirectory() as d:
            rc, _, err = run("--data", d)
            self.assertNotEqual(rc, 0)
            self.assertIn("no snapshot folders", err)
            for i in (0, 2):
                os.makedirs(os.path.join(d, str(i)))
                for name in ("train.txt", "valid.txt", "test.txt"):
                    write(os.path.join(d, str(i), name), [["a", "r", "b"]])
            rc, _, err = run("--data", d)
            self.assertNotEqual(rc, 0)
            self.assertIn("1 is missing", err)
            os.makedirs(os.path.join(d, "1"))
            write(os.path.join(d, "1", "train.txt"), [["a", "r", "c"]])
            rc, _, err = run("--data", d)
            self.assertNotEqual(rc, 0)
            self.assertIn("has no valid.txt", err)
            rc, _, err = run("--data", d, "--methods", "online,nope")
            self.assertNotEqual(rc, 0)
            self.assertIn("unknown method 'nope'", err)


if __name__ == "__main__":
    unittest.main(argv=[sys.argv[0]])
