#!/usr/bin/python3
"""What ships in examples/ and tools/demo, run for real:

- tools/demo stopped by SIGTERM (not Ctrl-C in a terminal, which signals
  the whole process group) stops its robot and its robocsed before it exits;
- examples/systemd/robocsed.json is a config robocsed starts with, and the
  unit runs robocsed with it.

    /usr/bin/python3 tests/python/examples_test.py BIN_DIR SOURCE_DIR
"""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import unittest

BIN_DIR, SOURCE_DIR = sys.argv[1], sys.argv[2]
sys.path.insert(0, os.path.join(SOURCE_DIR, "examples", "python"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from daemon import Daemon  # noqa: E402
from robocse_client import Client  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children(pid: int) -> dict[int, str]:
    """The live child processes of `pid`: pid -> command name."""
    out = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        # pid (comm) state ppid ...: comm may hold spaces, so split after ')'.
        comm = stat[stat.index("(") + 1:stat.rindex(")")]
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            out[int(entry)] = comm
    return out


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2:].split()[0] != "Z"


class Demo(unittest.TestCase):
    def test_sigterm_stops_the_robot_and_robocsed(self):
        with tempfile.TemporaryDirectory(prefix="robocse-demo-") as tmp:
            env = dict(os.environ, ROBOCSE_DEMO_NO_BUILD="1", ROBOCSE_BIN=os.path.abspath(BIN_DIR), ROBOCSE_PORT=str(free_port()),
                       ROBOCSE_DB=os.path.join(tmp, "db"), ROBOCSE_LOG=os.path.join(tmp, "robocsed.log"))
            demo = subprocess.Popen([os.path.join(SOURCE_DIR, "tools", "demo")], env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, start_new_session=True)
            daemon = None
            try:
                deadline = time.monotonic() + 240
                seen = []
                while time.monotonic() < deadline:
                    line = demo.stdout.readline().decode()
                    if not line:
                        self.fail("tools/demo ended early:\n" + "".join(seen))
                    seen.append(line)
                    if line.startswith("demo: the robot keeps exploring"):
                        break
                else:
                    self.fail("tools/demo never reached its streaming phase:\n" + "".join(seen))
                # The streaming robot and robocsed both run.
                kids = {}
                for _ in range(100):
                    kids = children(demo.pid)
                    if sorted(kids.values()) == ["python3", "robocsed"]:
                        break
                    time.sleep(0.05)
                self.assertEqual(sorted(kids.values()), ["python3", "robocsed"], kids)
                daemon = next(p for p, c in kids.items() if c == "robocsed")
                robot = next(p for p, c in kids.items() if c == "python3")

                demo.send_signal(signal.SIGTERM)  # the script alone, as a service manager would
                rest = demo.communicate(timeout=60)[0].decode()
                self.assertEqual(demo.returncode, 143, rest)
                self.assertIn("demo: robocsed stopped", rest)
                self.assertFalse(alive(robot), "the streaming robot outlived tools/demo")
                self.assertFalse(alive(daemon), "robocsed outlived tools/demo")
                with open(env["ROBOCSE_LOG"]) as f:
                    log = f.read()
                self.assertIn("received SIGTERM", log)  # a clean stop, not a kill
                self.assertIn("store closed", log)
            finally:
                if demo.poll() is None:
                    os.killpg(demo.pid, signal.SIGKILL)
                    demo.wait()
                if daemon and alive(daemon):
                    os.kill(daemon, signal.SIGKILL)


class Systemd(unittest.TestCase):
    UNIT = os.path.join(SOURCE_DIR, "examples", "systemd", "robocsed.service")
    CONFIG = os.path.join(SOURCE_DIR, "examples", "systemd", "robocsed.json")

    def test_the_example_config_starts_robocsed(self):
        with open(self.CONFIG) as f:
            config = json.load(f)
        self.assertEqual(config["db"], "/var/lib/robocse")
        # The config file as the unit names it, with the store and the port
        # moved to a temporary folder and a free port (the command line wins).
        with Daemon(BIN_DIR, "--config", self.CONFIG) as d, Client(d.endpoint, timeout=10.0) as c:
            self.assertEqual(c.ping()["protocol"], 1)
            self.assertEqual(c.stats()["workers"], config["workers"])

    def test_the_unit_runs_robocsed_with_the_config_file(self):
        with open(self.UNIT) as f:
            unit = f.read()
        exec_start = [line for line in unit.splitlines() if line.startswith("ExecStart=")]
        self.assertEqual(len(exec_start), 1)
        self.assertIn("robocsed --config /etc/robocse/robocsed.json", exec_start[0])
        self.assertIn("StateDirectory=robocse", unit)  # /var/lib/robocse, the config's db
        self.assertIn("RestartPreventExitStatus=2", unit)
        analyze = shutil.which("systemd-analyze")
        if analyze:
            with tempfile.TemporaryDirectory() as tmp:
                # verify wants ExecStart's program to exist: point it at this build.
                path = os.path.join(tmp, "robocsed.service")
                with open(path, "w") as f:
                    f.write(unit.replace("/usr/local/bin/robocsed", os.path.abspath(os.path.join(BIN_DIR, "robocsed"))))
                r = subprocess.run([analyze, "verify", path], capture_output=True, text=True)
                self.assertNotIn("robocsed.service:", r.stderr, r.stderr)


if __name__ == "__main__":
    unittest.main(argv=sys.argv[:1], verbosity=2)
