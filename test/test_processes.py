"""hcrl_ros.processes: the stop flag that SIGINT / SIGTERM set, and children that die with their parent."""
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hcrl_ros.processes import StopSignals

ROOT = Path(__file__).resolve().parents[1]


def test_the_flag_counts_the_signals_and_gives_the_handlers_back():
    before = signal.getsignal(signal.SIGTERM)
    with StopSignals() as stop:
        assert not stop and not stop.is_set() and stop.signal is None and not stop.wait(0.01)
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop and stop.is_set() and stop.signal == signal.SIGTERM and stop.count == 1
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.signal == signal.SIGINT and stop.count == 2
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_signal_wakes_a_wait():
    with StopSignals() as stop:
        threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT)).start()
        start = time.monotonic()
        assert stop.wait(10.0)
        assert time.monotonic() - start < 5.0


def test_raise_interrupt_makes_the_signal_a_ctrl_c():
    with StopSignals(signals=(signal.SIGTERM,), raise_interrupt=True) as stop:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        assert stop.signal == signal.SIGTERM


def test_a_child_dies_with_its_parent():
    # The parent starts a child that would sleep a minute, prints its pid and exits at once.
    parent = ("import subprocess, sys\nfrom hcrl_ros.processes import die_with_parent\n"
              "child = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'], "
              "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, preexec_fn=die_with_parent)\n"
              "print(child.pid, flush=True)\n")
    done = subprocess.run([sys.executable, "-c", parent], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert done.returncode == 0, done.stderr
    stat = Path(f"/proc/{int(done.stdout.split()[0])}/stat")
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            if stat.read_text().rpartition(")")[2].split()[0] == "Z":  # killed, not yet reaped by init
                return
        except FileNotFoundError:
            return
        time.sleep(0.05)
    os.kill(int(done.stdout.split()[0]), signal.SIGKILL)
    pytest.fail("the child outlived its parent")
