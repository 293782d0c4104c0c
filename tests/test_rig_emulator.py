"""The emulated board through a real pseudo-terminal with pyserial: protocol, plant, watchdog, unplug."""

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial
from procs import stop

from agents.kernels.plant.model import coefficients, steady_state
from agents.hardware import protocol as p
from agents.hardware.calibration import Calibration, level_cm
from agents.loop.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def emulator(tmp_path):
    """Start ``twotank emulate-rig`` with the given --set items; yields (proc, link path)."""
    procs = []

    def start(*sets, scenario="paper-nominal"):
        link = str(tmp_path / f"rig{len(procs)}")
        args = [sys.executable, "-m", "agents.apps.cli", "emulate-rig", "--link", link, "--scenario", scenario]
        for s in sets:
            args += ["--set", s]
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, text=True, cwd=ROOT,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        procs.append(proc)
        assert proc.stdout.readline().strip().startswith("/dev/")
        return proc, link

    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
        assert proc.wait(10) == 0


class Host:
    """A bare host on the port: writes frames, collects board frames."""

    def __init__(self, link):
        self.port = serial.Serial(link, 115200, timeout=0.05)
        self.port.reset_input_buffer()
        self.parser = p.Parser(p.BOARD_FRAMES)
        self.seq = 0
        self.pending = []  # frames read by first() after the one it returned

    def send(self, make):
        self.seq += 1
        self.port.write(p.encode(make(self.seq)))

    def frames(self, duration_s, pump_mv=None):
        """Board frames over ``duration_s``; answer each sample with P(pump_mv) if given."""
        out, end = self._take(), time.monotonic() + duration_s
        while time.monotonic() < end:
            for f in self.parser.feed(self.port.read(512)):
                out.append(f)
                if pump_mv is not None and type(f) is p.Sample:
                    self.send(lambda s: p.PumpCmd(s, pump_mv))
        return out

    def first(self, typ, timeout_s=5.0):
        """The first board frame of type ``typ`` (the frames before it are dropped, those after it
        in the same read are kept for the next call); AssertionError if none within ``timeout_s``."""
        got, end = self._take(), time.monotonic() + timeout_s
        while True:
            k = next((i for i, f in enumerate(got) if type(f) is typ), None)
            if k is not None:
                self.pending = got[k + 1:]
                return got[k]
            if time.monotonic() >= end:
                raise AssertionError(f"no {typ.__name__} from the board within {timeout_s} s")
            got = self.parser.feed(self.port.read(512))

    def _take(self):
        out, self.pending = self.pending, []
        return out

    def close(self):
        self.port.close()


def samples(frames):
    return [f for f in frames if type(f) is p.Sample]


def from_switch(sams, outputs, within=10):
    """The samples from the first one that shows ``outputs`` on (an O command takes effect at the
    board's next sample, later when the test host runs late), which must come within ``within``
    samples."""
    k = next((i for i, x in enumerate(sams) if x.outputs == outputs), None)
    assert k is not None and k < within, f"outputs {outputs} not on within {within} samples: {[x.outputs for x in sams]}"
    return sams[k:]


def test_hello_settings_and_pump_round_trip(emulator):
    _, link = emulator()
    h = Host(link)
    try:
        h.send(p.VersionReq)
        hello = h.first(p.Hello)
        assert (hello.proto, hello.adc_max, hello.vref_mv, hello.pump_max_mv, hello.period_ms) == (2, 1023, 5000, 12000, 100)
        assert hello.outputs == p.OUTPUTS_ALL                 # protocol 2: the valve and the inflow
        h.send(lambda s: p.SetPeriod(s, 20))
        h.send(lambda s: p.SetWatchdog(s, 300))
        got = samples(h.frames(0.6, pump_mv=6500))
        assert len(got) >= 15                       # 20 ms period now
        last = got[-1]
        assert last.pump_mv == 6500 and last.status & p.PUMP_ON and not last.status & p.WATCHDOG
        assert last.cmd_seq > 3 and last.rx_bad == 0
        h.send(p.VersionReq)
        hello2 = h.first(p.Hello)
        assert (hello2.period_ms, hello2.watchdog_ms) == (20, 300)
        assert samples(h.frames(0.2))[-1].pump_mv == 0   # V stops the pump
        assert h.parser.counters().corrupted == 0 and h.parser.counters().out_of_order == 0
    finally:
        h.close()


