"""Screenshots of a recording as a person sees it: the real Rerun viewer (software-rendered, Vulkan on
llvmpipe) in a virtual X display, opened on the recording's own blueprint.

    python bench/viewer_screenshot.py [RUN.rrd] [--out docs/img/viewer-compare.png] [--tab N] [--browser]

Without RUN.rrd it runs ``twotank demo`` into a temporary directory first (≈ 30 s) and shoots its
recording. ``--tab N`` clicks the N-th tab (0: compare, as it opens) before the shot. ``--browser`` shoots the
browser path instead: ``twotank view --web`` and the page in headless Chromium (package ``chromium``). Prints the timings and the
file written; the README's screenshot is ``docs/img/viewer-compare.png``, made by this script.

Needs the Debian packages ``xvfb``, ``mesa-vulkan-drivers``, ``xdotool`` and ``imagemagick``
(``import``, the screen grab); ``.ci/run`` installs them. Every process it starts (Xvfb, the viewer) it stops by pid.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RERUN = Path(sys.executable).parent / "rerun"
WINDOW = (1600, 1000)  # the window, px; the viewer's own --screenshot-to renders it at 2 px per point


def missing_tools() -> list[str]:
    """The programs this needs that are not installed (empty: all there)."""
    need = ["Xvfb", "xdotool", "import"]
    out = [t for t in need if shutil.which(t) is None]
    if not Path("/usr/share/vulkan/icd.d").is_dir() or not any(Path("/usr/share/vulkan/icd.d").glob("lvp_icd*")):
        out.append("mesa-vulkan-drivers (lavapipe)")
    if not RERUN.exists():
        out.append(str(RERUN))
    return out


class Xvfb:
    """A virtual X display (``with Xvfb() as display: ...``), TCP off, Composite off (the viewer's
    wgpu surface renders opaque), stopped by pid at the end."""

    def __init__(self, size: tuple[int, int] = WINDOW):
        self.size = size
        self.proc: subprocess.Popen | None = None
        self.display = ""

    def __enter__(self) -> str:
        # -displayfd: Xvfb picks a free display number itself and writes it to the pipe (no race with
        # another Xvfb started at the same time, by another test run on this machine).
        r, w = os.pipe()
        self.proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", f"{self.size[0]}x{self.size[1]}x24",
                                      "-nolisten", "tcp", "-extension", "Composite"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, pass_fds=(w,))
        os.close(w)
        with os.fdopen(r) as f:
            n = f.readline().strip()
        if not n.isdigit():
            raise RuntimeError(f"Xvfb did not start (exit code {self.proc.poll()})")
        self.display = f":{n}"
        return self.display

    def __exit__(self, *exc) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def _env(display: str, home: Path) -> dict:
    env = dict(os.environ, DISPLAY=display, XDG_CONFIG_HOME=str(home / "config"), XDG_DATA_HOME=str(home / "data"),
               XDG_CACHE_HOME=str(home / "cache"), XDG_RUNTIME_DIR=str(home / "runtime"))
    (home / "runtime").mkdir(parents=True, exist_ok=True, mode=0o700)
    env.pop("WAYLAND_DISPLAY", None)
    return env


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _xdotool(env: dict, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["xdotool", *args], env=env, capture_output=True, text=True, timeout=10)


def screenshot(rrd: Path, png: Path, *, tab: int = 0, settle_s: float = 12.0, timeout_s: float = 60.0,
               until=None, until_s: float = 30.0) -> Path:
    """Open ``rrd`` in the Rerun viewer in a virtual display and write the screen to ``png``
    (WINDOW px). ``tab``: click that tab first (0: the first, as it opens). The pointer is parked in
    a corner (no hover tooltip in the picture); ``settle_s``: time for the software rasteriser to
    load and draw once the window is up. ``until(png) -> bool``: grab again every second, up to
    ``until_s`` more, until it holds (a loaded machine draws late). The viewer's own server is bound
    to 127.0.0.1, free port."""
    png = png.resolve()
    with tempfile.TemporaryDirectory() as tmp, Xvfb() as display:
        env = _env(display, Path(tmp))
        argv = [str(RERUN), str(rrd), "--bind", "127.0.0.1", "--port", str(_free_port()),
                "--window-size", f"{WINDOW[0]}x{WINDOW[1]}", "--hide-welcome-screen"]
        log = open(Path(tmp) / "viewer.log", "w+")
        viewer = subprocess.Popen(argv, env=env, stdout=log, stderr=subprocess.STDOUT)
        try:
            deadline = time.monotonic() + timeout_s
            while not _xdotool(env, "search", "--name", "Rerun").stdout.strip():
                if viewer.poll() is not None:
                    log.seek(0)
                    raise RuntimeError(f"the viewer exited with code {viewer.returncode} before showing a window:\n"
                                       + log.read()[-3000:])
                if time.monotonic() > deadline:
                    raise RuntimeError(f"no viewer window after {timeout_s:g} s")
                time.sleep(0.2)
            time.sleep(settle_s)
            if tab:  # tabs sit at y ≈ 43 px, "compare" first, then one per rig, ≈ 62 px apart from x ≈ 45
                _xdotool(env, "mousemove", str(45 + 62 * tab), "43", "click", "1")
            _xdotool(env, "mousemove", str(WINDOW[0] - 1), str(WINDOW[1] - 1))
            time.sleep(settle_s if tab else 3.0)  # a tab's views load when first shown
            subprocess.run(["import", "-window", "root", str(png)], env=env, check=True, timeout=30,
                           capture_output=True)
            give_up = time.monotonic() + until_s
            while until is not None and not until(png) and time.monotonic() < give_up:
                time.sleep(1.0)
                subprocess.run(["import", "-window", "root", str(png)], env=env, check=True, timeout=30,
                               capture_output=True)
        finally:
            viewer.send_signal(signal.SIGTERM)
            try:
                viewer.wait(5)
            except subprocess.TimeoutExpired:
                viewer.kill()
                viewer.wait()
            log.close()
        return png


def browser_screenshot(rrd: Path, png: Path, *, budget_ms: int = 60000) -> Path:
    """The browser path: ``twotank view RRD --web 127.0.0.1:PORT`` serves the web viewer and the
    recording, headless Chromium (software WebGL through SwiftShader) opens the printed address and
    writes the page to ``png`` after ``budget_ms`` of virtual time. Needs the ``chromium`` package."""
    png = png.resolve()
    port = _free_port()
    grpc = _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, XDG_CONFIG_HOME=f"{tmp}/c", XDG_DATA_HOME=f"{tmp}/d", XDG_CACHE_HOME=f"{tmp}/k")
        view = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "view", str(rrd), "--web", f"127.0.0.1:{port}",
                                 "--grpc-port", str(grpc)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        try:
            url = ""
            while not url:
                line = view.stdout.readline()
                if not line:
                    raise RuntimeError(f"twotank view --web exited with code {view.wait()}")
                if line.strip().startswith("open "):
                    url = line.split("open", 1)[1].strip()
            # Twice, one profile: the first load fills the cache with the viewer's wasm bundle (the
            # shot of a cold load catches its "Loading Application Bundle" screen), the second draws.
            for _ in range(2):
                p = subprocess.run(["chromium", "--headless=new", "--no-sandbox", "--disable-gpu-sandbox",
                                    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                                    f"--window-size={WINDOW[0]},{WINDOW[1]}", f"--virtual-time-budget={budget_ms}",
                                    f"--screenshot={png}", f"--user-data-dir={tmp}/chromium", url], env=env,
                                   capture_output=True, text=True, timeout=budget_ms / 1000 + 120)
            if p.returncode != 0 or not png.exists():
                raise RuntimeError(f"chromium failed ({p.returncode}): {p.stderr[-2000:]}")
        finally:
            view.send_signal(signal.SIGINT)
            try:
                view.wait(10)
            except subprocess.TimeoutExpired:
                view.kill()
                view.wait()
    return png


def shrink(src: Path, dst: Path, width: int = 1400, colors: int = 256) -> Path:
    """A README-sized copy: ``width`` px wide, a palette of ``colors`` (≈ 1 MB → < 200 KB)."""
    from PIL import Image

    im = Image.open(src).convert("RGB")
    h = round(im.height * width / im.width)
    im = im.resize((width, h), Image.LANCZOS).quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    dst.parent.mkdir(parents=True, exist_ok=True)
    im.save(dst, optimize=True)
    return dst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rrd", nargs="?", type=Path, help="a recording (default: run `twotank demo` first)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img" / "viewer-compare.png")
    ap.add_argument("--tab", type=int, default=0, help="click this tab first (0: compare, as it opens)")
    ap.add_argument("--browser", action="store_true",
                    help="the web viewer in headless Chromium instead (twotank view --web), not the native one")
    args = ap.parse_args(argv)
    miss = ["chromium"] if args.browser and shutil.which("chromium") is None else ([] if args.browser else missing_tools())
    if miss:
        print(f"viewer_screenshot: missing: {', '.join(miss)} (apt-get install xvfb mesa-vulkan-drivers xdotool)",
              file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        rrd = args.rrd
        if rrd is None:
            t0 = time.monotonic()
            env = dict(os.environ, XDG_CONFIG_HOME=f"{tmp}/c", XDG_DATA_HOME=f"{tmp}/d", XDG_CACHE_HOME=f"{tmp}/k")
            subprocess.run([sys.executable, "-m", "agents.apps.cli", "demo", "--out", f"{tmp}/demo"], cwd=ROOT, env=env,
                           check=True, stdout=subprocess.DEVNULL)
            rrd = Path(tmp) / "demo" / "paper-demo.rrd"
            print(f"twotank demo: {time.monotonic() - t0:.1f} s")
        t0 = time.monotonic()
        if args.browser:
            full = browser_screenshot(rrd, Path(tmp) / "full.png")
        else:
            full = screenshot(rrd, Path(tmp) / "full.png", tab=args.tab)
        print(f"viewer open → screenshot: {time.monotonic() - t0:.1f} s")
        out = shrink(full, args.out)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
