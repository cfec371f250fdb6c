#!/usr/bin/python3
"""A robot's day with robocse: it explores a house room by room, reports what
it sees to robocsed as it goes, and asks robocsed where to look for things it
has not found yet and what it can do with what it holds.

    /usr/bin/python3 examples/python/household_robot.py [--connect tcp://127.0.0.1:5555] [--house 101]

Start the daemon first (tools/demo does). Uses robocse_client.py beside this
file and the household simulator in examples/household/.
"""

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "household"))

from robocse_client import Client, RobocseError, Unavailable  # noqa: E402
import simulate  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", default="tcp://127.0.0.1:5555")
    ap.add_argument("--house", type=int, default=101, help="which house to explore (a new one by default)")
    ap.add_argument("--looking-for", default="towel", help="the object the robot is asked to fetch")
    args = ap.parse_args()

    world = simulate.load_world()
    rooms = simulate.episodes(world, houses=1, seed=args.house, noise=0.02, visits=1, first_house=args.house)
    try:
        with Client(args.connect, timeout=3.0, source=f"robot-house{args.house}") as robot:
            print(f"connected: {robot.ping()['server']}")
            print(f"task: fetch a {args.looking_for}")
            try:
                where = robot.query(h=args.looking_for, r="atLocation", k=3)
                print(f"  robocse v{where.version}: a {args.looking_for} is most likely at " +
                      ", ".join(f"{c.name} ({c.confidence:.2f})" for c in where.results))
            except RobocseError as e:
                if e.code not in ("unknown_entity", "unknown_relation", "not_ready"):
                    raise
                print(f"  robocse cannot tell yet ({e.code}): the robot searches room by room")
            found = False
            for env, triples in rooms:
                ack = robot.observe(triples, env=env)
                seen = sorted({h for h, r, t in triples})
                print(f"{env}: saw {len(seen)} objects, {ack.accepted} observations stored (seq {ack.seq})")
                if any(h == args.looking_for for h, _, _ in triples):
                    spot = next(t for h, r, t in triples if h == args.looking_for and r == "atLocation")
                    print(f"  found the {args.looking_for} at the {spot}")
                    found = True
                    try:
                        uses = robot.query(h=args.looking_for, r="hasAffordance", k=4)
                        print("  what can I do with it? " + ", ".join(c.name for c in uses.results))
                    except RobocseError as e:
                        print(f"  what can I do with it? robocse cannot tell yet ({e.code})")
                    break
                room = env.split("_", 1)[1]
                try:
                    likely = robot.query(r="inRoom", t=room, k=5)
                    print(f"  robocse v{likely.version} expects in a {room}: " +
                          ", ".join(c.name for c in likely.results))
                except RobocseError as e:
                    if e.code not in ("unknown_entity", "unknown_relation", "not_ready"):
                        raise
                    print(f"  robocse has not learned about {room}s yet ({e.code})")
            if not found:
                print(f"  no {args.looking_for} in this house")
    except Unavailable as e:
        print(f"household_robot: {e.message}", file=sys.stderr)
        return 3
    except RobocseError as e:
        print(f"household_robot: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