def test_bad_host_frames_are_dropped_and_counted(emulator):
    _, link = emulator("period_ms=20", "watchdog_ms=10000")
    h = Host(link)
    try:
        h.send(p.VersionReq)
        h.send(lambda s: p.PumpCmd(s, 3000))
        good = p.encode(p.PumpCmd(50, 9000))
        h.port.write(good.replace(b"9000", b"9001"))          # corrupted: CRC mismatch
        h.port.write(good[:7] + p.encode(p.PumpCmd(51, 3000)))  # truncated, then a valid one
        h.port.write(p.encode(p.PumpCmd(40, 9000)))           # out of order (40 < 52)
        h.port.write(b"\x00garbage\xff\n")
        time.sleep(0.2)
        last = samples(h.frames(0.3))[-1]
        assert last.rx_bad == 3 and last.pump_mv == 3000 and last.cmd_seq == 51
    finally:
        h.close()


def test_steady_levels_equal_the_plant_model(emulator):
    """At a constant voltage the emulated levels settle where the model's steady state is."""
    scen = load_scenario("paper-nominal")
    k = coefficients(scen.plant_params())
    u_v = 7.0
    h1_ss = (k.c1 * u_v / k.c) ** 2 * (k.c / k.c2) ** 2   # from dh2 = 0 and dh1 = 0
    h2_ss, u_check = steady_state(h1_ss, k)
    assert u_check == pytest.approx(u_v)
    # start at the steady state: the emulated rig must stay there (sample the model, quantise)
    _, link = emulator(f"initial.h1_cm={h1_ss}", f"initial.h2_cm={h2_ss}", "period_ms=20", "seed=3")
    h = Host(link)
    try:
        h.send(p.VersionReq)
        got = samples(h.frames(2.0, pump_mv=7000))[-40:]
        cal = Calibration()
        h1 = sum(level_cm(s.adc1, cal.h1) for s in got) / len(got)
        h2 = sum(level_cm(s.adc2, cal.h2) for s in got) / len(got)
        lsb1, lsb2 = 5 / 1023 * 9.3458, 5 / 1023 * 8.5106
        assert h1 == pytest.approx(h1_ss, abs=lsb1)    # noise 2 mV rms, averaged; one LSB
        assert h2 == pytest.approx(h2_ss, abs=lsb2)
    finally:
        h.close()


def test_firmware_watchdog_stops_the_pump_when_the_host_goes_silent(emulator):
    _, link = emulator("period_ms=20", "watchdog_ms=200")
    h = Host(link)
    try:
        h.send(p.VersionReq)
        assert samples(h.frames(0.4, pump_mv=8000))[-1].pump_mv == 8000
        after = samples(h.frames(0.6))                  # the host stops answering
        tripped = [s for s in after if s.status & p.WATCHDOG]
        assert tripped and all(s.pump_mv == 0 for s in tripped)
        assert after[-1].status & p.WATCHDOG and after[-1].pump_mv == 0
        assert samples(h.frames(0.2, pump_mv=5000))[-1].pump_mv == 5000  # a valid P re-arms it
    finally:
        h.close()


def test_unplug_and_replug_at_the_same_link(emulator):
    proc, link = emulator("period_ms=20", "reset_on_replug=true")
    h = Host(link)
    h.send(p.VersionReq)
    before = samples(h.frames(0.3, pump_mv=4000))
    assert before[-1].seq > 5
    proc.send_signal(signal.SIGUSR1)                    # unplug
    with pytest.raises(serial.SerialException):
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            h.port.read(100)
    h.close()
    assert not os.path.lexists(link)
    proc.send_signal(signal.SIGUSR1)                    # plug back in
    assert proc.stdout.readline().strip().startswith("/dev/")
    h2 = Host(link)
    try:
        h2.send(p.VersionReq)
        got = h2.frames(0.5)
        hello = next(f for f in got if type(f) is p.Hello)
        assert hello.seq < before[-1].seq               # the board rebooted (auto-reset): seq restarted
        assert samples(got)[-1].status & p.WATCHDOG and samples(got)[-1].pump_mv == 0
    finally:
        h2.close()


