"""Every shipped policy carries what it takes to drive it, and drives its record's
reference run again to the bit.

Each record (``actors/policies/<name>.json``) holds ``reference_run``: one ``zenav eval``
run (world, seed, the command) and its figures, measured when the policy was shipped
(the first ten with the code from before the spec moved into the policy files). The
test runs that command, ``zenav eval``'s own code path in a child process (the depth
service included, for camera policies), and compares every figure with ``==``: a change
anywhere in the sensor, the robot, the world or the policy's spec shows up here.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys

import pytest

from actors.evaluate import SHIPPED, shipped_policies
from deploy.runtime.config import RENAMED
from protocol.policy import FORMAT, ExportedPolicy

NAMES = shipped_policies()


def record(name: str) -> dict:
    return json.loads((SHIPPED / f"{name}.json").read_text())


def test_policies_are_shipped():
    assert len(NAMES) >= 10  # guards the parametrised tests below from passing vacuously


@pytest.mark.parametrize("name", NAMES)
def test_a_shipped_policy_file_carries_its_spec(name):
    policy, rec = ExportedPolicy.load(SHIPPED / f"{name}.npz"), record(name)
    assert policy.meta()["format"] == FORMAT and policy.lineage
    assert policy.observation.source == rec["obs"]
    assert (policy.observation.camera is not None) == (rec["obs"] == "camera")
    assert "sensor" not in rec  # the spec lives in the policy file only
    renamed = [old for old in RENAMED if re.search(rf"\b{re.escape(old)}\b", rec["command"])]
    assert renamed == []  # the command a reader would copy uses today's key names


@pytest.mark.parametrize("name", NAMES)
def test_a_shipped_policy_drives_its_reference_run_to_the_bit(name, tmp_path):
    reference = record(name)["reference_run"]
    zenav, command, *args = shlex.split(reference["command"])
    assert (zenav, command) == ("zenav", "eval")
    assert args[args.index("--world") + 1] == reference["world"]
    assert int(args[args.index("--seed") + 1]) == reference["seed"]
    out = tmp_path / "eval.json"
    proc = subprocess.run([sys.executable, "-m", "deploy.cli", "eval", *args, "--json", str(out)],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    [run] = json.loads(out.read_text())["runs"]
    assert run == reference["run"]  # every figure, exactly
