"""Where the time goes when a finished 3-rig run opens in the web viewer of a software-rendered
browser, and what the recorder's compaction of a finished recording changes.

    flock /work/suite.lock python bench/bench_webviewer.py [RUN_DIR] [--budget-s 240] [--xvfb]

Without a recording it runs ``deploy/paper-demo.toml`` (3 rigs, 1000 s, lock-step: what ``twotank
demo`` runs) with the recorder's compaction off, so the file is the one written live. Then, for the
recording as written and compacted (:func:`agents.shells.recorder.rrd.compact`: what the recorder
does when a run ends; here ``twotank export --rrd``'s rebuild from the run's archive, which closes
through the same writer).

A third recording, the same three rigs for 10 s, gives the viewers' fixed cost (the app, its
first frames), whatever a recording holds. For each it prints:

- the recording: file size, chunks (count, static, rows and bytes per chunk: median / p90 / max),
  entities, blueprint stores; the time the compaction took;
- the floor: the native viewer (Vulkan on lavapipe, in Xvfb), time until the compare tab's layout
  is drawn and until the whole run is on screen (the reference drawn to the right end of the plot);
- the web viewer (``twotank view --web``) in Debian's ``chromium`` (headless, WebGL on SwiftShader;
  ``--xvfb``: a window in Xvfb), driven by Debian's ``chromedriver`` over WebDriver (plain HTTP):
  time to the page, to the layout, to the first data, to the whole run on screen, or the share of
  the run on screen when ``--budget-s`` runs out; the time a screenshot takes (a frame of the
  software renderer, whatever it draws); and, once the whole run was on screen, the same page
  opened again (the viewer's code in the browser's caches: what a second look costs).

Timings are of a shared 2-core machine: run it under the lock, read them as ratios to the native
floor measured in the same run. Every process it starts (the run, Xvfb, viewers, chromedriver,
chromium) it stops by pid. Needs xvfb, mesa-vulkan-drivers, imagemagick, chromium, chromium-driver.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import viewer_screenshot as vs  # noqa: E402
from agents.shells.recorder import rrd as rrdmod  # noqa: E402

FULL = 0.97  #: the share of the run on screen that counts as "the whole run"
WINDOW = vs.WINDOW


def stats(path: Path) -> dict:
    """The recording's shape: bytes, chunks of the recording store (rows, bytes), entities, blueprints."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    chunks = list(reader.stream().to_chunks())
    rows = np.array([c.num_rows for c in chunks])
    size = np.array([c.to_record_batch().nbytes for c in chunks])
    q = lambda a: f"{np.median(a):.0f} / {np.percentile(a, 90):.0f} / {a.max():.0f}"  # noqa: E731
    return {"MB": path.stat().st_size / 1e6, "chunks": len(chunks), "static": int(sum(c.is_static for c in chunks)),
            "rows/chunk (median/p90/max)": q(rows), "bytes/chunk (median/p90/max)": q(size),
            "entities": len({c.entity_path for c in chunks}), "blueprint stores": len(reader.blueprints())}


def progress(png: bytes | Path) -> float | None:
    """The share of the run on screen in the compare tab's h1 plot: how far right the traces (the
    reference and every rig's h1: any saturated colour below the legend) are drawn, from t = 0 at
    the plot's left (the reference's start) to the plot's right end (10 px before the separator
    from the final metrics, found as a vertical line). 0 when the run's start is not in view (the
    live layout: a window following the end). None: no layout yet."""
    img = np.asarray(Image.open(io.BytesIO(png) if isinstance(png, bytes) else png).convert("RGB")).astype(int)
    h, w, _ = img.shape
    top = img[int(0.1 * h): int(0.45 * h)]
    sep = None
    for x in range(int(0.55 * w), int(0.75 * w)):
        col, left, right = top[:, x], top[:, x - 4], top[:, min(w - 1, x + 4)]
        if ((np.abs(col - left).sum(1) > 12) & (np.abs(col - right).sum(1) > 12)).mean() > 0.95:
            sep = x
            break
    if sep is None:
        return None
    plot = img[int(0.1 * h): int(0.45 * h), :sep]
    r, g, b = plot[..., 0], plot[..., 1], plot[..., 2]
    gold = (r > 200) & (g > 140) & (g < 225) & (b < 90)  # the reference, on a dark or a light theme
    at = np.flatnonzero(gold.any(axis=0))
    if at.size < 20:
        return 0.0
    ys = [np.flatnonzero(gold[:, c]).mean() for c in at]
    if not np.mean(ys[:5]) > np.mean(ys[-5:]) + 10:  # paper-demo's reference starts at 4 cm, ends higher:
        return 0.0  # no start of the run on screen (a window following the end, not the whole run)
    below = plot[int(0.1 * h):]  # under the legend: the traces of every rig, any saturated colour
    cols = np.flatnonzero(((below.max(-1) - below.min(-1)) > 60).any(axis=0))
    return float(min(1.0, (cols.max() - at.min()) / max(1, sep - 10 - at.min())))