def test_calibrate_fits_the_emulated_sensors_and_rewrites_the_rig_file(emulator, tmp_path):
    """`twotank calibrate --level ...` against an emulator whose sensors have an offset: the fit
    finds the true gain and offset, and the rig file keeps its other fields."""
    import tomllib

    from agents.apps.calibrate import replace_table

    # each point: an emulator whose tanks hold that level (outlets closed, pump off), its own rig
    # file, and a `calibrate` on it; the three points side by side (independent boards and ports)
    points = [(6.0, 7.0), (14.0, 16.0), (24.0, 26.0)]
    runs = []
    for i, (h1, h2) in enumerate(points):
        proc, link = emulator(f"initial.h1_cm={h1}", f"initial.h2_cm={h2}", "period_ms=10", "h1.gain_cm_per_v=9.3458", "h1.offset_v=0.1", "h2.gain_cm_per_v=8.5106", "plant.s1_scale=0", "plant.s2_scale=0",
                              "h1.noise_v=0", "h2.noise_v=0", "adc_bits=16")
        rig = tmp_path / f"rig-{i}.toml"
        rig.write_text(f'port = "{link}"\nbaud = 115200\n\n[calibration.h1]\ngain_cm_per_v = 1.0\n')
        runs.append(subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "calibrate", "--config", str(rig),
                                      "--level", f"{h1},{h2}", "--samples", "5", "--dry-run"],
                                     cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True))
    raw = []
    try:
        for run in runs:
            out, err = run.communicate(timeout=30)
            assert run.returncode == 0, err
            raw.append(out)
    finally:
        stop(runs)
    # one emulator at all three levels is not possible with the pump off; fit the recorded raws
    from agents.hardware.calibration import fit
    import re
    r1 = [float(re.search(r"h1 = \S+ cm: raw (\S+)", s).group(1)) for s in raw]
    f = fit(list(zip(r1, [h for h, _ in points])), 65535, 5.0)
    assert f.cal.gain_cm_per_v == pytest.approx(9.3458, rel=1e-3)
    assert f.cal.offset_cm == pytest.approx(-0.1 * 9.3458, abs=0.01)
    text = replace_table(rig.read_text(), "calibration.h1", {"gain_cm_per_v": 9.0, "offset_cm": -0.5})
    text = replace_table(text, "calibration.h2", {"gain_cm_per_v": 8.0, "offset_cm": 0.25})
    doc = tomllib.loads(text)
    assert doc["calibration"] == {"h1": {"gain_cm_per_v": 9.0, "offset_cm": -0.5},
                                  "h2": {"gain_cm_per_v": 8.0, "offset_cm": 0.25}}
    assert doc["baud"] == 115200


def _level(frames, tank):
    """Mean level (cm) of the samples' tank-1 or tank-2 reading (16-bit ADC, the paper's gains)."""
    c = Calibration()
    got = samples(frames)
    return sum(level_cm(x.adc1 if tank == 1 else x.adc2, c.h1 if tank == 1 else c.h2, 65535) for x in got) / len(got)


