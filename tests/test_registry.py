"""Laws and agent kinds that register themselves, and a user's law in one file.

- A scratch distribution beside the project (its package and its ``.dist-info`` with the
  ``entry_points.txt`` an installer writes from its pyproject, on a temporary path entry: found by
  the real importlib.metadata discovery) adds a law and an agent kind, and both run: the law in
  ``twotank simulate -c`` and, with the agent kind, in ``twotank run`` (bit for bit the same),
  with no file of the project edited.
- Every registered agent kind starts alone against a real router, declares its token and stops
  cleanly on SIGTERM (real processes).
- A law written in a temp directory runs in ``twotank simulate -c FILE``, ``twotank run`` (lock-step,
  bit for bit equal to the in-process run, its path and SHA-256 in the manifest), ``twotank sweep``
  (spawned workers import it again) and ``twotank tune``; a law file that does not import is one
  line naming the file, and nothing starts (``twotank run`` reads it and refuses a file that is not
  Python or whose source names no law; only its controller runs it: tests/test_law_where.py).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from agents.bus.registry import kinds, lookup
from agents.kernels.laws import LawFile, LawFileError, load_file, names, parse_ref, resolve, spec_of
from agents.loop.scenario import load_scenario
from agents.loop.simulate import load_trace, simulate
from labnet import Observer, free_port, wait_for
from procs import stop

ROOT = Path(__file__).resolve().parents[1]

#: A user's PI law with a model feed-forward, written as docs/laws.md says (the contract of the
#: built-in laws: gains Struct with units and checks, prepare, init, step on floats and arrays,
#: bumpless, INTERNALS).
MY_PI = '''
"""my_pi: e = r - h1 (cm); u = u_ff(r) + kp·e + ki·σ (V); σ += Ts·e, held while saturated."""
from typing import NamedTuple

from agents.core.numeric import clip, sqrt_floor, where
from agents.kernels.laws.base import LawGains, check_context, nonnegative


class MyPIGains(LawGains, tag="my_pi", tag_field="law"):
    """kp_v_per_cm: proportional gain (V/cm); ki_v_per_cm_s: integral gain (V/(cm·s))."""

    kp_v_per_cm: float = 3.0
    ki_v_per_cm_s: float = 0.02

    def check(self) -> None:
        super().check()
        nonnegative(self, "kp_v_per_cm", "ki_v_per_cm_s")


class MyPIP(NamedTuple):
    kp: float
    ki: float
    ff: float
    ts: float
    u_min: float
    u_max: float
    h_floor: float


GAINS = MyPIGains
INTERNALS = ("e1", "i", "u_raw")


def prepare(gains, model, ts_s):
    gains.check()
    check_context(model, ts_s)
    return MyPIP(gains.kp_v_per_cm, gains.ki_v_per_cm_s, model.c * model.c2 / (model.a * model.c1), float(ts_s),
                 gains.u_min_v, gains.u_max_v, gains.h_floor_cm)


def init(P, sample):
    return (0.0 * sample.h1,)


def bumpless(P, sample, reference, u_target):
    if P.ki == 0.0:
        return init(P, sample)
    rest = P.ff * sqrt_floor(reference.r, P.h_floor) + P.kp * (reference.r - sample.h1)
    return ((clip(u_target, P.u_min, P.u_max) - rest) / P.ki + 0.0 * sample.h1,)


def step(sample, reference, state, P):
    (sigma,) = state
    e = reference.r - sample.h1
    i = P.ki * sigma
    u_raw = P.ff * sqrt_floor(reference.r, P.h_floor) + P.kp * e + i
    u = clip(u_raw, P.u_min, P.u_max)
    hold = ((u_raw > P.u_max) & (e > 0.0)) | ((u_raw < P.u_min) & (e < 0.0))
    return u, (sigma + where(hold, 0.0, P.ts * e),), {"e1": -e, "i": i, "u_raw": u_raw}
'''

#: Two laws in one file as LawSpec objects: named by ``attr`` (``-c two.py:FAST``).
TWO = '''
from agents.kernels.laws.base import LawGains, LawSpec


class SlowGains(LawGains, tag="slow", tag_field="law"):
    u_v: float = 4.0


class FastGains(LawGains, tag="fast", tag_field="law"):
    u_v: float = 8.0


def prepare(g, model, ts_s):
    return (min(max(g.u_v, g.u_min_v), g.u_max_v),)


def init(P, sample):
    return ()


def step(sample, reference, state, P):
    e1 = sample.h1 - reference.r
    return P[0] + 0.0 * e1, state, {"e1": e1}


SLOW = LawSpec("slow", SlowGains, prepare, init, step, ("e1",))
FAST = LawSpec("fast", FastGains, prepare, init, step, ("e1",))
'''

#: The scratch distribution: a law (a module that is a law) and an agent kind (a module with AGENT).
SCRATCH = {
    "scratch_lab/__init__.py": "",
    "scratch_lab/hold.py": '''
from agents.kernels.laws.base import LawGains


class HoldGains(LawGains, tag="hold", tag_field="law"):
    """u_v: the voltage held, V."""

    u_v: float = 5.5


GAINS = HoldGains
INTERNALS = ("e1",)


def prepare(g, model, ts_s):
    return (min(max(g.u_v, g.u_min_v), g.u_max_v),)


def init(P, sample):
    return ()


def step(sample, reference, state, P):
    e1 = sample.h1 - reference.r
    return P[0] + 0.0 * e1, state, {"e1": e1}
''',
    "scratch_lab/ping.py": '''
import msgspec

from agents.bus.registry import AgentKind
from twotank_msgs.keys import Stream


class PingConfig(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    kind: str = "ping"
    every: int = 5
    host: str = ""


def body(agent):
    def on_levels(lv):
        if lv.seq % agent.config.every == 0:
            agent.event("ping.levels", f"h1 = {lv.h1}", seq=lv.seq, t=lv.t, data={"h1_cm": lv.h1})

    agent.on(Stream.LEVELS, on_levels)
    agent.ready()
    agent.serve()


AGENT = AgentKind("ping", PingConfig, body)
''',
    "scratch_lab-0.0.1.dist-info/METADATA": "Metadata-Version: 2.1\nName: scratch-lab\nVersion: 0.0.1\n",
    # what pip writes from the scratch project's [project.entry-points] tables
    "scratch_lab-0.0.1.dist-info/entry_points.txt": ('[twotank.agents]\nping = scratch_lab.ping\n\n'
                                                     '[twotank.laws]\nhold = scratch_lab.hold\n'),
    "scratch_lab-0.0.1.dist-info/RECORD": "",
}


def cli(*args, env=None, cwd=ROOT, timeout=120):
    return subprocess.run([sys.executable, "-m", "agents.apps.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    """A directory outside the project holding the user's law files."""
    d = tmp_path_factory.mktemp("mylaws")
    (d / "my_pi.py").write_text(MY_PI)
    (d / "two.py").write_text(TWO)
    return d


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    """The environment of a process with the scratch distribution installed beside the project."""
    site = tmp_path_factory.mktemp("scratch-site")
    for rel, text in SCRATCH.items():
        (site / rel).parent.mkdir(parents=True, exist_ok=True)
        (site / rel).write_text(textwrap.dedent(text))
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(ROOT)]))


