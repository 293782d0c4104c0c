"""``twotank law new`` and ``twotank law check``, as a user runs them (the real command line, in a
temporary folder outside the repository): the starting file passes every check, and so does every
built-in law; a law that returns NaN at a tank's floor, one that differs between floats and arrays,
one that changes its state in place, one too slow for Ts = 0.01 s and one whose file does not
import each fail, naming the check and why, with exit code 1.

Every bad law is the starting file of ``twotank law new`` with one edit, the kind a student makes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from agents.apps.law import new
from agents.kernels.laws import get, names
from agents.kernels.laws.check import check_law, check_spec

ROOT = Path(__file__).resolve().parents[1]


def twotank(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=120)


def starter(folder: Path, name: str) -> Path:
    """The starting file of ``twotank law new NAME`` (written by the command's function)."""
    return new(name, folder)[0]


def edited(folder: Path, name: str, *edits: tuple[str, str]) -> Path:
    """The starting file with each (old, new) edit applied (each must apply once)."""
    path = starter(folder, name)
    text = path.read_text()
    for old, rep in edits:
        assert text.count(old) == 1, old
        text = text.replace(old, rep)
    path.write_text(text)
    return path


def failed(report) -> dict[str, str]:
    return {c.name: c.why for c in report.checks if not c.passed}


def test_law_new_writes_a_file_that_passes_every_check_and_its_own_tests(tmp_path):
    p = twotank("law", "new", "my_pi", "--dir", str(tmp_path / "laws"), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    law, test = tmp_path / "laws" / "my_pi.py", tmp_path / "laws" / "test_my_pi.py"
    assert law.is_file() and test.is_file()
    text = law.read_text()
    for part in ("TODO 1", "TODO 4", 'tag="my_pi"', "kp_v_per_cm", "def bumpless", "[cm]", "[V]"):
        assert part in text, part
    c = twotank("law", "check", str(law), cwd=tmp_path)
    assert c.returncode == 0, c.stdout + c.stderr
    assert c.stdout.count("  PASS  ") == 12 and "FAIL" not in c.stdout, c.stdout
    t = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(test)], cwd=tmp_path / "laws",
                       capture_output=True, text=True, timeout=120)
    assert t.returncode == 0, t.stdout + t.stderr
    assert "2 passed" in t.stdout
    again = twotank("law", "new", "my_pi", "--dir", str(tmp_path / "laws"), cwd=tmp_path)
    assert again.returncode == 2 and "exist" in again.stderr  # never overwritten without --force


@pytest.mark.parametrize("name, why", [("bc", "a registered law's"), ("1pi", "starting with a letter"),
                                       ("my pi", "letters, digits")])
def test_law_new_refuses_a_name_that_cannot_be_a_law(tmp_path, name, why):
    p = twotank("law", "new", name, cwd=tmp_path)
    assert p.returncode == 2 and why in p.stderr, p.stderr
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("name", names())
def test_every_built_in_law_passes(name):
    report = check_spec(get(name))
    assert report.passed, "\n".join(report.lines())


# -- the five bad laws ---------------------------------------------------------------------------

NAN_AT_FLOOR = (("    u_ff = p.ff * sqrt_floor(reference.r, p.h_floor)\n",
                 "    u_ff = p.ff * sqrt_floor(reference.r, p.h_floor) + 0.1 * np.sqrt(sample.h2)  # no floor\n"),
                ("from typing import NamedTuple\n", "from typing import NamedTuple\n\nimport numpy as np\n"))
FLOATS_NOT_ARRAYS = (("    u_raw = u_ff + pterm + iterm\n",
                      "    sgn = math.copysign(1.0, e) if isinstance(e, float) else np.sign(e)  # 0 at e = 0 on arrays\n"
                      "    u_raw = u_ff + pterm + iterm + 0.5 * sgn\n"),
                     ("from typing import NamedTuple\n", "import math\nfrom typing import NamedTuple\n\nimport numpy as np\n"))