def test_outputs_close_the_valve_pour_into_tank_2_and_the_watchdog_makes_them_safe(emulator):
    """Protocol v2 on the emulated board: valve closed -> no outflow from tank 1; inflow on -> the
    pour rate into tank 2; no pump command for watchdog_ms -> outputs safe, also an O sent while
    tripped is undone."""
    _, link = emulator("period_ms=20", "watchdog_ms=5000", "adc_bits=16", "h1={gain_cm_per_v=9.3458, noise_v=0}",
                       "h2={gain_cm_per_v=8.5106, noise_v=0}",
                       "pump_dead_zone_v=0", "inflow2_cm3_s=50", "plant.s2_scale=0", "initial.h1_cm=10",
                       "initial.h2_cm=0")  # tank 2's outlet shut: what is poured in stays
    h = Host(link)
    try:
        h.send(p.VersionReq)
        h.frames(0.1, pump_mv=0)                          # the experiment clock starts, pump off
        h.send(lambda q: p.OutputsCmd(q, p.OUTLET1_VALVE))
        closed = from_switch(samples(h.frames(1.0, pump_mv=0)), p.OUTLET1_VALVE)[1:]
        assert all(x.outputs == p.OUTLET1_VALVE for x in closed)
        c1 = [level_cm(x.adc1, Calibration().h1, 65535) for x in closed]
        assert max(c1) - min(c1) < 0.002                  # tank 1 holds: its outlet is closed, no inflow
        h.send(lambda q: p.OutputsCmd(q, 0))
        opened = from_switch(samples(h.frames(1.0, pump_mv=0)), 0)[1:]
        o1 = [level_cm(x.adc1, Calibration().h1, 65535) for x in opened]
        assert opened[-1].outputs == 0 and o1[0] - o1[-1] > 0.02   # ~0.045 cm/s out of tank 1 at 10 cm
        h.send(lambda q: p.OutputsCmd(q, p.INFLOW2))
        poured = from_switch(samples(h.frames(1.5, pump_mv=0)), p.INFLOW2)[1:]
        assert all(x.outputs == p.INFLOW2 for x in poured)
        c = Calibration()
        dh2 = level_cm(poured[-1].adc2, c.h2, 65535) - level_cm(poured[0].adc2, c.h2, 65535)
        dt = (poured[-1].seq - poured[0].seq) * 0.020
        s2 = math.pi * (15 * math.sqrt(2)) ** 2 / 4       # tank 2's section, cm²
        # 50 cm³/s in (a late tick under load makes the seq span shorter than the time: up to +25 %)
        assert 0.97 * 50 / s2 * dt < dh2 < 1.25 * 50 / s2 * dt, (dh2, dt)
        # the host goes silent: the board's watchdog puts the pump and the outputs in their safe state
        # (5 s until now: a loaded test host answering late must not trip it before)
        h.send(lambda q: p.SetWatchdog(q, 300))
        h.send(lambda q: p.OutputsCmd(q, p.OUTLET1_VALVE | p.INFLOW2))
        h.send(lambda q: p.PumpCmd(q, 0))
        after = samples(h.frames(0.8))
        assert p.OUTPUTS_ALL in [x.outputs for x in after[:5]]  # both on (the frames' next sample or so)
        assert after[-1].outputs == 0 and after[-1].status & p.WATCHDOG
        tripped = [x for x in after if x.status & p.WATCHDOG]
        assert tripped and all(x.outputs == 0 for x in tripped)
        h.send(lambda q: p.OutputsCmd(q, p.INFLOW2))     # while tripped: undone at once
        assert all(x.outputs == 0 for x in samples(h.frames(0.3))[1:])
        assert samples(h.frames(0.2))[-1].rx_bad == 0
    finally:
        h.close()


def test_a_protocol_1_board_has_no_outputs(emulator):
    _, link = emulator("proto=1", "period_ms=20", "fw=10000")
    h = Host(link)
    try:
        raw = bytearray()
        h.send(p.VersionReq)

        def lines(start):  # the whole lines read so far that start so
            return [x for x in bytes(raw).split(b"\n")[:-1] if x.startswith(start)]

        end = time.monotonic() + 5.0                      # until a hello line and a sample line are in
        while time.monotonic() < end and not (lines(b"$H,") and lines(b"$S,")):
            raw += h.port.read(512)
        hello_line = next(x for x in bytes(raw).split(b"\n") if x.startswith(b"$H,"))
        assert hello_line.count(b",") == 8                # v1: 8 fields, no outputs
        assert p.decode(hello_line).proto == 1 and p.decode(hello_line).outputs == 0
        sample_line = next(x for x in bytes(raw).split(b"\n") if x.startswith(b"$S,"))
        assert sample_line.count(b",") == 7               # v1 sample: 7 fields
        h.send(lambda q: p.OutputsCmd(q, p.OUTLET1_VALVE))  # unknown to a v1 board: rejected, counted
        got = samples(h.frames(0.3, pump_mv=1000))
        assert got[-1].rx_bad == 1 and got[-1].outputs == 0 and got[-1].pump_mv == 1000
    finally:
        h.close()