def traces_equal(a, b) -> None:
    """Two results (agents.core.result.Result) hold the same samples: times, readings, reference,
    the voltage applied and the law's commands."""
    for name in ("t_s", "h1_cm", "h2_cm", "r_cm", "u_applied_v", "u_cmd_v"):
        assert np.array_equal(a[name], b[name]), name


# --- a scratch package: a law and an agent kind, nothing of the project edited ------------------


def test_a_scratch_distribution_registers_a_law_and_an_agent_kind(scratch):
    p = subprocess.run([sys.executable, "-c", "import json; from agents.kernels.laws import names, get; "
                        "from agents.bus.registry import kinds, lookup; "
                        "print(json.dumps([names(), kinds(), get('hold').gains().u_v, lookup('ping').kind]))"],
                       cwd=ROOT, env=scratch, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    laws, agent_kinds, u_v, kind = json.loads(p.stdout)
    assert "hold" in laws and set(names()) <= set(laws) and u_v == 5.5
    assert "ping" in agent_kinds and set(kinds()) <= set(agent_kinds) and kind == "ping"
    assert "hold" not in names() and "ping" not in kinds()  # this process has no scratch package


def test_the_scratch_law_and_agent_run_distributed_bit_for_bit(scratch, tmp_path):
    sim = cli("simulate", "paper-nominal", "-c", "hold", "--set", "duration_s=20", "--set", "controller.u_v=6",
              "--out", str(tmp_path / "sim"), env=scratch)
    assert sim.returncode == 0, sim.stderr
    deploy = tmp_path / "scratch.toml"
    deploy.write_text('scenario = "paper-nominal"\n[[rigs]]\nname = "s"\n[rigs.agents.plant]\nkind = "plant"\n'
                      '[rigs.agents.controller]\nkind = "controller"\nlaw = "hold"\ngains = { u_v = 6.0 }\n'
                      '[rigs.agents.scheduler]\nkind = "scheduler"\n[rigs.agents.ping]\nkind = "ping"\nevery = 20\n')
    run = cli("run", str(deploy), "--out", str(tmp_path / "run"), "--no-progress", "--set", "duration_s=20", env=scratch)
    assert run.returncode == 0, run.stderr
    traces_equal(load_trace(tmp_path / "sim" / "hold.npz"), load_trace(tmp_path / "run" / "s.npz"))
    events = [json.loads(x) for x in (tmp_path / "run" / "events.jsonl").read_text().splitlines()]
    pings = {e["seq"] for e in events if e["kind"] == "ping.levels" and e["source"] == "ping"}
    assert set(range(0, 120, 20)) <= pings <= set(range(0, 201, 20))  # the last may still be in flight at the end
    man = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert man["rigs"][0]["controllers"][0]["law"] == "hold" and man["rigs"][0]["controllers"][0]["gains"]["u_v"] == 6.0


# --- every registered agent kind: starts, declares its token, stops on SIGTERM -----------------

#: What a kind needs in its table to come up alone, beyond ``kind`` (the rest need nothing): the
#: hardware kinds' rig files and a link path of the test's own (not the shipped rig files' shared one).
NEEDS = {
    "rig": lambda d, fw: f'config = "{ROOT}/deploy/rig/emulated.toml"\nport = "{d}/rig-link"\n',
    "emulator": lambda d, fw: f'config = "{ROOT}/deploy/rig/emulated.toml"\nlink = "{d}/emu-link"\n',
    "boardsim": lambda d, fw: f'config = "{fw(d)}"\nlink = "{d}/bs-link"\n',
}


@pytest.mark.parametrize("kind", kinds())
def test_every_registered_agent_kind_starts_declares_its_token_and_stops_on_sigterm(kind, tmp_path, env, request):
    def boardsim_rig(d):
        from firmware import rig_file

        firmware, harness = request.getfixturevalue("firmware_binaries")
        return rig_file(d / "board.toml", f"{d}/bs-link", harness, firmware)

    ep = f"tcp/127.0.0.1:{free_port()}"
    deploy = tmp_path / "alone.toml"
    deploy.write_text(f'scenario = "paper-nominal"\nmode = "realtime"\n[[rigs]]\nname = "alone"\n'
                      f'[rigs.agents.{kind}]\nkind = "{kind}"\n' + (NEEDS[kind](tmp_path, boardsim_rig) if kind in NEEDS else ""))
    router = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    agent = obs = None
    try:
        assert "listening" in router.stdout.readline()
        obs = Observer(ep, "alone")
        outs = ["--out", str(tmp_path)] if lookup(kind).outputs else []  # as the launcher passes it
        agent = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "agent", kind, "--config", str(deploy),
                                  "--connect", ep, *outs], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        assert wait_for(lambda: (kind, True) in [(n, up) for n, up, _ in obs.alive_log], 45), kind
        agent.send_signal(signal.SIGTERM)
        out, _ = agent.communicate(timeout=30)
        assert agent.returncode == 0, out
        assert f"alone/{kind}: closed" in out and "Traceback" not in out, out
        assert wait_for(lambda: (kind, False) in [(n, up) for n, up, _ in obs.alive_log], 10), "token left behind"
    finally:
        if obs is not None:
            obs.close()
        stop([agent, router])


