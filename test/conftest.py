"""Test-session set-up shared by every test: ROS isolation, a fresh rclpy context, managed subprocesses.

At import (before any test module can import rclpy) this sets, in os.environ, so that subprocess nodes
inherit them:
  ROS_DOMAIN_ID                    random in 1..101 per session (HCRL_TEST_DOMAIN_ID overrides), so parallel
                                   test runs on one machine never hear each other; under pytest-xdist (pytest.ini:
                                   -n 2) each worker is a session, and the workers of one run get distinct ids
                                   (one draw from the run's id, plus the worker's index)
  ROS_AUTOMATIC_DISCOVERY_RANGE    LOCALHOST: nothing leaves the machine
  OMP_NUM_THREADS                  1 unless already set (torch spin-waiting on a busy 2-core machine)

Fixtures:
  ros_domain_id   the session's domain id (int)
  ros_context     an initialised rclpy Context of its own, shut down after the test
  make_node       make_node(name, **kw) -> rclpy Node in ros_context, destroyed after the test
  process         process(cmd, env=None, cwd=None, name=None) -> ManagedProcess; process.python(*args)
                  runs the venv's python; every process is started in its own process group and, at
                  teardown, gets SIGINT, then SIGKILL after `stop_timeout` seconds (whole group);
                  start processes from the test's main thread (PR_SET_PDEATHSIG follows the forking
                  thread)
  (autouse)       after every test, a global rclpy context left initialised is shut down
"""
from __future__ import annotations

import os
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hcrl_ros.processes import die_with_parent

# ---------------------------------------------------------------- isolation (at import time, on purpose)
_domain = os.environ.get("HCRL_TEST_DOMAIN_ID")
_worker = os.environ.get("PYTEST_XDIST_WORKER")   # gw0, gw1, ... under pytest-xdist (-n N): one session each
if _worker and os.environ.get("PYTEST_XDIST_TESTRUNUID"):
    # Workers of one run get distinct domains (one draw per run, from the run's id, plus the worker's index),
    # so they never hear each other; another run on the machine draws its own.
    _index = int(re.sub(r"\D", "", _worker) or 0)
    _base = int(os.environ["PYTEST_XDIST_TESTRUNUID"][:8], 16) % 100
    ROS_DOMAIN_ID = (int(_domain) if _domain else 1 + _base) + _index
    ROS_DOMAIN_ID = 1 + (ROS_DOMAIN_ID - 1) % 101   # 1..101: valid ids on every platform (0..101)
else:
    ROS_DOMAIN_ID = int(_domain) if _domain else random.SystemRandom().randint(1, 100)
os.environ["ROS_DOMAIN_ID"] = str(ROS_DOMAIN_ID)
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.pop("ROS_STATIC_PEERS", None)
os.environ.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; conflicts with the range above
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("PYTHONUNBUFFERED", "1")  # subprocess output reaches its log as it happens

REPO_ROOT = Path(__file__).resolve().parent.parent