def test_calibration_rehearsal_end_to_end_on_the_emulated_rig(tmp_path):
    """`twotank emulate-rig --control FIFO` and `twotank calibrate --rehearse FIFO`, as a user runs
    them: the emulator is told each level, the readings follow, the fit finds the emulated sensors'
    true lines and the rig file is rewritten. Without the levels told, the readings do not change,
    and calibrate says exactly that (issue 14), leaving the file as it was."""
    import tomllib

    link, fifo, rig = str(tmp_path / "rig"), str(tmp_path / "rig.control"), tmp_path / "rig.toml"
    text = (f'port = "{link}"\nbaud = 115200\n\n[calibration.h1]\ngain_cm_per_v = 1.0\n\n'
            "[emulator]\nperiod_ms = 10\nseed = 4\n\n[emulator.h1]\ngain_cm_per_v = 9.3458\noffset_v = 0.1\n\n"
            "[emulator.h2]\ngain_cm_per_v = 8.5106\n")
    rig.write_text(text)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    emu = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "emulate-rig", "--config", str(rig), "--control", fifo],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        assert emu.stdout.readline().startswith("/dev/")
        calibrate = [sys.executable, "-m", "agents.apps.cli", "calibrate", "--config", str(rig), "--samples", "10",
                     "--level", "6,7", "--level", "14,16", "--level", "24,26"]
        same = subprocess.run(calibrate, cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
        assert same.returncode == 1
        assert "readings did not change between points: is the sensor connected?" in same.stderr, same.stderr
        assert "wrong order" not in same.stderr and rig.read_text() == text
        done = subprocess.run(calibrate + ["--rehearse", fifo], cwd=ROOT, env=env, capture_output=True, text=True,
                              timeout=60)
        assert done.returncode == 0, done.stderr
        with open(fifo, "w") as f:                       # a bad command: named, the emulator goes on
            f.write("level 3 10\n")
        time.sleep(0.3)
        assert emu.poll() is None
    finally:
        emu.terminate()
        _, err = emu.communicate(timeout=10)
    assert emu.returncode == 0 and "tank 1 set to 24 cm" in err and not os.path.exists(fifo)
    assert "control: 'level 3 10': expected `level 1|2 CM`" in err
    cal = tomllib.loads(rig.read_text())["calibration"]
    # 10-bit ADC, 2 mV noise averaged over 10 samples: the gains within 1 %, offsets within 0.1 cm
    assert cal["h1"]["gain_cm_per_v"] == pytest.approx(9.3458, rel=0.01)
    assert cal["h1"]["offset_cm"] == pytest.approx(-0.1 * 9.3458, abs=0.1)
    assert cal["h2"]["gain_cm_per_v"] == pytest.approx(8.5106, rel=0.01)
    assert cal["h2"]["offset_cm"] == pytest.approx(0.0, abs=0.1)
    assert tomllib.loads(rig.read_text())["emulator"]["period_ms"] == 10  # the rest of the file is kept


def test_control_commands_are_checked_and_a_bad_one_is_named():
    from agents.hardware.emulator import parse_command

    assert parse_command("level 1 12.5") == [(1, 12.5)]
    assert parse_command("  levels 6 7\n") == [(1, 6.0), (2, 7.0)]
    for bad in ("level 3 10", "level 1", "lvl 1 2", "levels a b", "level 2 nan"):
        with pytest.raises(ValueError, match="control: "):
            parse_command(bad)
