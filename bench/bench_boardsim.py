"""Figures of the firmware in the loop (agents/hardware/boardsim.py, deploy/arduino/boardsim):

1. the floor: the board simulator unpaced (``--speed 0``), board seconds per CPU second: how much
   faster than real time one core runs the firmware;
2. a realtime run of deploy/rig-firmware.toml (bridge + BC + scheduler + metrics + recorder against
   the firmware): board time vs wall time (and the slip: wall time the board fell behind and did
   not make up), the CPU the board simulator takes (harness, and the Python plant beside it), as
   ratios to the floor; the latency sample -> pump command through the firmware, in board time
   (the sample frame leaving the UART -> the P frame answering it fully in -> pin 9's duty
   following it), and the bridge's own (sample frame read -> P frame written, wall time);
3. the firmware bugs the board simulator found, shown on the firmware before and after the fix
   (the sketch at the commit before the fix, from git): the PWM duty of a 7.1 V command, and a
   frame with a field of 14 digits.

    python bench/bench_boardsim.py [--duration 60] [--keep DIR]

Needs the toolchain of deploy/arduino (gcc-avr, avr-libc, arduino-core-avr, simavr, libsimavr-dev,
libelf-dev). Figures taken on a shared machine are noisy: compare the ratios, and the load average
printed with them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import serial

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from agents.hardware import protocol as p  # noqa: E402

ARDUINO = ROOT / "deploy" / "arduino"
FIX_COMMIT_SUBJECT = "Firmware in the loop: the compiled Mega firmware in simavr"  # the commit that fixed them


def build(script: str, out: Path, arduino: Path = ARDUINO) -> float:
    t0 = time.monotonic()
    r = subprocess.run(["bash", str(arduino / script)], env={**os.environ, "BUILD_DIR": str(out)},
                       capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"{script} failed:\n{r.stderr}")
    return time.monotonic() - t0


def unpaced(harness: Path, elf: Path, board_s: float) -> dict:
    """Run the firmware unpaced for board_s of board time: board s, wall s, CPU s."""
    proc = subprocess.Popen([str(harness), "--elf", str(elf), "--speed", "0", "--tick-us", "100000"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    proc.stdin.write("a 1000 1000\n")
    proc.stdin.flush()
    for line in proc.stdout:
        if line.startswith("t ") and int(line.split()[1]) >= board_s * 1e6:
            break
    proc.stdin.write("q\n")
    proc.stdin.close()
    end = [ln for ln in proc.stdout if ln.startswith("end ")][-1].split()
    proc.wait(10)
    return {"board_s": int(end[1]) / 1e6, "wall_s": int(end[2]) / 1e6, "cpu_s": int(end[3]) / 1e6}


def realtime_run(tmp: Path, elf: Path, harness: Path, duration_s: float) -> tuple[dict, dict, list[dict]]:
    """deploy/rig-firmware.toml for duration_s: (board figures, bridge run.end data, board trace)."""
    rig = (ARDUINO.parent / "rig" / "firmware.toml").read_text()
    rig = rig.replace('port = "/tmp/twotank-rig-firmware"', f'port = "{tmp / "rig-link"}"')
    rig = rig.replace('firmware = ""', f'firmware = "{elf}"').replace('harness = ""', f'harness = "{harness}"')
    (tmp / "rig.toml").write_text(rig)
    trace = tmp / "board-trace.jsonl"
    out = tmp / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "XDG_CONFIG_HOME": str(tmp / "cfg"),
           "XDG_DATA_HOME": str(tmp / "data"), "XDG_CACHE_HOME": str(tmp / "cache")}
    cmd = [sys.executable, "-m", "agents.apps.cli", "run", "deploy/rig-firmware.toml", "--out", str(out), "--no-progress",
           "--set", f"duration_s={duration_s}", "--set", f"rigs.0.agents.plant.config={tmp / 'rig.toml'}",
           "--set", f"rigs.0.agents.board.config={tmp / 'rig.toml'}", "--set", f"rigs.0.agents.board.trace={trace}"]
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=duration_s * 3 + 120)
    if r.returncode:
        sys.exit(f"twotank run failed ({r.returncode}):\n{r.stderr[-3000:]}")
    log = (out / "logs" / "nominal.board.log").read_text()
    line = [ln for ln in log.splitlines() if "event boardsim.stats" in ln][-1]
    fig = {}
    for item in line.split("board simulator: ", 1)[1].split(", "):
        k, v = item.rsplit(" ", 1)
        fig[k] = float(v)
    events = [json.loads(x) for x in (out / "events.jsonl").read_text().splitlines()]
    end = next(e["data"] for e in events if e["kind"] == "run.end" and e["source"] == "plant")
    tr = [json.loads(x) for x in trace.read_text().splitlines() if x]
    return fig, end, tr


class Host:
    def __init__(self, link: str):
        self.port = serial.Serial(link, 115200, timeout=0.05)
        self.port.reset_input_buffer()
        self.parser = p.Parser(p.BOARD_FRAMES)
        self.seq = 0

    def send(self, make):
        self.seq += 1
        self.port.write(p.encode(make(self.seq)))

    def samples(self, duration_s: float) -> list:
        out, end = [], time.monotonic() + duration_s
        while time.monotonic() < end:
            out += [f for f in self.parser.feed(self.port.read(512)) if type(f) is p.Sample]
        return out


def probe_bugs(tmp: Path, elf: Path, harness: Path, name: str) -> dict:
    """On one firmware: the duty of P 7100 mV, and whether a 14-digit field is accepted."""
    link = str(tmp / f"{name}-link")
    trace = tmp / f"{name}-trace.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "emulate-rig", "--firmware", str(elf), "--link", link,
                             "--trace", str(trace), "--set", f"harness={harness}"],
                            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        proc.stdout.readline()
        h = Host(link)
        h.send(p.VersionReq)
        h.send(lambda s: p.SetPeriod(s, 20))
        h.send(lambda s: p.SetWatchdog(s, 60000))
        h.send(lambda s: p.PumpCmd(s, 7100))
        h.samples(0.3)
        h.seq += 1
        body = b"P,%d,00000000009000" % h.seq
        h.port.write(b"$%s*%04X\n" % (body, p.crc16(body)))
        s = h.samples(0.3)[-1]
        h.port.close()
    finally:
        proc.terminate()
        proc.wait(10)
    duties = [json.loads(x)["duty"] for x in trace.read_text().splitlines() if '"ev": "duty"' in x]
    d = [x for x in duties if x not in (0,)][0]
    return {"duty_7100": d, "volts_7100": d / 255 * 12.0, "14_digits_accepted": s.pump_mv == 9000, "rx_bad": s.rx_bad}


def old_firmware(tmp: Path) -> Path | None:
    """The sketch as it was before the fix (from git), built; None if git cannot show it."""
    r = subprocess.run(["git", "-C", str(ROOT), "log", "--format=%H", f"--grep={FIX_COMMIT_SUBJECT}", "-n", "1"],
                       capture_output=True, text=True)
    commit = r.stdout.strip()
    if not commit:
        return None
    old = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}^:deploy/arduino/twotank_rig/twotank_rig.ino"],
                         capture_output=True, text=True)
    if old.returncode:
        return None
    tree = tmp / "arduino-before"
    shutil.copytree(ARDUINO, tree, ignore=shutil.ignore_patterns("boardsim"))
    (tree / "twotank_rig" / "twotank_rig.ino").write_text(old.stdout)
    build("build.sh", tmp / "fw-before", tree)
    return tmp / "fw-before" / "twotank_rig.elf"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="realtime run, s (default 60)")
    ap.add_argument("--keep", default=None, metavar="DIR", help="work in DIR and keep it (default: a temp dir)")
    args = ap.parse_args()
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_boardsim-"))
    tmp.mkdir(parents=True, exist_ok=True)
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} at start (shared: figures are noisy)")
    t_fw = build("build.sh", tmp / "fw")
    t_h = build("build-boardsim.sh", tmp / "harness")
    elf, harness = tmp / "fw" / "twotank_rig.elf", tmp / "harness" / "twotank_boardsim"
    print(f"build: firmware {t_fw:.1f} s, board simulator {t_h:.1f} s")

    floor = unpaced(harness, elf, 10.0)
    speed_max = floor["board_s"] / floor["cpu_s"]
    print(f"floor (unpaced, 10 s of board time): {floor['cpu_s']:.2f} s CPU, {floor['wall_s']:.2f} s wall: "
          f"one core runs the firmware at {speed_max:.2f}x real time")

    fig, end, tr = realtime_run(tmp, elf, harness, args.duration)
    cpu_per_board = fig["cpu_s"] / fig["board_s"]
    print(f"realtime run of deploy/rig-firmware.toml, {args.duration:g} s (bridge, bc, scheduler, metrics, recorder, "
          f"load average now {os.getloadavg()[0]:.1f}):")
    print(f"  board time {fig['board_s']:.2f} s in {fig['wall_s']:.2f} s wall: {fig['board_per_wall']:.4f} board s per "
          f"wall s; slip {fig['slip_s']:.3f} s (fell behind > 20 ms and did not make it up)")
    ticks = [r for r in tr if r["ev"] == "tick"]
    lag = [r["wall"] - r["slip"] - r["t"] for r in ticks[len(ticks) // 10:]]
    if lag:
        lag.sort()
        print(f"  board clock vs wall clock (slip removed): median {lag[len(lag) // 2] * 1e3:+.2f} ms, "
              f"p99 {lag[int(0.99 * (len(lag) - 1))] * 1e3:+.2f} ms")
    print(f"  harness CPU {fig['cpu_s']:.2f} s = {fig['cpu_per_wall'] * 100:.1f} % of a core over the wall time; "
          f"{cpu_per_board:.3f} CPU s per board s = {cpu_per_board * speed_max:.2f}x the floor's; the Python plant "
          f"beside it {fig.get('plant_cpu_s', float('nan')):.2f} s "
          f"({fig.get('plant_cpu_s', float('nan')) / fig['wall_s'] * 100:.1f} % of a core)")
    print(f"  sample -> pump through the firmware (board time): sample frame on the wire "
          f"{fig.get('sample_wire_p50_ms', float('nan')):.2f} ms (p50); its end -> the P frame in "
          f"p50 {fig.get('sample_to_cmd_p50_ms', float('nan')):.2f} ms, p99 {fig.get('sample_to_cmd_p99_ms', float('nan')):.2f} ms; "
          f"P in -> duty p50 {fig.get('cmd_to_duty_p50_ms', float('nan')):.2f} ms "
          f"(n {fig.get('cmd_to_duty_n', 0):.0f}, duty changes only)")
    print(f"  the bridge (wall): sample frame read -> P frame written p50 {end.get('latency_p50_ms', float('nan')):.2f} ms, "
          f"p99 {end.get('latency_p99_ms', float('nan')):.2f} ms; frames {end.get('frames')}, corrupted "
          f"{end.get('corrupted')}, watchdog trips {end.get('watchdog_trips')}")

    before = old_firmware(tmp)
    after = probe_bugs(tmp, elf, harness, "after")
    rows = [("after the fix", after)]
    if before is not None:
        rows.insert(0, ("before the fix", probe_bugs(tmp, before, harness, "before")))
    print("firmware bugs found by the board simulator:")
    for name, r in rows:
        print(f"  {name:>15}: P 7100 mV -> duty {r['duty_7100']} = {r['volts_7100']:.4f} V on the pump; "
              f"a 14-digit field {'ACCEPTED' if r['14_digits_accepted'] else 'rejected'} (rx_bad {r['rx_bad']})")
    if before is None:
        print("  (the firmware before the fix: not found in git history)")
    print("  bridge (Python side): a board that rebooted on the same port (hello unasked) was left at its boot "
          "period and watchdog; now W and T are sent again (tests/test_rig_firmware_loop.py)")
    if not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
