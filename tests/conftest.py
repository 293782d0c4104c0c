"""Fixtures shared by the tests."""

from __future__ import annotations

import compileall
import os
import resource
import sys
import time
from pathlib import Path

import pytest
import zenoh
from labnet import free_port

ROOT = Path(__file__).resolve().parents[1]

#: The modules whose tests run on the wall clock (realtime runs, the emulated rig, the board
#: simulator, watchdogs, stalls): marked ``realtime``, and run one after another on one
#: pytest-xdist worker (the board simulator's on a second one, :data:`BOARD`). That also keeps
#: apart the tests that share something machine-wide, all of them realtime: the emulated rig's pty
#: link (deploy/rig/emulated.toml's ``port``: test_rig_bridge, test_identify_rig, test_papercuts'
#: rig run), the network namespaces (test_netlab). A module of mostly flat-out lock-step runs marks
#: its realtime tests itself (``@pytest.mark.realtime``: test_launcher.py, test_launcher_ends.py,
#: test_papercuts.py, test_placement.py), so that those runs yield and stay off the realtime chain.
REALTIME = {
    "test_agents_safety.py", "test_bumpless.py", "test_events.py", "test_faults.py", "test_flood.py",
    "test_identify_rig.py", "test_lifecycle.py", "test_manifest.py", "test_metrics_gaps.py", "test_model_chain.py",
    "test_monitor.py", "test_netlab.py", "test_operator.py", "test_plant_side.py",
    "test_recorder_kill.py", "test_recorder_live.py", "test_restart.py", "test_rig_bridge.py", "test_rig_emulator.py", "test_rig_firmware.py",
    "test_rig_firmware_loop.py", "test_rig_vs_sim.py", "test_spoofing.py", "test_view_web.py",
}


#: The realtime tests of the compiled firmware in the board simulator (simavr, its own pty links):
#: one group of their own (one worker builds the firmware, once), beside the other realtime tests
#: for the ~45 s they take. What they check is in board time, which the firmware's clock keeps.
BOARD = {"test_rig_firmware.py", "test_rig_firmware_loop.py"}


def pytest_collection_modifyitems(config, items):
    """Mark the tests of :data:`REALTIME` and put the realtime tests in two groups (the board
    simulator's, :data:`BOARD`, and the others), each run one after another on one worker
    (``--dist loadgroup``). Four workers free to run any test beside any other missed realtime
    deadlines (a liveliness loss seen 9 periods late, a sample lost in a 40 s realtime run): a
    realtime test now runs beside lock-step tests, which yield to it (:func:`_priority`), and for
    at most the board group's time beside one realtime test. The realtime groups go first: theirs
    is the suite's longest chain."""
    for item in items:
        if item.path.name in REALTIME:
            item.add_marker(pytest.mark.realtime)
        if item.get_closest_marker("realtime") and item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group("realtime-board" if item.path.name in BOARD else "realtime"))
    items.sort(key=lambda it: not it.get_closest_marker("realtime"))  # stable: files keep their order


def pytest_configure(config):
    """Once, before any worker: the project's modules compiled to bytecode (:func:`_compile_project`).
    In a pytest-xdist worker: start Zenoh's runtime threads now, at this process's priority.
    Linux gives each thread its own niceness, inherited by the threads it creates: Zenoh's pools
    (app, net, acc, rx, tx), started lazily by the first session, would otherwise keep the +10 of
    the first test that opens one (:func:`_priority`), and a realtime test's own observer
    session in this process would lag behind its agents."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        _start_zenoh_threads()
    else:
        _compile_project()


def _compile_project() -> None:
    """``agents`` and ``twotank_msgs`` compiled to ``__pycache__`` (what pip does for an installed
    package, not for an editable checkout), where Python would not write them itself
    (PYTHONDONTWRITEBYTECODE, set on the project's machines): otherwise every process a test
    starts compiles the project's ~100 modules from source again, 0.05-0.1 s of CPU each."""
    if sys.dont_write_bytecode:
        for pkg in ("agents", "twotank_msgs"):
            compileall.compile_dir(ROOT / pkg, quiet=2)  # a read-only checkout: no bytecode, no noise


def _start_zenoh_threads() -> None:
    """A router and a client on 127.0.0.1 in this process, one sample between them, closed."""
    ep = f"tcp/127.0.0.1:{free_port()}"

    def conf(mode: str, key: str) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", f'"{mode}"')
        c.insert_json5(key, f'["{ep}"]')
        c.insert_json5("scouting/multicast/enabled", "false")
        c.insert_json5("scouting/gossip/enabled", "false")
        if mode == "client":
            c.insert_json5("connect/timeout_ms", "5000")
        return c

    router = zenoh.open(conf("router", "listen/endpoints"))
    client = zenoh.open(conf("client", "connect/endpoints"))
    got = []
    sub = client.declare_subscriber("twotank-test/warm-up", lambda smp: got.append(1))
    deadline = time.monotonic() + 5
    while not got and time.monotonic() < deadline:
        router.put("twotank-test/warm-up", b"x")
        time.sleep(0.01)
    sub.undeclare()
    client.close()
    router.close()


def _may_renice() -> bool:
    """Can this process lower its niceness back (root, or an RLIMIT_NICE that allows it)?"""
    if os.geteuid() == 0:
        return True
    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)
    return soft == resource.RLIM_INFINITY or 20 - soft <= os.getpriority(os.PRIO_PROCESS, 0)


@pytest.fixture(autouse=True)
def _priority(request):
    """Under pytest-xdist (the README's test command) tests run side by side. One that is not
    marked ``realtime`` runs, with every process it starts, at niceness +10: a lock-step run or a
    sweep going flat out then leaves the CPU to a realtime test beside it, which sees the machine
    it would see alone (its deadlines, watchdogs and lost-sample counts are what it checks)."""
    if not os.environ.get("PYTEST_XDIST_WORKER") or request.node.get_closest_marker("realtime") or not _may_renice():
        yield
        return
    old = os.getpriority(os.PRIO_PROCESS, 0)  # Linux: the calling thread's, which its children inherit
    os.setpriority(os.PRIO_PROCESS, 0, min(19, old + 10))
    try:
        yield
    finally:
        os.setpriority(os.PRIO_PROCESS, 0, old)


@pytest.fixture
def env(tmp_path):
    """The environment of a subprocess started as a user would: the project on PYTHONPATH, and
    Rerun's (and anything else's) config and data under the test's temp dir, not the home folder."""
    return dict(os.environ, PYTHONPATH=str(ROOT), XDG_CONFIG_HOME=str(tmp_path / "xdg_config"),
                XDG_DATA_HOME=str(tmp_path / "xdg_data"))


@pytest.fixture(scope="session")
def firmware_binaries(tmp_path_factory):
    """(firmware .elf, board simulator) built once per session by deploy/arduino's scripts
    (tests/firmware.py: a missing toolchain skips, or fails under CI=true)."""
    from firmware import build

    return build(tmp_path_factory.mktemp("firmware-build"))
