"""What a person sees: a recording opened in the real Rerun viewer (software-rendered under Xvfb),
screenshotted, and the picture checked — the reference's gold and each rig's colour are on screen,
the whole run is in view (the traces reach the right edge of the plot), and nothing is left
loading. Needs xvfb, mesa-vulkan-drivers, xdotool, imagemagick (.ci/run installs them); under
CI=true a missing one fails the test."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agents.shells.recorder import mapping
from agents.shells.recorder.rrd import RrdWriter
from twotank_msgs import Levels, Metrics, Pump, Reference, keys, encode
from twotank_msgs.keys import Stream

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
import viewer_screenshot as vs  # noqa: E402


def _need_tools():
    miss = vs.missing_tools()
    if miss:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI must install: {', '.join(miss)}")
        pytest.skip(f"not installed: {', '.join(miss)}")


def _recording(path: Path, n: int = 3000) -> None:
    """Two rigs, 300 s: a ramp and a plateau, one pump chattering 0 ↔ 12 V."""
    w = RrdWriter(path, rigs=["a", "b"])
    wall = time.time_ns()
    for k in range(n):
        t = k * 0.1
        r = 4.0 + min(t, 50.0) * 0.12
        for i, rig in enumerate(("a", "b")):
            h1 = 4.0 + 6.0 * (1.0 - math.exp(-t / (20.0 + 10 * i)))
            w.ingest(keys.stream(rig, Stream.LEVELS), encode(Levels(t=t, seq=k, h1=h1, h2=0.4 * h1)), wall)
            w.ingest(keys.stream(rig, Stream.REFERENCE), encode(Reference(t=t, seq=k, r=r)), wall)
            u = (12.0 if k % 2 else 0.0) if i == 0 else 7.0
            w.ingest(keys.stream(rig, Stream.PUMP), encode(Pump(t=t, seq=k, u=u)), wall)
            if k == n - 1:
                w.ingest(keys.stream(rig, Stream.METRICS), encode(Metrics(t=t, seq=k, iae_cm_s=1.0, final=True)), wall)
        wall += 1000
    w.close()


def _near(img: np.ndarray, rgb, tol: int = 40) -> np.ndarray:
    return (np.abs(img[..., :3].astype(int) - np.asarray(rgb[:3])).sum(axis=-1) < tol)


def _tinted(img: np.ndarray, rgb, bg: int = 13, min_weight: float = 0.4, tol: float = 25.0) -> np.ndarray:
    """Pixels of colour ``rgb`` drawn over the plots' background ``bg`` with some opacity (a
    see-through or anti-aliased line): pixel − bg ≈ a·(rgb − bg), a ≥ ``min_weight``."""
    v = img[..., :3].astype(float) - bg
    d = np.asarray(rgb[:3], float) - bg
    a = v @ d / (d @ d)
    return (a >= min_weight) & (np.linalg.norm(v - a[..., None] * d, axis=-1) < tol)


def test_the_viewer_opens_a_finished_recording_on_the_whole_run(tmp_path):
    _need_tools()
    from PIL import Image

    rrd = tmp_path / "two.rrd"
    _recording(rrd)
    def drawn(p) -> bool:  # the plots are drawn (a loaded machine takes longer to get there)
        return _near(np.asarray(Image.open(p).convert("RGB")), mapping.REFERENCE_COLOR).sum() > 300

    png = vs.screenshot(rrd, tmp_path / "shot.png", settle_s=6.0, until=drawn, until_s=30.0)
    img = np.asarray(Image.open(png).convert("RGB"))
    h, w, _ = img.shape
    assert (w, h) == vs.WINDOW
    gold = _near(img, mapping.REFERENCE_COLOR)
    blue = _near(img, mapping.RIG_COLORS[0])
    red = _near(img, mapping.RIG_COLORS[1])
    assert gold.sum() > 300, "the reference (gold) is not on screen"
    assert blue.sum() > 300 and red.sum() > 300, "the rigs' colours are not on screen"
    # The whole run is in view: the reference is drawn across the levels plot, from its ramp (4 cm,
    # low on screen, at the left) to its plateau (10 cm, at the right edge). Rerun's default, 60 s
    # around t = 0, would leave the right of the plot empty; a window at the end, the ramp out.
    top = gold[: h // 2]
    cols = np.flatnonzero(top.any(axis=0))
    assert cols.size and cols.max() - cols.min() > 0.45 * w, (cols.min(), cols.max())
    rows_at = [np.flatnonzero(top[:, c]).mean() for c in cols]
    assert np.mean(rows_at[:10]) - np.mean(rows_at[-10:]) > 20, "no ramp at the left: not the whole run"


def _children(pid: int) -> list[int]:
    """The pids of ``pid``'s child processes (/proc/PID/task/*/children)."""
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except FileNotFoundError:  # the thread ended meanwhile
            pass
    return out


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie waiting for PID 1 to reap it is not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_stopping_twotank_view_stops_the_viewer_it_opened(tmp_path, sig):
    """`twotank view RUN.rrd` under Xvfb: once its window is up, SIGTERM (forwarded: the viewer is
    stopped and reaped) or SIGKILL (the viewer dies with its parent, PR_SET_PDEATHSIG) of `twotank
    view` leaves no viewer running (it was left running, reparented to PID 1)."""
    _need_tools()
    rrd = tmp_path / "two.rrd"
    _recording(rrd, n=300)
    with vs.Xvfb() as display:
        env = dict(vs._env(display, tmp_path / "home"), PYTHONPATH=str(ROOT))
        log = open(tmp_path / "view.log", "w")
        view = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "view", str(rrd)], cwd=ROOT, env=env,
                                stdout=log, stderr=subprocess.STDOUT)
        viewers: list[int] = []
        try:
            deadline = time.monotonic() + 45
            while not subprocess.run(["xdotool", "search", "--name", "Rerun"], env=env, capture_output=True,
                                     text=True).stdout.strip():
                assert view.poll() is None and time.monotonic() < deadline, (tmp_path / "view.log").read_text()
                time.sleep(0.2)
            viewers = _children(view.pid)
            assert viewers, "no viewer process under twotank view"
            view.send_signal(sig)
            view.wait(15)
            deadline = time.monotonic() + 10
            while any(map(_running, viewers)) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not [p for p in viewers if _running(p)], f"the viewer outlived twotank view ({sig.name})"
        finally:
            if view.poll() is None:
                view.kill()
                view.wait()
            for p in viewers:  # what this test started, by pid, if the assertion above failed
                if _running(p):
                    os.kill(p, signal.SIGKILL)
            log.close()


