#!/usr/bin/python3
"""schemas/*.request.json against a real robocsed: a request the schema accepts
is one the daemon decodes, and at the edges (nil for an optional key, strings
at their byte limits in 1- to 4-byte characters) both say the same.

    /usr/bin/python3 tests/python/schema_test.py BIN_DIR SOURCE_DIR

Needs Debian's python3-jsonschema (tools/setup).
"""

import json
import os
import sys
import time
import unittest

import msgpack
import zmq
from jsonschema import Draft202012Validator

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from daemon import Daemon  # noqa: E402

SCHEMAS = os.path.join(SOURCE_DIR, "schemas")
# The codes of a request refused while decoding; any other reply (ok, or
# not_ready, unknown_entity... after decoding) means the daemon accepted it.
DECODE_ERRORS = ("bad_request", "too_large", "unknown_op")


def schema(op: str) -> Draft202012Validator:
    with open(os.path.join(SCHEMAS, f"{op}.request.json"), encoding="utf-8") as f:
        s = json.load(f)
    Draft202012Validator.check_schema(s)
    return Draft202012Validator(s)


def as_json(value):
    """msgpack bin has no JSON form; the schemas call it a string (contentMediaType octet-stream)."""
    if isinstance(value, bytes):
        return value.decode("latin-1")
    if isinstance(value, dict):
        return {k: as_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [as_json(v) for v in value]
    return value


def utf8(s: str) -> int:
    return len(s.encode("utf-8"))


class WithDaemon(unittest.TestCase):
    """A real robocsed started with DAEMON_ARGS for the class, and a REQ socket to it."""
    DAEMON_ARGS: tuple = ()

    @classmethod
    def setUpClass(cls):
        cls.daemon = Daemon(BIN_DIR, *cls.DAEMON_ARGS).start()
        cls.ctx = zmq.Context()
        cls.sock = cls.ctx.socket(zmq.REQ)
        cls.sock.setsockopt(zmq.LINGER, 0)
        cls.sock.setsockopt(zmq.RCVTIMEO, 10000)
        cls.sock.connect(cls.daemon.endpoint)

    @classmethod
    def tearDownClass(cls):
        cls.sock.close()
        cls.ctx.term()
        cls.daemon.kill()
        cls.daemon.tmp.cleanup()

    def call(self, request: dict) -> dict:
        self.sock.send(msgpack.packb(request, use_bin_type=True))
        return msgpack.unpackb(self.sock.recv(), raw=False)


class SchemasAgreeWithTheDaemon(WithDaemon):
    # No trainer: model ops answer not_ready once a request has decoded.
    DAEMON_ARGS = ("--train", "false")

    @classmethod
    def setUpClass(cls):
        super().setUpClass()
        cls.validators = {op: schema(op) for op in
                          ("ping", "observe", "query", "score", "snapshots", "export", "restore", "stats")}

    def daemon_accepts(self, request: dict) -> bool:
        reply = self.call(request)
        if reply["ok"]:
            return True
        return reply["error"]["code"] not in DECODE_ERRORS

    def schema_accepts(self, request: dict) -> bool:
        return self.validators[request["op"]].is_valid(as_json(request))

    def agree(self, request: dict, accepted: bool, what: str):
        with self.subTest(what):
            self.assertEqual(self.schema_accepts(request), accepted, f"schema on {what}")
            self.assertEqual(self.daemon_accepts(request), accepted, f"daemon on {what}")

    def test_nil_counts_as_absent_in_schema_and_daemon(self):
        q = {"op": "query", "h": "mug", "r": "atLocation"}
        self.agree({**q, "t": None}, True, "query t nil")
        self.agree({**q, "t": None, "k": None, "version": None, "exclude_known": None, "id": None}, True,
                   "query every optional key nil")
        self.agree({"op": "query", "h": None, "r": "atLocation", "t": "kitchen"}, True, "query h nil")
        self.agree({"op": "query", "h": "mug", "r": None, "t": "kitchen"}, True, "query r nil")
        self.agree({"op": "query", "h": None, "r": None, "t": "kitchen"}, False, "query h and r nil")
        self.agree({"op": "query", "h": "mug", "r": "atLocation", "t": "kitchen"}, False, "query none missing")
        self.agree({**q, "k": 0}, False, "query k 0")
        self.agree({**q, "k": 1001}, False, "query k over max_k")
        self.agree({"op": "observe", "triples": [["mug", "atLocation", "kitchen"]], "env": None,
                    "source": None, "time": None, "batch_id": None}, True, "observe optional keys nil")
        self.agree({"op": "observe", "triples": None}, False, "observe triples nil (required)")
        self.agree({"op": "score", "triples": [["mug", "atLocation", "kitchen"]], "version": None}, True,
                   "score version nil")
        self.agree({"op": "export", "version": None}, True, "export version nil")
        self.agree({"op": "restore", "data": None}, False, "restore data nil (required)")
        self.agree({"op": "restore"}, False, "restore without data")
        self.agree({"op": "restore", "data": b"not a snapshot file"}, True, "restore of a damaged file decodes")
        for op in ("ping", "snapshots", "stats"):
            self.agree({"op": op, "id": None}, True, f"{op} id nil")
        self.agree({"op": "ping", "extra": None}, False, "an unknown key, even nil")

    def test_byte_limits_in_schema_and_daemon(self):
        # id: 256 bytes; a character is 1 to 4 bytes.
        for ch in ("a", "\u00e9", "\u20ac", "\U0001f600"):
            n = 256 // utf8(ch)
            self.agree({"op": "ping", "id": ch * n}, True, f"id of {n} x U+{ord(ch):04X}")
            self.agree({"op": "ping", "id": ch * (n + 1)}, False, f"id of {n + 1} x U+{ord(ch):04X}")
        self.assertEqual(utf8("\u00e9" * 200), 400)
        self.agree({"op": "ping", "id": "\u00e9" * 200}, False, "id of 200 x e-acute (400 bytes)")
        # Names: 1024 bytes.
        for ch in ("a", "\u00e9", "\u20ac", "\U0001f600"):
            n = 1024 // utf8(ch)
            ok = {"op": "query", "h": ch * n, "r": "atLocation"}
            self.agree(ok, True, f"name of {n} x U+{ord(ch):04X}")
            self.agree({**ok, "h": ch * (n + 1)}, False, f"name of {n + 1} x U+{ord(ch):04X}")
        self.agree({"op": "query", "h": "mug\u0007", "r": "atLocation"}, False, "a control character in a name")
        self.agree({"op": "query", "h": "", "r": "atLocation"}, False, "an empty name")
        self.agree({"op": "observe", "triples": [["a", "b", "c"]], "env": "", "source": ""}, True,
                   "empty env and source")
        self.agree({"op": "observe", "triples": [["a", "b", "c"]], "env": "\u00e9" * 129}, False,
                   "env of 258 bytes")
        self.agree({"op": "observe", "triples": [["a", "b", "c"]], "batch_id": ""}, False, "empty batch_id")

    def test_the_schema_is_never_looser_than_the_daemon(self):
        # Strings mixing character widths: the schema's character counts
        # cannot express the byte limit exactly, and it errs on the safe side.
        mixed = "a" * 1000 + "\u00e9" * 10  # 1020 bytes
        request = {"op": "query", "h": mixed, "r": "atLocation"}
        self.assertFalse(self.schema_accepts(request))
        self.assertTrue(self.daemon_accepts(request))
        over = "a" * 1000 + "\u00e9" * 13  # 1026 bytes, 1013 characters
        request = {"op": "query", "h": over, "r": "atLocation"}
        self.assertFalse(self.schema_accepts(request))
        self.assertFalse(self.daemon_accepts(request))

    def test_restore_reply_schema_says_created_unix_ms_is_kept(self):
        with open(os.path.join(SCHEMAS, "restore.reply.json"), encoding="utf-8") as f:
            reply = json.load(f)
        self.assertIn("created_unix_ms", reply["properties"]["version"]["description"])


class RepliesMatchTheirSchemas(WithDaemon):
    """Every reply of a training robocsed, ok or error, is valid against
    schemas/<op>.reply.json or error.reply.json: a client that validates the
    replies it gets (additionalProperties false) accepts all of them."""

    DAEMON_ARGS = ("--dim", "16", "--publish-every-seconds", "0.1")

    def validate(self, request: dict, reply: dict):
        name = f"{request['op']}.reply.json" if reply.get("ok") else "error.reply.json"
        with open(os.path.join(SCHEMAS, name), encoding="utf-8") as f:
            s = json.load(f)
        errors = [f"{'/'.join(map(str, e.absolute_path))}: {e.message}"
                  for e in Draft202012Validator(s).iter_errors(as_json(reply))]
        self.assertEqual(errors, [], f"{name} on the reply to {request['op']}")

    def test_every_reply_is_valid_against_its_schema(self):
        triples = [["mug", "atLocation", "kitchen"], ["plate", "atLocation", "kitchen"],
                   ["towel", "atLocation", "bathroom"], ["mug", "hasAffordance", "fill"]]
        # Before the first model: not_ready errors.
        for request in ({"op": "ping"}, {"op": "snapshots"}, {"op": "stats"},
                        {"op": "query", "h": "mug", "r": "atLocation"}):
            self.validate(request, self.call(request))
        observe = {"op": "observe", "triples": triples, "source": "schema-test", "batch_id": "1"}
        self.validate(observe, self.call(observe))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.call({"op": "query", "h": "mug", "r": "atLocation"}).get("ok"):
                break
            time.sleep(0.05)
        requests = [
            {"op": "ping", "id": "p"},
            observe,  # a duplicate batch
            {"op": "query", "h": "mug", "r": "atLocation", "k": 3},
            {"op": "query", "r": "atLocation", "t": "kitchen", "missing": "h", "exclude_known": True},
            {"op": "query", "h": "mug", "t": "kitchen", "missing": "r"},
            {"op": "score", "triples": triples},
            {"op": "snapshots"},
            {"op": "stats"},
            {"op": "query", "h": "spaceship", "r": "atLocation"},
            {"op": "query", "h": "mug", "r": "atLocation", "version": 999999},
            {"op": "query", "h": "mug", "r": "atLocation", "k": 0},
            {"op": "fly"},
        ]
        for request in requests:
            with self.subTest(op=request["op"]):
                self.validate(request, self.call(request))
        exported = self.call({"op": "export"})
        self.validate({"op": "export"}, exported)
        restore = {"op": "restore", "data": exported["data"]}
        self.validate(restore, self.call(restore))
        snapshots = self.call({"op": "snapshots"})
        self.validate({"op": "snapshots"}, snapshots)
        # The trainer's own snapshots say how far they have been trained.
        # The trainer's own snapshots say how far they have been trained, and
        # with what loss; stats reports the served model's.
        trained = [s for s in snapshots["snapshots"] if s["steps"] > 0 and s["version"] != snapshots["latest"]]
        self.assertTrue(trained)
        for s in trained:
            self.assertGreater(s["passes"], 0)
            self.assertIsInstance(s["loss"], float)
            self.assertGreater(s["loss"], 0)
        self.assertIsInstance(self.call({"op": "stats"})["training_loss"], float)


if __name__ == "__main__":
    unittest.main(argv=sys.argv[:1], verbosity=2)