# --- a law in a user's file ------------------------------------------------------------------


def test_a_law_file_runs_in_simulate_as_it_does_in_process(law_dir, tmp_path, env):
    out = tmp_path / "sim"
    p = cli("simulate", "paper-nominal", "-c", str(law_dir / "my_pi.py"), "-c", "bc", "--set", "duration_s=100",
            "--set", "controller.kp_v_per_cm=4", "--out", str(out), env=env)
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert [r["controller"] for r in summary["runs"]] == ["my_pi", "bc"]
    spec = load_file(law_dir / "my_pi.py")
    scen = load_scenario("paper-nominal", ["duration_s=100", "controllers.my_pi.kp_v_per_cm=4"], laws=[spec])
    ref = simulate(scen, scen.gains(spec))
    tr = load_trace(out / "my_pi.npz")
    traces_equal(tr, ref)
    assert all(np.array_equal(tr[f"internal.{k}"], v) for k, v in ref.internals.items()) and ref.internals
    # named by a scenario (relative to it), its gains in the scenario's [controllers.my_pi]
    scen_file = law_dir / "mine.toml"
    scen_file.write_text('laws = ["bc", { file = "my_pi.py" }]\n' + (ROOT / "deploy/scenarios/paper-nominal.toml").read_text()
                         + "\n[controllers.my_pi]\nkp_v_per_cm = 4\n")
    p = cli("simulate", str(scen_file), "--set", "duration_s=100", "--out", str(tmp_path / "scen"), env=env)
    assert p.returncode == 0, p.stderr
    traces_equal(load_trace(tmp_path / "scen" / "my_pi.npz"), tr)
    # relative to the working directory, and one LawSpec of a file by its attr
    p = cli("simulate", "paper-nominal", "-c", "two.py:FAST", "--set", "duration_s=10", "--out", str(tmp_path / "f"),
            env=env, cwd=law_dir)
    assert p.returncode == 0, p.stderr
    assert load_trace(tmp_path / "f" / "fast.npz").u_applied_v[0] == 8.0


