"""The wire is what users and their tools see: the round messages of a seeded run must stay what they were when
test/reference/wire_*.json was recorded (hcrl_ros at 05e115f, before the round core), field for field, stamps
and run ids aside (test/wire.py). A change that means to alter the wire records new references with

    python test/wire.py --fingerprint BAG > test/reference/wire_NAME.json

from the runs below, and says why in its commit."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from wire import differences, elements, fingerprint  # noqa: E402

REFERENCE = Path(__file__).resolve().parent / "reference"
RUNS = {  # name -> hcrl run's arguments
    "single": ["--episodes", "2", "--seed", "5"],
    "batch": ["--episodes", "4", "--seed", "5", "--batch", "4"],
    "learned": ["--episodes", "1", "--seed", "5", "--learned"],
}


@pytest.mark.parametrize("name", sorted(RUNS))
def test_a_seeded_run_puts_the_reference_messages_on_the_wire(name, process, tmp_path):
    bag = tmp_path / "bag"
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "run", *RUNS[name], "--namespace", f"/wire_{name}",
                   "--bag", str(bag), "--log-dir", str(tmp_path / "logs")], name=f"hcrl-run-{name}")
    assert run.wait(240) == 0, run.output()
    got = fingerprint(elements(bag))
    reference = json.loads((REFERENCE / f"wire_{name}.json").read_text())
    assert len(got) == len(reference)
    assert not differences(got, reference), "\n".join(differences(got, reference))
