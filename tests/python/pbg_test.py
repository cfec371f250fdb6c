#!/usr/bin/python3
"""PyTorch-BigGraph checkpoints: `robocse embeddings --format pbg` read back
with h5py, and checkpoints written with h5py in PBG's layout imported by
`robocse import-model --pbg`, restored into a real robocsed and scored.
Scores are recomputed in NumPy the way PBG computes them:
dot(e_h, op_r(e_t)).

    /usr/bin/python3 tests/python/pbg_test.py BIN_DIR SOURCE_DIR
"""

import json
import os
import subprocess
import sys
import tempfile
import unittest

import h5py
import numpy as np

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(SOURCE_DIR, "examples", "python"))
from daemon import Daemon, wait_for  # noqa: E402
from robocse_client import Client  # noqa: E402

ROBOCSE = os.path.join(BIN_DIR, "robocse")
TRIPLES = [("mug", "atLocation", "kitchen"), ("mug", "hasMaterial", "ceramic"), ("plate", "atLocation", "kitchen"),
           ("plate", "hasMaterial", "ceramic"), ("towel", "atLocation", "bathroom"),
           ("towel", "hasMaterial", "fabric"), ("pillow", "atLocation", "bedroom"),
           ("pillow", "hasMaterial", "fabric"), ("mug", "hasAffordance", "fill"), ("plate", "hasAffordance", "wash"),
           ("tasse", "atLocation", "café")]


def run(*args, timeout=60):
    p = subprocess.run([ROBOCSE, *args], capture_output=True, text=True, timeout=timeout)
    return p.returncode, p.stdout, p.stderr


def pbg_operator(op, params, v):
    """PBG's operators (torchbiggraph/operators.py) applied to the vector v; the
    dynamic ones' parameters are given as one relation's slice, under their plural names."""
    if op == "linear":
        return params.get("linear_transformation", params.get("linear_transformations")) @ v
    if op == "diagonal":
        return params.get("diagonal", params.get("diagonals")) * v
    if op == "complex_diagonal":
        n = v.shape[0] // 2
        re, im = params["real"], params["imag"]
        return np.concatenate([v[:n] * re - v[n:] * im, v[:n] * im + v[n:] * re])
    raise ValueError(op)


def pbg_score(emb, op, params, h, t):
    """PBG's dot comparator on an edge (h, r, t): dot(e_h, op_r(e_t)), in float64."""
    e = emb.astype(np.float64)
    p = {k: v.astype(np.float64) for k, v in params.items()}
    return float(e[h] @ pbg_operator(op, p, e[t]))


def pbg_dynamic_scores(emb, op, lhs, rhs, h, t):
    """PBG's dynamic relations (torchbiggraph/model.py): a tail query (h, r, ?) scores
    dot(lhs_op_r(e_h), e_t), a head query (?, r, t) dot(e_h, rhs_op_r(e_t)). lhs and rhs
    are the relation's slices of the two operators' parameters."""
    e = emb.astype(np.float64)
    lo = {k: v.astype(np.float64) for k, v in lhs.items()}
    ro = {k: v.astype(np.float64) for k, v in rhs.items()}
    return float(pbg_operator(op, lo, e[h]) @ e[t]), float(e[h] @ pbg_operator(op, ro, e[t]))