def test_a_law_file_runs_distributed_bit_for_bit_and_the_manifest_names_it(law_dir, tmp_path, env):
    deploy = law_dir / "deploy-mine.toml"  # the law file relative to the deploy file, run from elsewhere
    deploy.write_text('scenario = "paper-nominal"\nmode = "lockstep"\n[[rigs]]\nname = "mine"\n'
                      '[rigs.agents.plant]\nkind = "plant"\n[rigs.agents.controller]\nkind = "controller"\n'
                      'law = { file = "my_pi.py" }\ngains = { kp_v_per_cm = 4.0 }\n'
                      '[rigs.agents.scheduler]\nkind = "scheduler"\n[rigs.agents.metrics]\nkind = "metrics"\n')
    out = tmp_path / "run"
    p = cli("run", str(deploy), "--out", str(out), "--no-progress", "--set", "duration_s=60", env=env)
    assert p.returncode == 0, p.stderr
    spec = load_file(law_dir / "my_pi.py")
    scen = load_scenario("paper-nominal", ["duration_s=60", "controllers.my_pi.kp_v_per_cm=4.0"], laws=[spec])
    ref = simulate(scen, scen.gains(spec))
    tr = load_trace(out / "mine.npz")
    traces_equal(tr, ref)
    assert all(np.array_equal(tr[f"internal.{k}"], v) for k, v in ref.internals.items())
    man = json.loads((out / "manifest.json").read_text())
    sha = hashlib.sha256((law_dir / "my_pi.py").read_bytes()).hexdigest()
    ctl = man["rigs"][0]["controllers"][0]
    assert ctl["law"] == "my_pi" and ctl["gains"]["kp_v_per_cm"] == 4.0
    assert ctl["law_file"] == {"path": str((law_dir / "my_pi.py").resolve()), "sha256": sha}
    law = [f for f in man["files"] if f["role"] == "law file"]
    assert [(f["path"], f["sha256"], f["content"]) for f in law] == [(ctl["law_file"]["path"], sha, MY_PI)]
    assert "controller: law file " in cli("report", str(out), "--no-figures", env=env).stdout