MUTATES = (("    return (0.0 * sample.h1,)\n\n\ndef bumpless", "    return [0.0 * sample.h1]\n\n\ndef bumpless"),
           ("    (sigma,) = state\n", "    sigma = state[0]\n"),
           ("    return u, (sigma,), {", "    state[0] = sigma\n    return u, state, {"))
SLOW = (("    (sigma,) = state\n", "    (sigma,) = state\n    t_end = time.perf_counter() + 0.0012\n"
                                 "    while time.perf_counter() < t_end:  # 1.2 ms of work per sample\n        pass\n"),
        ("from typing import NamedTuple\n", "import time\nfrom typing import NamedTuple\n"))


def test_a_law_returning_nan_at_a_tanks_floor_fails_naming_the_level(tmp_path):
    r = check_law(edited(tmp_path, "nan_floor", *NAN_AT_FLOOR))
    bad = failed(r)
    assert "finite, clamped" in bad and "floats = arrays" not in bad, r.lines()
    assert "nan V" in bad["finite, clamped"] and "h2 = -0.05 cm" in bad["finite, clamped"]


def test_a_law_that_differs_between_floats_and_arrays_fails_naming_where(tmp_path):
    r = check_law(edited(tmp_path, "two_faced", *FLOATS_NOT_ARRAYS))
    bad = failed(r)
    assert "floats = arrays" in bad and "finite, clamped" not in bad, r.lines()
    assert "on floats" in bad["floats = arrays"] and "on arrays at h1 = " in bad["floats = arrays"]


def test_a_law_that_mutates_its_state_fails(tmp_path):
    r = check_law(edited(tmp_path, "mutator", *MUTATES))
    bad = failed(r)
    assert "state not mutated" in bad, r.lines()
    assert "changed the state it was given, in place" in bad["state not mutated"]


def test_a_law_whose_file_does_not_import_fails_naming_the_line(tmp_path):
    path = edited(tmp_path, "broken", ("GAINS = BrokenGains\n", "GAINS = BrokenGains\nundefined_helper()\n"))
    r = check_law(path)
    assert not r.passed and [c.name for c in r.checks] == ["imports"]
    assert "does not import: NameError" in r.checks[0].why and "line " in r.checks[0].why


def test_the_command_line_fails_each_bad_law_with_its_reason_and_exit_code_1(tmp_path):
    """The five bad laws through ``twotank law check`` (one process each, as a user runs them)."""
    cases = {"nan_floor": (NAN_AT_FLOOR, [], "FAIL  finite, clamped"),
             "two_faced": (FLOATS_NOT_ARRAYS, [], "FAIL  floats = arrays"),
             "mutator": (MUTATES, [], "FAIL  state not mutated"),
             "no_import": ((("GAINS = NoImportGains\n", "GAINS = NoImportGains\nundefined_helper()\n"),), [],
                           "FAIL  imports")}
    for name, (edits, extra, line) in cases.items():
        path = edited(tmp_path, name, *edits)
        p = twotank("law", "check", str(path), *extra, cwd=tmp_path)
        assert p.returncode == 1, (name, p.stdout, p.stderr)
        assert line in p.stdout, (name, p.stdout)
        assert p.stdout.rstrip().splitlines()[-1].startswith("FAIL: "), p.stdout
    # the slow one (each check runs its 1.2 ms steps: one process, as JSON)
    slow = twotank("law", "check", str(edited(tmp_path, "slow", *SLOW)), "--ts-s", "0.01", "--json", cwd=tmp_path)
    assert slow.returncode == 1, slow.stdout + slow.stderr
    doc = json.loads(slow.stdout)
    assert doc["passed"] is False and [c["name"] for c in doc["checks"] if not c["passed"]] == ["step time"]
    timing = next(c for c in doc["checks"] if c["name"] == "step time")
    assert "too slow for realtime" in timing["why"] and "Ts = 0.01 s" in timing["why"], timing


def test_a_registered_name_and_a_missing_file_are_checked_too(tmp_path):
    assert check_law("ibc").passed
    r = check_law(tmp_path / "nope.py")
    assert not r.passed and "no such file" in r.checks[0].why