def pytest_report_header(config):
    return (f"ROS isolation: ROS_DOMAIN_ID={ROS_DOMAIN_ID} "
            f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']}")


@pytest.fixture(autouse=True)
def _no_leaked_default_context():
    """A test that rclpy.init()s the global context and forgets to shut it down must not leak it into the
    next test (costs nothing for tests that never import rclpy)."""
    yield
    rclpy = sys.modules.get("rclpy")
    if rclpy is not None and rclpy.ok():
        rclpy.shutdown()


@pytest.fixture(scope="session")
def ros_domain_id() -> int:
    return ROS_DOMAIN_ID


@pytest.fixture
def ros_context():
    """A fresh, initialised rclpy Context (not the global one); shut down after the test."""
    import rclpy
    from rclpy.context import Context

    context = Context()
    rclpy.init(context=context)
    try:
        yield context
    finally:
        if context.ok():
            rclpy.shutdown(context=context)


@pytest.fixture
def make_node(ros_context):
    """make_node(name, **kwargs) -> rclpy.node.Node in `ros_context`; all destroyed after the test."""
    from rclpy.node import Node

    nodes = []

    def _make(name: str, **kwargs):
        node = Node(name, context=ros_context, **kwargs)
        nodes.append(node)
        return node

    yield _make
    for node in reversed(nodes):
        node.destroy_node()


# ---------------------------------------------------------------- managed subprocesses
class ManagedProcess:
    """A subprocess in its own process group (session), its stdout+stderr in a log file.

    Backstops, so that no node outlives the test run: stop() at fixture teardown (SIGINT to the group,
    then SIGKILL), and PR_SET_PDEATHSIG=SIGKILL on the direct child if pytest itself dies.
    """

    def __init__(self, cmd, log_path: Path, env=None, cwd=None, stop_timeout: float = 5.0):
        self.cmd = [str(c) for c in cmd]
        self.log_path = Path(log_path)
        self.stop_timeout = stop_timeout
        full_env = dict(os.environ)
        if env:
            full_env.update({k: str(v) for k, v in env.items()})
        self._log = open(self.log_path, "wb")
        self.popen = subprocess.Popen(
            self.cmd, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
            env=full_env, cwd=cwd or REPO_ROOT, start_new_session=True, preexec_fn=die_with_parent,
        )
        self.pid = self.popen.pid
        self.pgid = self.pid  # start_new_session: the child leads a new session and process group

    # -- state
    @property
    def returncode(self):
        return self.popen.poll()

    def running(self) -> bool:
        return self.popen.poll() is None

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait(self, timeout: float | None = None) -> int:
        return self.popen.wait(timeout)

    def wait_for_output(self, pattern: str, timeout: float = 20.0) -> re.Match:
        """Wait until the output matches regex `pattern`; raises TimeoutError (with the output) if not,
        or RuntimeError if the process exits first."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while True:
            match = regex.search(self.output())
            if match:
                return match
            if not self.running():
                raise RuntimeError(f"{self} exited with {self.returncode} before printing {pattern!r}:\n"
                                   f"{self.output()[-4000:]}")
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self} printed no {pattern!r} in {timeout} s:\n{self.output()[-4000:]}")
            time.sleep(0.02)

    # -- signals
    def _signal_group(self, sig) -> bool:
        try:
            os.killpg(self.pgid, sig)
            return True
        except (ProcessLookupError, PermissionError):
            return False

    def interrupt(self):
        """SIGINT to the whole group (what Ctrl-C would do)."""
        self._signal_group(signal.SIGINT)

    def stop(self, timeout: float | None = None) -> int:
        """SIGINT the group, wait up to `timeout` s for the leader, then SIGKILL the group. Returns the exit
        code (negative = killed by that signal). Safe to call more than once."""
        timeout = self.stop_timeout if timeout is None else timeout
        if self.running():
            self._signal_group(signal.SIGINT)
            try:
                self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        self._signal_group(signal.SIGKILL)  # the leader and anything it left behind in its group
        try:
            code = self.popen.wait(timeout=10)
        finally:
            if not self._log.closed:
                self._log.close()
        return code

    def __repr__(self):
        return f"<ManagedProcess pid={self.pid} {' '.join(self.cmd)[:80]!r}>"


class ProcessStarter:
    """The `process` fixture: call it to start a ManagedProcess; all are stopped at teardown."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.started: list[ManagedProcess] = []

    def __call__(self, cmd, env=None, cwd=None, name: str | None = None, stop_timeout: float = 5.0):
        name = name or Path(str(cmd[0])).name
        log = self.log_dir / f"{len(self.started):02d}-{re.sub(r'[^A-Za-z0-9_.-]', '_', name)}.log"
        proc = ManagedProcess(cmd, log, env=env, cwd=cwd, stop_timeout=stop_timeout)
        self.started.append(proc)
        return proc

    def python(self, *args, **kwargs) -> ManagedProcess:
        """Start `<this venv's python> -u *args` (e.g. process.python("-m", "hcrl_ros.ros.env_node"))."""
        kwargs.setdefault("name", "python-" + "-".join(str(a) for a in args[:2]).lstrip("-"))
        return self([sys.executable, "-u", *args], **kwargs)

    def stop_all(self):
        for proc in reversed(self.started):
            code = proc.stop()
            tail = proc.output()[-3000:] if proc.log_path.exists() else ""
            # Shown by pytest only when the test failed ("Captured stdout teardown").
            print(f"--- {proc} exit {code}, log {proc.log_path}:\n{tail}")


@pytest.fixture
def process(tmp_path):
    starter = ProcessStarter(tmp_path)
    try:
        yield starter
    finally:
        starter.stop_all()