def write_pbg(folder, names, rel_names, op, emb, rel_params, *, version=3, entity_type="all", global_emb=None,
              names_dir=None, config_overrides=None, dynamic=None):
    """A checkpoint as PBG's trainer writes it (checkpoint_storage.py, importers.py). With
    dynamic = {"lhs": {param: array}, "rhs": {...}} (arrays with a leading relation
    dimension), dynamic relations: one relations entry, the names in dynamic_rel_names.json."""
    os.makedirs(folder, exist_ok=True)
    names_dir = names_dir or folder
    os.makedirs(names_dir, exist_ok=True)
    config = {
        "entities": {entity_type: {"num_partitions": 1, "featurized": False, "dimension": None}},
        "relations": [{"name": n, "lhs": entity_type, "rhs": entity_type, "weight": 1.0, "operator": op,
                       "all_negs": False} for n in rel_names],
        "dimension": int(emb.shape[1]), "init_scale": 0.001, "max_norm": None,
        "global_emb": global_emb is not None, "comparator": "dot", "bias": False, "loss_fn": "softmax",
        "margin": 0.1, "regularization_coef": 0.0, "regularizer": "N3", "entity_path": names_dir,
        "edge_paths": ["/nowhere/edges"], "checkpoint_path": folder, "num_epochs": 10, "lr": 0.1,
        "dynamic_relations": dynamic is not None, "bucket_order": "inside_out", "workers": None,
    }
    if dynamic is not None:
        config["relations"] = [{"name": "all_edges", "lhs": entity_type, "rhs": entity_type, "operator": op}]
        with open(os.path.join(names_dir, "dynamic_rel_names.json"), "w") as f:
            json.dump(rel_names, f)
        with open(os.path.join(names_dir, "dynamic_rel_count.txt"), "w") as f:
            f.write(f"{len(rel_names)}\n")
    config.update(config_overrides or {})
    text = json.dumps(config, indent=4)
    with open(os.path.join(folder, "config.json"), "w") as f:
        f.write(text)
    with open(os.path.join(names_dir, f"entity_names_{entity_type}_0.json"), "w") as f:
        json.dump(names, f, indent=4)
    with open(os.path.join(names_dir, f"entity_count_{entity_type}_0.txt"), "w") as f:
        f.write(f"{len(names)}\n")
    meta = {"format_version": 1, "config/json": text, "iteration/num_epochs": 10}
    with h5py.File(os.path.join(folder, f"embeddings_{entity_type}_0.v{version}.h5"), "w") as hf:
        hf.attrs.update(meta)
        hf.create_dataset("embeddings", data=emb)
    with h5py.File(os.path.join(folder, f"model.v{version}.h5"), "w") as hf:
        hf.attrs.update(meta)
        g = hf.create_group("model", track_order=True)
        for i, params in enumerate(rel_params):
            for pname, value in params.items():
                ds = g.create_dataset(f"relations/{i}/operator/rhs/{pname}", data=value)
                ds.attrs["state_dict_key"] = f"rhs_operators.{i}.{pname}"
        for side, params in (dynamic or {}).items():
            for pname, value in params.items():
                ds = g.create_dataset(f"relations/0/operator/{side}/{pname}", data=value)
                ds.attrs["state_dict_key"] = f"{side}_operators.0.{pname}"
        if global_emb is not None:
            ds = g.create_dataset(f"entities/{entity_type}/global_embedding", data=global_emb)
            ds.attrs["state_dict_key"] = f"global_embs.emb_{entity_type}"
    with open(os.path.join(folder, "checkpoint_version.txt"), "w") as f:
        f.write(f"{version}\n")


def block_matrix(rng, d, real_dims):
    """A random dense matrix of robocse's block structure: real diagonal, then [[a, -b], [b, a]]."""
    a = np.zeros((d, d), dtype=np.float32)
    for i in range(real_dims):
        a[i, i] = rng.normal()
    for j in range(real_dims, d, 2):
        x, y = rng.normal(size=2).astype(np.float32)
        a[j, j], a[j, j + 1], a[j + 1, j], a[j + 1, j + 1] = x, -y, y, x
    return a