def test_the_compare_tab_shows_every_rigs_pump_beside_a_chattering_one(tmp_path):
    """Three rigs as the demo has them: NTSMC chattering 0 <-> 12 V the whole run, BC and IBC
    holding 7 V and 4 V. On the compare tab (where the viewer opens), each rig's pump command is
    on screen in its own colour: overlaid in one plot, NTSMC's min..max band covered the others'
    lines (agents.shells.recorder.mapping.compare_layout: one pump plot per rig)."""
    _need_tools()
    from PIL import Image

    rigs = ("bc", "ibc", "ntsmc")
    rrd = tmp_path / "three.rrd"
    w = RrdWriter(rrd, rigs=list(rigs))
    wall = time.time_ns()
    for k in range(3000):
        t = k * 0.1
        for rig, u in zip(rigs, (7.0, 4.0, 12.0 if k % 2 else 0.0)):
            w.ingest(keys.stream(rig, Stream.LEVELS), encode(Levels(t=t, seq=k, h1=8.0, h2=3.0)), wall)
            w.ingest(keys.stream(rig, Stream.PUMP), encode(Pump(t=t, seq=k, u=u)), wall)
        wall += 1000
    w.close()
    colour = {rig: mapping.RIG_COLORS[i] for i, rig in enumerate(rigs)}

    def pump_row(p) -> np.ndarray:  # the row of pump plots: below the levels, above the events
        img = np.asarray(Image.open(p).convert("RGB"))
        return img[int(0.5 * img.shape[0]): int(0.78 * img.shape[0])]

    def drawn(p) -> bool:
        return all(_tinted(pump_row(p), colour[r]).sum() > 300 for r in rigs)

    png = vs.screenshot(rrd, tmp_path / "compare.png", settle_s=6.0, until=drawn, until_s=30.0)
    row = pump_row(png)
    seen = {r: int(_tinted(row, colour[r]).sum()) for r in rigs}
    assert all(n > 300 for n in seen.values()), f"pump pixels of each rig's colour on the compare tab: {seen}"