class Timeline:
    """When each stage was first seen, s from the start: layout drawn, first data, whole run."""

    #: a directory to write every screenshot to, with a line per screenshot on stdout (--shots)
    log: Path | None = None

    def __init__(self):
        self.t0 = time.monotonic()
        self.layout = self.first = self.full = None
        self.share = 0.0
        self.shots: list[float] = []
        self.last: bytes | None = None  # the last screenshot (PNG)

    def see(self, png, shot_s: float) -> bool:
        """Account one screenshot (taken in ``shot_s``); True once the whole run is on screen."""
        now = time.monotonic() - self.t0
        self.shots.append(shot_s)
        self.last = png if isinstance(png, bytes) else Path(png).read_bytes()
        p = progress(png)
        if self.log is not None:
            (self.log / f"{len(self.shots):03d}-{now:06.1f}s.png").write_bytes(self.last)
            print(f"    {now:6.1f} s  screenshot {shot_s:5.2f} s  {'no layout' if p is None else f'{100 * p:.0f} % of the run'}",
                  flush=True)
        if p is not None and self.layout is None:
            self.layout = now
        if p and self.first is None:
            self.first = now
        self.share = max(self.share, p or 0.0)
        if p is not None and p >= FULL and self.full is None:
            self.full = now
        return self.full is not None

    def figures(self) -> dict:
        f = lambda x: "-" if x is None else f"{x:.1f} s"  # noqa: E731
        return {"layout": f(self.layout), "first data": f(self.first),
                "whole run": f(self.full) if self.full is not None else f"not in the budget ({100 * self.share:.0f} % on screen)",
                "screenshot (median)": f"{np.median(self.shots):.2f} s" if self.shots else "-"}


def native(path: Path, budget_s: float, keep: Path | None = None) -> dict:
    """The native viewer (the floor): Xvfb, ``rerun FILE``, a screen grab every 0.5 s."""
    with tempfile.TemporaryDirectory() as tmp, vs.Xvfb() as display:
        env = vs._env(display, Path(tmp))
        png = Path(tmp) / "shot.png"
        viewer = subprocess.Popen([str(vs.RERUN), str(path), "--bind", "127.0.0.1", "--port", str(vs._free_port()),
                                   "--window-size", f"{WINDOW[0]}x{WINDOW[1]}", "--hide-welcome-screen"],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        tl = Timeline()
        try:
            while time.monotonic() - tl.t0 < budget_s and viewer.poll() is None:
                t = time.monotonic()
                if subprocess.run(["import", "-window", "root", str(png)], env=env, capture_output=True,
                                  timeout=60).returncode == 0 and tl.see(png, time.monotonic() - t):
                    break
                time.sleep(0.5)
        finally:
            stop(viewer)
    _keep(tl, keep)
    return tl.figures()


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> None:
    """Stop a process this bench started, by pid (``sig``, then SIGKILL after 15 s)."""
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _keep(tl: Timeline, keep: Path | None) -> None:
    """The last screenshot to ``keep`` (a .png path), if asked and there is one."""
    if keep is not None and tl.last is not None:
        keep.parent.mkdir(parents=True, exist_ok=True)
        keep.write_bytes(tl.last)


class WebDriver:
    """The few W3C WebDriver calls this needs (plain HTTP + JSON to Debian's chromedriver)."""

    def __init__(self, port: int):
        self.base = f"http://127.0.0.1:{port}"
        self.session = ""

    def call(self, method: str, path: str, body: dict | None = None, timeout: float = 300.0):
        """The ``value`` of the reply; RuntimeError with chromedriver's message on an error."""
        req = urllib.request.Request(self.base + path, method=method, headers={"Content-Type": "application/json"},
                                     data=json.dumps(body).encode() if body is not None else None)
        try:
            with urllib.request.urlopen(req, timeout=timeout) as r:
                return json.loads(r.read())["value"]
        except urllib.error.HTTPError as e:
            value = json.loads(e.read() or b"{}").get("value", {})
            raise RuntimeError(f"{method} {path}: {value.get('error', e.code)}: "
                               f"{str(value.get('message', '')).splitlines()[0:1]}") from None

    def start(self, args: list[str]) -> None:
        caps = {"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": {
            "binary": shutil.which("chromium"), "args": args}}}}
        self.session = self.call("POST", "/session", caps)["sessionId"]

    def open(self, url: str) -> None:
        self.call("POST", f"/session/{self.session}/url", {"url": url})

    def screenshot(self) -> bytes:
        return base64.b64decode(self.call("GET", f"/session/{self.session}/screenshot"))

    def quit(self) -> None:
        if self.session:
            self.call("DELETE", f"/session/{self.session}", timeout=60)