class PbgInterop(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory(prefix="robocse-pbg-")
        cls.daemon = Daemon(BIN_DIR).start()
        cls.client = Client(cls.daemon.endpoint, timeout=10)
        cls.tsv = os.path.join(cls.tmp.name, "train.tsv")
        with open(cls.tsv, "w") as f:
            for h, r, t in TRIPLES:
                f.write(f"{h}\t{r}\t{t}\n")

    @classmethod
    def tearDownClass(cls):
        cls.client.close()
        cls.daemon.kill()
        cls.daemon.tmp.cleanup()
        cls.tmp.cleanup()

    def path(self, *parts):
        return os.path.join(self.tmp.name, *parts)

    def restore(self, snapshot_file):
        with open(snapshot_file, "rb") as f:
            return self.client.restore(f.read())

    def daemon_scores(self, version, triples):
        v, scores = self.client.score(triples, version=version)
        self.assertEqual(v, version)
        return np.array(scores, dtype=np.float64)

    def daemon_both_scores(self, version, triples):
        """The score op's scores (tail queries) and head_scores (head queries)."""
        reply = self.client.call("score", triples=[list(t) for t in triples], version=version)
        self.assertEqual(reply["version"], version)
        return np.array(reply["scores"], dtype=np.float64), np.array(reply["head_scores"], dtype=np.float64)

    def test_export_is_read_by_h5py_and_its_scores_are_robocses(self):
        expected_op = {"analogy": "linear", "distmult": "diagonal", "complex": "complex_diagonal"}
        # Reciprocal relations (the default) are written as PBG's dynamic relations.
        for reciprocal in (False, True):
            for kind, op in expected_op.items():
                with self.subTest(kind=kind, reciprocal=reciprocal):
                    self.check_export(kind, op, reciprocal)

    def check_export(self, kind, op, reciprocal):
        tag = f"{kind}{'-reciprocal' if reciprocal else ''}"
        model = self.path(f"{tag}.model")
        code, _, err = run("train", "--train", self.tsv, "--out", model, "--kind", kind, "--dim", "10",
                           "--mode", "1vsall", "--epochs", "20", "--seed", "7", "--quiet",
                           *([] if reciprocal else ["--no-reciprocal"]))
        self.assertEqual(code, 0, err)
        out = self.path(f"{tag}.pbg")
        code, stdout, err = run("embeddings", "--model", model, "--out", out, "--format", "pbg")
        self.assertEqual(code, 0, err)
        self.assertIn(f"operator {op}", stdout)

        with open(os.path.join(out, "checkpoint_version.txt")) as f:
            self.assertEqual(f.read(), "1\n")
        with open(os.path.join(out, "config.json")) as f:
            config = json.load(f)
        self.assertEqual(config["comparator"], "dot")
        self.assertIs(config["global_emb"], False)
        self.assertIs(config["bias"], False)
        self.assertIs(config["dynamic_relations"], reciprocal)
        self.assertEqual(config["dimension"], 10)
        self.assertEqual(config["entities"], {"entity": {"num_partitions": 1, "featurized": False,
                                                         "dimension": None}})
        with open(os.path.join(out, "dynamic_rel_names.json")) as f:
            rel_names = json.load(f)
        self.assertEqual(sorted(rel_names), ["atLocation", "hasAffordance", "hasMaterial"])
        if reciprocal:
            self.assertEqual([r["name"] for r in config["relations"]], ["all_edges"])
            with open(os.path.join(out, "dynamic_rel_count.txt")) as f:
                self.assertEqual(f.read(), "3\n")
        else:
            self.assertEqual([r["name"] for r in config["relations"]], rel_names)
            self.assertFalse(os.path.exists(os.path.join(out, "dynamic_rel_count.txt")))
        self.assertEqual({r["operator"] for r in config["relations"]}, {op})
        with open(os.path.join(out, "entity_names_entity_0.json")) as f:
            names = json.load(f)
        with open(os.path.join(out, "entity_count_entity_0.txt")) as f:
            self.assertEqual(int(f.read()), len(names))
        self.assertEqual(len(names), 13)
        self.assertIn("café", names)

        with h5py.File(os.path.join(out, "embeddings_entity_0.v1.h5"), "r") as hf:
            self.assertEqual(hf.attrs["format_version"], 1)
            self.assertEqual(json.loads(hf.attrs["config/json"]), config)
            emb = hf["embeddings"][...]
        self.assertEqual(emb.shape, (len(names), 10))
        self.assertEqual(emb.dtype, np.float32)
        shapes = {"linear": {"linear_transformation": (10, 10)}, "diagonal": {"diagonal": (10,)},
                  "complex_diagonal": {"real": (5,), "imag": (5,)}}[op]
        plural = {"linear_transformation": "linear_transformations", "diagonal": "diagonals",
                  "real": "real", "imag": "imag"}
        # params[side][i]: relation i's operator of that side.
        params = {}
        with h5py.File(os.path.join(out, "model.v1.h5"), "r") as hf:
            self.assertEqual(hf.attrs["format_version"], 1)
            datasets = []
            hf["model"].visititems(lambda n, o: datasets.append(n) if isinstance(o, h5py.Dataset) else None)
            if reciprocal:
                self.assertEqual(sorted(datasets), sorted(f"relations/0/operator/{side}/{plural[p]}"
                                                          for side in ("lhs", "rhs") for p in shapes))
                for side in ("lhs", "rhs"):
                    params[side] = [{} for _ in range(3)]
                    for pname, shape in shapes.items():
                        ds = hf[f"model/relations/0/operator/{side}/{plural[pname]}"]
                        self.assertEqual(ds.shape, (3, *shape))
                        self.assertEqual(ds.dtype, np.float32)
                        self.assertEqual(ds.attrs["state_dict_key"], f"{side}_operators.0.{plural[pname]}")
                        for i in range(3):
                            params[side][i][pname] = ds[i]
            else:
                self.assertEqual(sorted(datasets), sorted(f"relations/{i}/operator/rhs/{p}"
                                                          for i in range(3) for p in shapes))
                params["rhs"] = []
                for i in range(3):
                    p = {}
                    for pname, shape in shapes.items():
                        ds = hf[f"model/relations/{i}/operator/rhs/{pname}"]
                        self.assertEqual(ds.shape, shape)
                        self.assertEqual(ds.dtype, np.float32)
                        self.assertEqual(ds.attrs["state_dict_key"], f"rhs_operators.{i}.{pname}")
                        p[pname] = ds[...]
                    params["rhs"].append(p)
        if op == "linear":
            # ANALOGY (d = 10): 6 real diagonal entries, then two 2x2 blocks [[a, -b], [b, a]]
            # (their transposes [[a, b], [-b, a]] for the dynamic operators).
            for side_params in params.values():
                for p in side_params:
                    a = p["linear_transformation"]
                    mask = np.zeros((10, 10), dtype=bool)
                    mask[np.arange(6), np.arange(6)] = True
                    for j in (6, 8):
                        mask[j:j + 2, j:j + 2] = True
                        self.assertEqual(a[j, j], a[j + 1, j + 1])
                        self.assertEqual(a[j, j + 1], -a[j + 1, j])
                    self.assertTrue(np.all(a[~mask] == 0))
                    self.assertTrue(np.any(a[6:, 6:][~np.eye(4, dtype=bool) & mask[6:, 6:]] != 0))

        # PBG's scores of every (h, r, t) from the h5 files equal robocsed's: the tail
        # query's (the score op's scores) and the head query's (head_scores).
        version = self.restore(model)
        idx = {n: i for i, n in enumerate(names)}
        triples = [(h, r, t) for h in names[:6] for r in rel_names for t in names[5:]]
        tails, heads = self.daemon_both_scores(version, triples)
        if reciprocal:
            pairs = [pbg_dynamic_scores(emb, op, params["lhs"][rel_names.index(r)],
                                        params["rhs"][rel_names.index(r)], idx[h], idx[t]) for h, r, t in triples]
            np.testing.assert_allclose(tails, [p[0] for p in pairs], rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(heads, [p[1] for p in pairs], rtol=1e-5, atol=1e-5)
            self.assertGreater(np.max(np.abs(tails - heads)), 0.01)  # two directions, two parameter sets
        else:
            mine = [pbg_score(emb, op, params["rhs"][rel_names.index(r)], idx[h], idx[t]) for h, r, t in triples]
            np.testing.assert_allclose(tails, mine, rtol=1e-5, atol=1e-5)
            np.testing.assert_array_equal(heads, tails)
        self.assertGreater(np.std(tails), 0.1)  # a trained model, not a constant

        # Imported back, the model is the one exported: the same tables, and the
        # same scores of both directions, bit for bit.
        back = self.path(f"{tag}.back.model")
        code, stdout, err = run("import-model", "--pbg", out, "--out", back)
        self.assertEqual(code, 0, err)
        self.assertIn(f"(kind {kind}{', reciprocal relations' if reciprocal else ''})", stdout)
        files = ["entities.npy", "relations.npy"] + (["inverse_relations.npy"] if reciprocal else [])
        arrays = []
        for m in (model, back):
            d = self.path(os.path.basename(m) + ".npy")
            code, _, err = run("embeddings", "--model", m, "--out", d)
            self.assertEqual(code, 0, err)
            arrays.append([np.load(os.path.join(d, f)) for f in files])
            with open(os.path.join(d, "relations.tsv")) as f:
                arrays[-1].append(f.read())
            with open(os.path.join(d, "entities.tsv")) as f:
                arrays[-1].append(f.read())
        for a, b in zip(*arrays):
            if isinstance(a, str):
                self.assertEqual(a, b)
            else:
                np.testing.assert_array_equal(a, b)
        back_tails, back_heads = self.daemon_both_scores(self.restore(back), triples)
        np.testing.assert_array_equal(back_tails, tails)
        np.testing.assert_array_equal(back_heads, heads)

    def test_import_of_pbg_layouts_restores_scores_and_keeps_training(self):
        rng = np.random.default_rng(11)
        names = [f"thing{i}" for i in range(9)]
        rel_names = ["on", "in", "near"]
        d = 10
        cases = {
            # A linear operator of ANALOGY's structure (d = 10: 6 real, 2 blocks), with a global embedding.
            "linear": ("analogy", [{"linear_transformation": block_matrix(rng, d, 6)} for _ in rel_names],
                       rng.normal(size=d).astype(np.float32)),
            "diagonal": ("distmult", [{"diagonal": rng.normal(size=d).astype(np.float32)} for _ in rel_names],
                         None),
            "complex_diagonal": ("complex", [{"real": rng.normal(size=d // 2).astype(np.float32),
                                              "imag": rng.normal(size=d // 2).astype(np.float32)}
                                             for _ in rel_names], None),
        }
        for op, (kind, rel_params, global_emb) in cases.items():
            with self.subTest(op=op):
                emb = rng.normal(size=(len(names), d)).astype(np.float32)
                folder = self.path(f"in-{op}")
                # The names live in the config's entity_path, as PBG's importers leave them.
                write_pbg(folder, names, rel_names, op, emb, rel_params, global_emb=global_emb,
                          names_dir=self.path(f"in-{op}-entities"))
                out = self.path(f"in-{op}.snap")
                code, stdout, err = run("import-model", "--pbg", folder, "--out", out)
                self.assertEqual(code, 0, err)
                self.assertIn("9 entities and 3 relations of dimension 10 written to", stdout)
                self.assertIn(f"(kind {kind})", stdout)
                version = self.restore(out)
                effective = emb + global_emb if global_emb is not None else emb
                triples = [(h, r, t) for h in names for r in rel_names for t in names]
                mine = [pbg_score(effective, op, rel_params[rel_names.index(r)], names.index(h), names.index(t))
                        for h, r, t in triples]
                np.testing.assert_allclose(self.daemon_scores(version, triples), mine, rtol=1e-5, atol=1e-5)

        # The daemon keeps training the imported model on what it observes next.
        restored = self.client.snapshots()[-1].version
        self.client.observe([("thing1", "on", "thing2"), ("newthing", "near", "thing3")])
        latest = wait_for(lambda: [s for s in self.client.snapshots() if s.version > restored], timeout=60)
        self.assertTrue(latest, "no snapshot was published after the observations")
        _, scores = self.client.score([("newthing", "near", "thing3")])
        self.assertTrue(np.isfinite(scores[0]))

    def test_import_of_dynamic_relations_gives_reciprocal_relations(self):
        # PBG's dynamic relations hold a left-hand and a right-hand operator per relation:
        # robocse's reciprocal relations, tail queries through lhs, head queries through rhs.
        rng = np.random.default_rng(13)
        names = [f"item{i}" for i in range(8)]
        rel_names = ["on", "in", "near", "under"]
        d, n = 10, len(rel_names)

        def side(op):
            if op == "linear":
                return {"linear_transformations": np.stack([block_matrix(rng, d, 6) for _ in range(n)])}
            if op == "diagonal":
                return {"diagonals": rng.normal(size=(n, d)).astype(np.float32)}
            return {"real": rng.normal(size=(n, d // 2)).astype(np.float32),
                    "imag": rng.normal(size=(n, d // 2)).astype(np.float32)}

        for op, kind in (("linear", "analogy"), ("diagonal", "distmult"), ("complex_diagonal", "complex")):
            with self.subTest(op=op):
                emb = rng.normal(size=(len(names), d)).astype(np.float32)
                ops = {"lhs": side(op), "rhs": side(op)}
                folder = self.path(f"dyn-{op}")
                write_pbg(folder, names, rel_names, op, emb, [], dynamic=ops)
                out = self.path(f"dyn-{op}.snap")
                code, stdout, err = run("import-model", "--pbg", folder, "--out", out)
                self.assertEqual(code, 0, err)
                self.assertIn(f"8 entities and 4 relations of dimension 10 written to {out} "
                              f"(kind {kind}, reciprocal relations)", stdout)
                version = self.restore(out)
                triples = [(h, r, t) for h in names for r in rel_names for t in names]
                tails, heads = self.daemon_both_scores(version, triples)
                pairs = []
                for h, r, t in triples:
                    i = rel_names.index(r)
                    lhs = {k: v[i] for k, v in ops["lhs"].items()}
                    rhs = {k: v[i] for k, v in ops["rhs"].items()}
                    pairs.append(pbg_dynamic_scores(emb, op, lhs, rhs, names.index(h), names.index(t)))
                np.testing.assert_allclose(tails, [p[0] for p in pairs], rtol=1e-5, atol=1e-5)
                np.testing.assert_allclose(heads, [p[1] for p in pairs], rtol=1e-5, atol=1e-5)
                snap = [s for s in self.client.snapshots() if s.version == version][0]
                self.assertIs(snap.meta["reciprocal"], True)

        # Refusals particular to dynamic relations.
        emb = rng.normal(size=(len(names), d)).astype(np.float32)

        def count_mismatch(folder):
            write_pbg(folder, names, rel_names, "diagonal", emb, [], dynamic={"lhs": side("diagonal"),
                                                                              "rhs": side("diagonal")})
            with open(os.path.join(folder, "dynamic_rel_count.txt"), "w") as f:
                f.write("5\n")

        def one_side(folder):
            write_pbg(folder, names, rel_names, "diagonal", emb, [], dynamic={"lhs": side("diagonal")})

        def wrong_leading(folder):
            ops = {"lhs": side("diagonal"), "rhs": side("diagonal")}
            ops["rhs"]["diagonals"] = ops["rhs"]["diagonals"][:3]
            write_pbg(folder, names, rel_names, "diagonal", emb, [], dynamic=ops)

        for make, expected in {count_mismatch: ["dynamic_rel_count.txt says 5 relations", "names 4"],
                               one_side: ["no dataset model/relations/0/operator/rhs/diagonals"],
                               wrong_leading: ["relations/0/operator/rhs/diagonals has shape (3, 10), "
                                               "expected (4, 10)"]}.items():
            with self.subTest(case=make.__name__):
                self.check_refused(f"dyn-bad-{make.__name__}", make, expected)

    def test_refusals_say_why_and_write_nothing(self):
        rng = np.random.default_rng(5)
        names = ["a", "b", "c", "d"]
        rel_names = ["r0", "r1"]
        d = 6  # ANALOGY: 4 real, 1 block

        def good_linear():
            return [{"linear_transformation": block_matrix(rng, d, 4)} for _ in rel_names]

        def emb():
            return rng.normal(size=(len(names), d)).astype(np.float32)

        def non_block(folder):
            params = good_linear()
            params[1]["linear_transformation"][0, 3] = 0.5
            write_pbg(folder, names, rel_names, "linear", emb(), params)

        def translation(folder):
            write_pbg(folder, names, rel_names, "translation", emb(),
                      [{"translation": rng.normal(size=d).astype(np.float32)} for _ in rel_names])

        def truncated(folder):
            write_pbg(folder, names, rel_names, "linear", emb(), good_linear())
            path = os.path.join(folder, "embeddings_all_0.v3.h5")
            with open(path, "rb") as f:
                data = f.read()
            with open(path, "wb") as f:
                f.write(data[: len(data) // 2])

        def garbage(folder):
            write_pbg(folder, names, rel_names, "linear", emb(), good_linear())
            with open(os.path.join(folder, "model.v3.h5"), "wb") as f:
                f.write(b"this is no HDF5 file" * 40)

        def cos(folder):
            write_pbg(folder, names, rel_names, "linear", emb(), good_linear(),
                      config_overrides={"comparator": "cos"})

        def partitions(folder):
            write_pbg(folder, names, rel_names, "linear", emb(), good_linear(),
                      config_overrides={"entities": {"all": {"num_partitions": 4}}})

        def nan(folder):
            e = emb()
            e[2, 1] = np.nan
            write_pbg(folder, names, rel_names, "linear", e, good_linear())

        def wrong_count(folder):
            write_pbg(folder, names, rel_names, "linear", emb()[:3], good_linear())

        def wrong_shape(folder):
            params = good_linear()
            params[0]["linear_transformation"] = params[0]["linear_transformation"][:, :4]
            write_pbg(folder, names, rel_names, "linear", emb(), params)

        def lhs_operator(folder):
            write_pbg(folder, names, rel_names, "linear", emb(), good_linear())
            with h5py.File(os.path.join(folder, "model.v3.h5"), "a") as hf:
                hf.create_dataset("model/relations/0/operator/lhs/linear_transformation",
                                  data=np.eye(d, dtype=np.float32))

        def duplicate_names(folder):
            write_pbg(folder, ["a", "b", "a", "d"], rel_names, "linear", emb(), good_linear())

        cases = {
            non_block: ["relation 'r1' (#1)", "entry (0, 3) = 0.5 lies outside the block-diagonal structure",
                        "cannot be imported exactly"],
            translation: ["relation 'r0' (#0) uses operator 'translation'"],
            truncated: ["corruption", "embeddings_all_0.v3.h5"],
            garbage: ["corruption", "model.v3.h5 is not an HDF5 file"],
            cos: ["comparator 'cos' is not supported"],
            partitions: ["4 partitions"],
            nan: ["non-finite"],
            wrong_count: ["holds 3 rows but", "names 4 entities"],
            wrong_shape: ["relations/0/operator/rhs/linear_transformation has shape (6, 4), expected (6, 6)"],
            lhs_operator: ["model/relations/0/operator/lhs/linear_transformation", "does not read"],
            duplicate_names: ["name 'a' appears twice"],
        }
        for make, expected in cases.items():
            with self.subTest(case=make.__name__):
                self.check_refused(f"bad-{make.__name__}", make, expected)

    def check_refused(self, name, make, expected):
        """make(folder) writes a checkpoint import-model must refuse, saying every
        text of `expected`, writing no file and leaving an existing --out file as it was."""
        folder = self.path(name)
        make(folder)
        out = self.path(f"{name}.snap")
        code, stdout, err = run("import-model", "--pbg", folder, "--out", out)
        self.assertEqual(code, 1, stdout + err)
        for text in expected:
            self.assertIn(text, err)
        self.assertFalse(os.path.exists(out))
        with open(out, "wb") as f:
            f.write(b"earlier")
        code, _, _ = run("import-model", "--pbg", folder, "--out", out)
        self.assertEqual(code, 1)
        with open(out, "rb") as f:
            self.assertEqual(f.read(), b"earlier")
        self.assertEqual([n for n in os.listdir(self.tmp.name) if n.startswith(f"{name}.snap")], [f"{name}.snap"])


if __name__ == "__main__":
    unittest.main(argv=sys.argv[:1], verbosity=2)