def test_a_law_file_in_a_sweep_with_spawned_workers(law_dir, tmp_path, env):
    spec = law_dir / "sweep-mine.toml"
    spec.write_text('scenario = "paper-nominal"\nlaws = ["bc", {law = {file = "my_pi.py"}}, '
                    '{name = "my_pi-stiff", law = {file = "my_pi.py"}, gains = {kp_v_per_cm = 6.0}}]\n'
                    'variants = 4\nseed = 2\nset = ["duration_s=100"]\n'
                    '[vary."plant.Kp_scale"]\ndist = "uniform"\nlow = 0.9\nhigh = 1.1\n'
                    '[vary."controllers.my_pi.ki_v_per_cm_s"]\ndist = "list"\nvalues = [0.01, 0.03]\n')
    p = cli("sweep", str(spec), "--out", str(tmp_path / "sw"), "--workers", "2", "--csv-only", "--no-figures",
            "--quiet", env=env, timeout=180)
    assert p.returncode == 0, p.stderr
    rows = (tmp_path / "sw" / "runs.csv").read_text().splitlines()
    head = rows[0].split(",")
    laws = [r.split(",")[head.index("law")] for r in rows[1:]]
    assert sorted(set(laws)) == ["bc", "my_pi", "my_pi-stiff"] and len(laws) == 3 * 8
    iae = [float(r.split(",")[head.index("iae_cm_s")]) for r in rows[1:]]
    assert all(np.isfinite(iae))


def test_a_law_file_in_tune_and_its_gains_file_back_in_simulate(law_dir, tmp_path, env):
    gains = tmp_path / "my_pi-tuned.toml"
    p = cli("tune", "my_pi.py", "--scenario", "paper-nominal", "--set", "duration_s=100", "--budget", "6",
            "--plants", "2", "--holdout", "2", "--popsize", "3", "--out", str(gains), env=env, cwd=law_dir, timeout=180)
    assert p.returncode == 0, p.stderr
    assert 'law = "my_pi"' in gains.read_text() and "kp_v_per_cm" in p.stdout
    p = cli("simulate", "paper-nominal", "-c", str(law_dir / "my_pi.py"), "--set", "duration_s=10",
            "--set", f"controllers.my_pi.file={json.dumps(str(gains))}", "--out", str(tmp_path / "s"), env=env)
    assert p.returncode == 0, p.stderr


#: What the launcher says of the files below: it reads a law file, not runs it (only the
#: controller agent does: tests/test_law_where.py), so a file that is not Python, or whose source
#: names no law, is refused before anything starts.
NAMES_NO_LAW = "its law's name cannot be read from it"


@pytest.mark.parametrize("text, error, read", [
    ("import not_a_module_anywhere\n", "ModuleNotFoundError: No module named 'not_a_module_anywhere' (line 1)",
     NAMES_NO_LAW),
    ("GAINS = 1\n\n\nx = 1 / 0\n", "ZeroDivisionError: division by zero (line 4)", NAMES_NO_LAW),
    ("def step(:\n", "SyntaxError: invalid syntax (line 1)", "does not import: SyntaxError: invalid syntax (line 1)"),
])
def test_a_law_file_that_does_not_import_is_one_line_naming_it_and_nothing_starts(text, error, read, tmp_path, env):
    bad = tmp_path / "broken.py"
    bad.write_text(text)
    p = cli("simulate", "paper-nominal", "-c", str(bad), "--out", str(tmp_path / "s"), env=env)
    assert p.returncode == 2 and p.stderr == f"twotank simulate: error: law file {bad}: does not import: {error}\n"
    assert not (tmp_path / "s").exists()
    deploy = tmp_path / "d.toml"
    deploy.write_text('scenario = "paper-nominal"\n[[rigs]]\nname = "r"\n[rigs.agents.plant]\nkind = "plant"\n'
                      '[rigs.agents.controller]\nkind = "controller"\nlaw = { file = "broken.py" }\n')
    p = cli("run", str(deploy), "--out", str(tmp_path / "run"), "--no-progress", env=env)
    assert p.returncode == 2 and p.stderr.count("\n") == 1, p.stderr
    assert f"rigs[0].agents.controller.law: law file {bad}: {read}" in p.stderr, p.stderr
    assert not (tmp_path / "run").exists()  # nothing started: no router, no agent, no run directory


# --- the resolver ----------------------------------------------------------------------------