def web(path: Path, budget_s: float, xvfb: bool, keep: Path | None = None) -> dict:
    """``twotank view FILE --web`` in chromium (headless or in Xvfb): timeline to the whole run."""
    port, grpc, drv = vs._free_port(), vs._free_port(), vs._free_port()
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory() as tmp, (vs.Xvfb() if xvfb else _nothing()) as display:
        env = dict(os.environ, XDG_CONFIG_HOME=f"{tmp}/c", XDG_DATA_HOME=f"{tmp}/d", XDG_CACHE_HOME=f"{tmp}/k")
        if display:
            env["DISPLAY"] = display
        try:
            view = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "view", str(path), "--web",
                                     f"127.0.0.1:{port}", "--grpc-port", str(grpc)], cwd=ROOT, env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            procs.append(view)
            url = _served_url(view)
            procs.append(subprocess.Popen(["chromedriver", f"--port={drv}"], env=env, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL))
            wait_port(drv)
            wd = WebDriver(drv)
            # WebGL on SwiftShader: what a machine without a GPU gets (ANGLE on Vulkan/lavapipe, the
            # native viewer's software renderer, gives this chromium no WebGL 2, headless or in Xvfb)
            args = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                    f"--window-size={WINDOW[0]},{WINDOW[1]}", f"--user-data-dir={tmp}/profile"]
            wd.start(args if xvfb else ["--headless=new", *args])
            try:
                out = _watch(wd, url, budget_s, keep)
                if "not in the budget" not in out["whole run"]:  # again, the app in the browser's caches
                    wd.open("about:blank")
                    again = _watch(wd, url, budget_s, None)
                    out.update({f"again, warm: {k}": v for k, v in again.items() if k in ("layout", "whole run")})
                return out
            finally:
                wd.quit()
        finally:
            for p in reversed(procs):  # chromedriver (its chromium is gone with the session), then twotank view
                stop(p, signal.SIGINT if p is procs[0] else signal.SIGTERM)


def _watch(wd: WebDriver, url: str, budget_s: float, keep: Path | None) -> dict:
    """Open ``url``, then a screenshot every 0.5 s until the whole run is on screen or the budget ends."""
    tl = Timeline()
    wd.open(url)
    page = time.monotonic() - tl.t0
    failed: list[str] = []
    while time.monotonic() - tl.t0 < budget_s:
        t = time.monotonic()
        try:
            shot = wd.screenshot()
        except RuntimeError as e:  # the renderer did not give a frame in chromedriver's time
            failed.append(str(e))
            continue
        if tl.see(shot, time.monotonic() - t):
            break
        time.sleep(0.5)
    _keep(tl, keep)
    out = {"page": f"{page:.1f} s", **tl.figures()}
    if failed:
        out["screenshots failed"] = f"{len(failed)} ({failed[-1]})"
    return out


class _nothing:
    """No Xvfb (headless chromium): a context giving no display."""

    def __enter__(self):
        return ""

    def __exit__(self, *exc):
        return None


def _served_url(view: subprocess.Popen) -> str:
    """The address ``twotank view --web`` prints to open."""
    while True:
        line = view.stdout.readline()
        if not line:
            raise RuntimeError(f"twotank view --web exited with code {view.wait()}")
        if line.strip().startswith("open "):
            return line.split("open", 1)[1].strip()


