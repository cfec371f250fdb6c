#!/usr/bin/python3
"""Household simulator: a robot walks through the rooms of one house after
another and reports what it sees as triples, each tagged with the room it
was seen in (`env`, e.g. `house3_kitchen`).

The world (examples/household/world.json) says which objects occur in which
room types, where they stand, what they are made of and what can be done
with them. Each house draws its own furnishing from it; the robot's
perception is noisy (`--noise`: the share of observations whose tail is
replaced by a wrong entity of the same kind).

    simulate.py --houses 20 --out household.tsv          # write head, relation, tail, env
    simulate.py --connect tcp://127.0.0.1:5555 --rate 200 # stream to a running robocsed

Relations: inRoom (object -> room type), atLocation (object -> furniture or
place), hasMaterial, hasAffordance. Deterministic for a given --seed.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
WORLD = HERE / "world.json"


def load_world(path: Path = WORLD) -> dict:
    with open(path) as f:
        return json.load(f)


def weighted(rng: random.Random, weights: dict[str, float]) -> str:
    names = list(weights)
    return rng.choices(names, weights=[weights[n] for n in names])[0]


class House:
    """One house: for every room, the objects in it and where each one stands and what it is made of."""

    def __init__(self, world: dict, index: int, rng: random.Random):
        self.index = index
        self.rooms: dict[str, list[tuple[str, str, str]]] = {}
        for room in world["rooms"]:
            present = []
            for name, obj in world["objects"].items():
                if rng.random() < obj["rooms"].get(room, 0.0):
                    present.append((name, weighted(rng, obj["locations"]), weighted(rng, obj["materials"])))
            self.rooms[room] = present


def room_observations(world: dict, house: House, room: str, rng: random.Random, noise: float):
    """The triples a robot reports on one visit to one room: a list of (h, r, t)."""
    objs = world["objects"]
    all_locations = sorted({l for o in objs.values() for l in o["locations"]})
    all_materials = sorted({m for o in objs.values() for m in o["materials"]})
    all_affordances = sorted({a for o in objs.values() for a in o["affordances"]})

    def noisy(tail: str, pool: list[str]) -> str:
        return rng.choice(pool) if rng.random() < noise else tail

    out = []
    for name, location, material in house.rooms[room]:
        if rng.random() < 0.15:  # not seen on this visit
            continue
        out.append((name, "inRoom", noisy(room, world["rooms"])))
        out.append((name, "atLocation", noisy(location, all_locations)))
        if rng.random() < 0.6:
            out.append((name, "hasMaterial", noisy(material, all_materials)))
        for a in objs[name]["affordances"]:
            if rng.random() < 0.5:  # the robot tries some interactions per visit
                out.append((name, "hasAffordance", noisy(a, all_affordances)))
    rng.shuffle(out)
    return out


def episodes(world: dict, houses: int, seed: int, noise: float, visits: int, first_house: int = 1):
    """Yields (env, triples) for each room visit, house after house (forever when houses == 0)."""
    rng = random.Random(seed)
    h = first_house
    while houses == 0 or h < first_house + houses:
        house = House(world, h, rng)
        for _ in range(visits):
            for room in world["rooms"]:
                yield f"house{h}_{room}", room_observations(world, house, room, rng, noise)
        h += 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--houses", type=int, default=20, help="houses to explore (0 = forever); default 20")
    ap.add_argument("--visits", type=int, default=2, help="visits to each room of a house; default 2")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--noise", type=float, default=0.02, help="share of misperceived tails; default 0.02")
    ap.add_argument("--out", help="write head<TAB>relation<TAB>tail<TAB>env lines to this file ('-': stdout)")
    ap.add_argument("--connect", help="stream each room visit as one observe batch to this endpoint")
    ap.add_argument("--rate", type=float, default=0, help="observations per second when streaming (0 = as fast as acknowledged)")
    ap.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for each acknowledgement")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if not args.out and not args.connect:
        ap.error("give --out FILE or --connect ENDPOINT")

    world = load_world()
    client = None
    if args.connect:
        sys.path.insert(0, str(HERE.parent / "python"))
        from robocse_client import Client
        client = Client(args.connect, timeout=args.timeout, source=f"household-sim-{os.getpid()}")
    sink = None
    if args.out:
        sink = sys.stdout if args.out == "-" else open(args.out, "w")

    sent = 0
    start = time.monotonic()
    try:
        for env, triples in episodes(world, args.houses, args.seed, args.noise, args.visits):
            if sink:
                for h, r, t in triples:
                    sink.write(f"{h}\t{r}\t{t}\t{env}\n")
            if client and triples:
                ack = client.observe(triples, env=env)
                sent += ack.accepted
                if args.rate > 0:
                    ahead = sent / args.rate - (time.monotonic() - start)
                    if ahead > 0:
                        time.sleep(ahead)
                if not args.quiet:
                    print(f"simulate: {env}: {ack.accepted} observations acknowledged (seq {ack.seq}, "
                          f"{sent} in all)", file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        if sink and sink is not sys.stdout:
            sink.close()
        if client:
            client.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
