"""A small Python client for robocsed (protocol v1: ZeroMQ + msgpack).

One method per op of schemas/protocol.md. Every request has a timeout; a
request that gets no reply is retried the Lazy Pirate way (close the socket,
reconnect, send again) and, after the last retry, raises Unavailable. A
batch of observations always carries a (source, batch_id) pair, so a retried
`observe` is acknowledged again by the daemon, never stored twice.

Several endpoints (a fleet of daemons serving the same versions): give a
comma-separated string or a list,

    Client("tcp://10.0.0.1:5555,tcp://10.0.0.2:5555")
    Client(["tcp://10.0.0.1:5555", "tcp://10.0.0.2:5555"])

Requests go to one endpoint at a time, the first to begin with, and stay
with the one that last answered (`endpoint`). An attempt with no reply
within the timeout moves to the next endpoint, round robin; a request makes
max(retries + 1, number of endpoints) attempts, so each endpoint is tried
at least once, and Unavailable names the endpoints tried. An observe, query
or score answered `unavailable` or `not_ready` also moves to the next
endpoint; once every endpoint answered so (or the attempts are spent) the
last such error is raised. Observe sends the same (source, batch_id) on
every attempt, so a batch that reaches two nodes is stored once. With
several endpoints the client also records the highest snapshot version a
query or score was answered from (`highest_version`) and sends it as
`min_version` in each query and score that pins no `version` and gives no
`min_version`: a node still serving an older snapshot answers `not_ready`
and the next one is asked, so versions never go backwards. One endpoint
behaves as before: nothing is added, error replies are raised at once.

Needs Debian's python3-zmq and python3-msgpack: run with /usr/bin/python3.

Against a daemon with CurveZMQ on, pass its public key and this client's key
pair file (written by `robocse keygen`):

    Client("tcp://daemon:5555", server_key="...", key_file="robot1.key")

    from robocse_client import Client
    with Client("tcp://127.0.0.1:5555") as c:
        c.observe([("mug", "atLocation", "countertop")], env="house1_kitchen")
        for r in c.query(h="mug", r="atLocation", k=3).results:
            print(r.name, r.confidence)
"""

from __future__ import annotations

import itertools
import os
import socket
import uuid
from dataclasses import dataclass, field
from typing import Any, Iterable, Optional, Sequence

import msgpack
import zmq

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"