def test_parse_ref_tells_files_from_names():
    assert parse_ref("bc") == "bc" and parse_ref("ntsmc-smooth") == "ntsmc-smooth"
    assert parse_ref("my_pi.py") == LawFile("my_pi.py") and parse_ref("laws/pi") == LawFile("laws/pi")
    assert parse_ref("my_pi.py:MyPI") == LawFile("my_pi.py", "MyPI")
    assert parse_ref("a/b/my_pi.py:MY_PI") == LawFile("a/b/my_pi.py", "MY_PI")


def test_what_is_no_law_is_named(law_dir, tmp_path):
    with pytest.raises(LawFileError, match=r"two.py: several laws \(SLOW, FAST\): name one"):
        load_file(law_dir / "two.py")
    with pytest.raises(LawFileError, match=r"two.py:NOPE: no 'NOPE' in the file \(it has: SLOW, FAST\)"):
        resolve(LawFile(str(law_dir / "two.py"), "NOPE"))
    half = tmp_path / "half.py"
    half.write_text("def step(s, r, x, P):\n    return 0.0, x, {}\n")
    with pytest.raises(LawFileError, match="not a law: no GAINS, prepare, init, INTERNALS"):
        load_file(half)
    clash = tmp_path / "clash.py"
    clash.write_text(MY_PI.replace('tag="my_pi"', 'tag="bc"'))
    with pytest.raises(LawFileError, match="its law's name 'bc' .* is a registered law's"):
        load_file(clash)
    untagged = tmp_path / "untagged.py"
    untagged.write_text(MY_PI.replace('(LawGains, tag="my_pi", tag_field="law")', "(LawGains)"))
    with pytest.raises(LawFileError, match='must be tagged with the law.s name'):
        load_file(untagged)
    with pytest.raises(LawFileError, match="no such file"):
        load_file(tmp_path / "none.py")


def test_a_law_files_gains_unpickle_in_a_fresh_process(law_dir):
    """The gains of a law file go to spawned workers (sweep, tune) pickled: a fresh interpreter
    imports the file again by its module name and finds its law."""
    import pickle

    spec = load_file(law_dir / "my_pi.py")
    g = spec.gains(kp_v_per_cm=7.0)
    assert spec_of(g) is spec
    code = ("import pickle, sys; from agents.kernels.laws import spec_of; g = pickle.loads(sys.stdin.buffer.read()); "
            "s = spec_of(g); print(s.name, g.kp_v_per_cm, s.internals)")
    p = subprocess.run([sys.executable, "-c", code], input=pickle.dumps(g), capture_output=True, cwd="/",
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.decode().split(None, 2) == ["my_pi", "7.0", "('e1', 'i', 'u_raw')\n"]


def test_a_process_reads_the_entry_points_once_and_imports_only_what_its_deploy_names():
    """An agent process of deploy/paper-nominal.toml (ntsmc; no echo, no hardware): the deploy
    loaded and its kinds looked up read importlib.metadata's entry points once, and import the law
    and the agent modules it names, no other."""
    code = textwrap.dedent("""
        import importlib.metadata as md, json, sys
        calls = []
        real = md.entry_points
        md.entry_points = lambda *a, **k: calls.append(1) or real(*a, **k)
        from agents.bus.deploy import load_deploy
        from agents.bus.registry import lookup
        loaded = load_deploy("deploy/paper-nominal.toml")
        for a in loaded.agents:
            lookup(a.kind)
        loaded.scenarios["nominal"].gains("ntsmc")
        mods = sorted(m for m in sys.modules if m.startswith(("agents.kernels.laws.", "agents.shells.", "agents.hardware.")))
        print(json.dumps([len(calls), mods, sorted(a.kind for a in loaded.agents)]))
    """)
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert p.returncode == 0, p.stderr
    calls, mods, agent_kinds = json.loads(p.stdout)
    assert calls == 1
    laws = {m.rsplit(".", 1)[1] for m in mods if m.startswith("agents.kernels.laws.")}
    assert laws == {"base", "observer", "source", "ntsmc"}  # the registry's helpers and the one law named
    assert not any(m.startswith(("agents.hardware.", "agents.shells.echo")) for m in mods), mods
    assert {"plant", "controller", "scheduler", "metrics", "recorder"} == set(agent_kinds)