def wait_port(port: int, timeout_s: float = 30.0) -> None:
    """Until something accepts TCP connections on 127.0.0.1:``port``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.2)
    raise RuntimeError(f"chromedriver is not listening on {port} after {timeout_s:g} s")


def written_live(tmp: Path) -> Path:
    """deploy/paper-demo.toml (3 rigs, 1000 s, lock-step) with the recorder's compaction off: its directory."""
    out = tmp / "demo"
    t0 = time.monotonic()
    env = dict(os.environ, XDG_CONFIG_HOME=f"{tmp}/c", XDG_DATA_HOME=f"{tmp}/d", XDG_CACHE_HOME=f"{tmp}/k")
    subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-demo.toml", "--out", str(out),
                    "--no-progress", "--no-table", "--set", "rigs.0.agents.recorder.compact=false"],
                   cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    print(f"deploy/paper-demo.toml (recorder compaction off): {time.monotonic() - t0:.1f} s")
    return out


def small_run(tmp: Path) -> Path:
    """The same three rigs for 10 s (what the recorder writes: compacted): the viewers' fixed cost,
    whatever the recording holds."""
    out = tmp / "small"
    env = dict(os.environ, XDG_CONFIG_HOME=f"{tmp}/c", XDG_DATA_HOME=f"{tmp}/d", XDG_CACHE_HOME=f"{tmp}/k")
    subprocess.run([sys.executable, "-m", "agents.apps.cli", "run", "deploy/paper-demo.toml", "--out", str(out),
                    "--no-progress", "--no-table", "--set", "duration_s=10"],
                   cwd=ROOT, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return sorted(out.glob("*.rrd"))[0]


def compacted(run: Path, out: Path) -> Path:
    """The run's recording rebuilt from its archive and closed as the recorder closes it (compacted,
    the final layout its one blueprint): ``twotank export RUN --rrd OUT``'s code path."""
    from agents.apps.results.export import export, source_files

    mcap, _ = source_files(run)
    t0 = time.monotonic()
    r = export(mcap, out)
    c = r["compaction"]
    print(f"twotank export --rrd: {time.monotonic() - t0:.1f} s, of which the compaction {c['s']:.2f} s "
          f"({c['chunks_written']} data chunks written -> {c['chunks']} chunks, {c['bytes_before'] / 1e6:.1f} -> "
          f"{c['bytes_after'] / 1e6:.1f} MB)")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", nargs="?", type=Path, metavar="RUN_DIR",
                    help="a run's directory, its .rrd written live and its .mcap (default: run paper-demo)")
    ap.add_argument("--budget-s", type=float, default=240.0, help="give each viewer this long (s, default 240)")
    ap.add_argument("--xvfb", action="store_true", help="chromium in a window in Xvfb instead of headless")
    ap.add_argument("--skip-native", action="store_true", help="no native floor")
    ap.add_argument("--keep", type=Path, metavar="DIR", help="write each viewer's last screenshot there")
    ap.add_argument("--shots", type=Path, metavar="DIR", help="write every screenshot there (and a line for each)")
    ap.add_argument("--only", default="as-written,compacted,10-s-run", metavar="NAMES",
                    help="the recordings to measure, of as-written, compacted, 10-s-run (default: all three)")
    args = ap.parse_args(argv)
    if args.shots:
        args.shots.mkdir(parents=True, exist_ok=True)
        Timeline.log = args.shots
    miss = vs.missing_tools() + [t for t in ("chromium", "chromedriver") if shutil.which(t) is None]
    if miss:
        print(f"bench_webviewer: missing: {', '.join(miss)}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run = args.source or written_live(tmp)
        written = sorted(run.glob("*.rrd"))[0]
        done = compacted(run, tmp / "compacted.rrd")
        only = set(args.only.split(","))
        variants = [("as written", written), ("compacted", done)]
        if "10-s-run" in only:
            variants.append(("10 s run", small_run(tmp)))
        for name, path in variants:
            if name.replace(" ", "-") not in only:
                continue
            print(f"\n== {name}: {path}")
            for k, v in stats(path).items():
                print(f"  {k:<30} {v:.2f}" if isinstance(v, float) else f"  {k:<30} {v}")
            keep = (lambda v: args.keep / f"{name.replace(' ', '-')}.{v}.png") if args.keep else (lambda v: None)
            if not args.skip_native:
                for k, v in native(path, args.budget_s, keep("native")).items():
                    print(f"  native viewer, {k:<15} {v}", flush=True)
            where = "Xvfb" if args.xvfb else "headless"
            for k, v in web(path, args.budget_s, args.xvfb, keep("web")).items():
                print(f"  web viewer ({where}), {k:<26} {v}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