class RobocseError(Exception):
    """The daemon answered with an error: `code` is a stable code of schemas/errors.md."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message


class Unavailable(RobocseError):
    """No reply within the timeout, after every retry."""

    def __init__(self, message: str):
        super().__init__("unavailable", message)


@dataclass(frozen=True)
class Completion:
    name: str
    score: float
    confidence: float          # sigmoid(score), kept for v1 clients
    probability: float = 0.0   # P(this answer | query) among every candidate (calibrated)


@dataclass(frozen=True)
class QueryResult:
    version: int
    results: list[Completion]


@dataclass(frozen=True)
class ObserveResult:
    accepted: int
    seq: int
    duplicate: bool = False


@dataclass(frozen=True)
class SnapshotInfo:
    version: int
    meta: dict[str, Any] = field(default_factory=dict)


def read_key_file(path: str) -> tuple[str, str]:
    """The (public, secret) Z85 keys of a `robocse keygen` file.

    Refuses a file that others may access, as the daemon does."""
    if os.stat(path).st_mode & 0o007:
        raise ValueError(f"key file {path} holds a secret key but others may access it; run: chmod 600 {path}")
    keys: dict[str, str] = {}
    with open(path, encoding="ascii") as f:
        for n, line in enumerate(f, 1):
            words = line.split()
            if not words or words[0].startswith("#"):
                continue
            name, _, value = line.partition(":")
            value = value.split()[0] if value.split() else ""
            if name.strip() not in ("public", "secret") or len(value) != 40:
                raise ValueError(f"key file {path} line {n}: expected 'public: KEY' or 'secret: KEY'")
            keys[name.strip()] = value
    if "secret" not in keys:
        raise ValueError(f"key file {path} has no 'secret:' line")
    public = zmq.curve_public(keys["secret"].encode()).decode()
    if keys.get("public", public) != public:
        raise ValueError(f"key file {path}: the public key does not belong to the secret key")
    return public, keys["secret"]


def split_endpoints(endpoints: str | Sequence[str]) -> list[str]:
    """The endpoints of a comma-separated string or a list, spaces around each dropped.

    Raises ValueError for an empty list or an empty entry."""
    items = endpoints.split(",") if isinstance(endpoints, str) else list(endpoints)
    out = [e.strip() for e in items]
    if not any(out):
        raise ValueError("the endpoint is empty")
    if not all(out):
        raise ValueError(f"the endpoint list {endpoints!r} has an empty entry")
    return out


# The error codes that, with several endpoints, send these ops on to the next node.
_FAILOVER_OPS = ("observe", "query", "score")
_FAILOVER_CODES = ("unavailable", "not_ready")


class Client:
    """A connection to one daemon, or to the first answering one of several.

    Not thread-safe: use one Client per thread."""

    def __init__(self, endpoint: str | Sequence[str] = DEFAULT_ENDPOINT, timeout: float = 2.5, retries: int = 3,
                 source: Optional[str] = None, context: Optional[zmq.Context] = None,
                 server_key: Optional[str] = None, key_file: Optional[str] = None):
        """`endpoint`: one endpoint, several separated by commas, or a list
        of them. `server_key` (the daemon's Z85 public key) and `key_file`
        (this client's key pair) turn on CurveZMQ; give both or neither."""
        if (server_key is None) != (key_file is None):
            raise ValueError("CurveZMQ needs both server_key and key_file")
        self.endpoints = split_endpoints(endpoint)
        self._current = 0
        # The highest version a query or score reply came from (several endpoints only).
        self.highest_version: Optional[int] = None
        self._server_key = server_key
        self._keys = read_key_file(key_file) if key_file else None
        self.timeout_ms = int(timeout * 1000)
        self.retries = retries
        self.source = source or f"{socket.gethostname()}-{os.getpid()}"
        self._ctx = context or zmq.Context.instance()
        self._ids = itertools.count(1)
        self._batch_prefix = uuid.uuid4().hex[:12]
        self._batches = itertools.count(1)
        self._sock: Optional[zmq.Socket] = None

    @property
    def endpoint(self) -> str:
        """The endpoint the next request goes to: the one that answered last."""
        return self.endpoints[self._current]

    # -- plumbing -----------------------------------------------------------

    def _connect(self) -> zmq.Socket:
        s = self._ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        if self._server_key is not None and self._keys is not None:
            s.curve_serverkey = self._server_key.encode()
            s.curve_publickey = self._keys[0].encode()
            s.curve_secretkey = self._keys[1].encode()
        s.connect(self.endpoint)  # the current endpoint
        return s

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def call(self, op: str, **fields: Any) -> dict[str, Any]:
        """Sends one request and returns the reply map; raises RobocseError on an error reply.

        With several endpoints, fails over and adds min_version as the module docstring says."""
        fleet = len(self.endpoints) > 1
        if (fleet and op in ("query", "score") and self.highest_version is not None
                and fields.get("version") is None and fields.get("min_version") is None):
            fields["min_version"] = self.highest_version
        request = {"op": op, "id": next(self._ids)}
        request.update({k: v for k, v in fields.items() if v is not None})
        payload = msgpack.packb(request, use_bin_type=True)  # one payload: the same batch_id on every attempt
        attempts = max(self.retries + 1, len(self.endpoints))
        tried: list[str] = []
        silent: list[str] = []
        refused: set[int] = set()
        last_refusal: Optional[RobocseError] = None
        for attempt in range(attempts):
            endpoint = self.endpoint
            if endpoint not in tried:
                tried.append(endpoint)
            if self._sock is None:
                self._sock = self._connect()
            self._sock.send(payload)
            if not self._sock.poll(self.timeout_ms, zmq.POLLIN):
                # Lazy Pirate: the REQ socket is stuck waiting for a reply; drop it and start over,
                # on the next endpoint when there are several.
                if endpoint not in silent:
                    silent.append(endpoint)
                self._move_on()
                continue
            if endpoint in silent:
                silent.remove(endpoint)
            reply = msgpack.unpackb(self._sock.recv(), raw=False)
            if reply.get("id") not in (None, request["id"]):
                # A late reply to an earlier attempt cannot reach a fresh REQ socket; be strict.
                raise RobocseError("internal", f"reply id {reply.get('id')} != request id {request['id']}")
            if reply.get("ok", False):
                if fleet and op in ("query", "score") and isinstance(reply.get("version"), int):
                    self.highest_version = max(self.highest_version or 0, reply["version"])
                return reply
            err = reply.get("error") or {}
            code, message = err.get("code", "internal"), err.get("message", "no message")
            if not (fleet and op in _FAILOVER_OPS and code in _FAILOVER_CODES):
                raise RobocseError(code, message)
            last_refusal = RobocseError(code, f"{message} (from {endpoint})")
            refused.add(self._current)
            self._move_on()
            if len(refused) == len(self.endpoints):
                break
        if last_refusal is not None:
            if silent:
                raise RobocseError(last_refusal.code, f"{last_refusal.message}; no reply from {', '.join(silent)}")
            raise last_refusal
        raise Unavailable(f"no reply from {', '.join(tried)} after {attempts} attempts "
                          f"of {self.timeout_ms} ms each")

    def _move_on(self) -> None:
        """Drops the socket; the next attempt goes to the next endpoint (the same one when there is one)."""
        self.close()
        self._current = (self._current + 1) % len(self.endpoints)

    # -- ops ----------------------------------------------------------------

    def ping(self) -> dict[str, Any]:
        return self.call("ping")

    def observe(self, triples: Iterable[Sequence[str]], env: Optional[str] = None,
                time: Optional[int] = None, batch_id: Optional[str] = None) -> ObserveResult:
        batch = [list(t) for t in triples]
        batch_id = batch_id or f"{self._batch_prefix}-{next(self._batches)}"
        r = self.call("observe", triples=batch, env=env, source=self.source, time=time, batch_id=batch_id)
        return ObserveResult(int(r["accepted"]), int(r["seq"]), bool(r.get("duplicate", False)))

    def query(self, h: Optional[str] = None, r: Optional[str] = None, t: Optional[str] = None,
              k: int = 10, version: Optional[int] = None, exclude_known: bool = False,
              min_version: Optional[int] = None) -> QueryResult:
        reply = self.call("query", h=h, r=r, t=t, k=k, version=version, exclude_known=exclude_known,
                          min_version=min_version)
        return QueryResult(int(reply["version"]),
                           [Completion(x["name"], float(x["score"]), float(x["confidence"]),
                                       float(x.get("probability", 0.0)))
                            for x in reply["results"]])

    def score(self, triples: Iterable[Sequence[str]], version: Optional[int] = None,
              min_version: Optional[int] = None) -> tuple[int, list[float]]:
        reply = self.call("score", triples=[list(t) for t in triples], version=version, min_version=min_version)
        return int(reply["version"]), [float(s) for s in reply["scores"]]

    def snapshots(self) -> list[SnapshotInfo]:
        reply = self.call("snapshots")
        return [SnapshotInfo(int(s["version"]), dict(s)) for s in reply["snapshots"]]

    def export(self, version: Optional[int] = None) -> tuple[int, bytes]:
        reply = self.call("export", version=version)
        return int(reply["version"]), bytes(reply["data"])

    def restore(self, data: bytes) -> int:
        return int(self.call("restore", data=data)["version"])

    def stats(self) -> dict[str, Any]:
        reply = self.call("stats")
        return {k: v for k, v in reply.items() if k not in ("ok", "id")}
