"""The lab router's security, with real Zenoh sessions against a real router subprocess running the
committed deploy/zenoh/router-lab.json5 (only ports and file paths overridden):

- authentication: no credentials, a wrong password, an unknown user -> zenoh.open raises (the router
  closes the transport during the handshake); the right credentials open;
- TLS: a client without the lab CA, or trusting another CA, is refused; with mTLS a client without a
  certificate is refused, one with a lab certificate connects;
- access control (default deny): the full role x stream matrix of puts, checked by an independent
  subscriber; a monitor's put on pump and its `param set` never reach anyone; only the operator's
  query reaches a params queryable; only agent roles can declare liveliness tokens.
"""

from __future__ import annotations

import stat
import subprocess
import threading
import time

import pytest
import zenoh

from agents.bus import secrets
from agents.core.config import ConfigError
from labnet import ROUTER_LAB, Router, client_config, free_port, lab_router_overrides, make_certs, wait_for
from twotank_msgs import keys
from twotank_msgs.codec import encode
from twotank_msgs.keys import SAMPLED, Stream
from twotank_msgs.messages import Event, Pump
from procs import stop

RIG = "lab1"

#: Which role may put on which stream (everything else must be dropped by the router).
ALLOWED_PUTS = {
    "plant": {Stream.LEVELS, Stream.EVENTS},
    "rig": {Stream.LEVELS, Stream.EVENTS},
    "controller": {Stream.PUMP, Stream.CONTROLLER, Stream.EVENTS},
    "scheduler": {Stream.REFERENCE, Stream.DISTURBANCE, Stream.EVENTS},
    "metrics": {Stream.METRICS, Stream.EVENTS},
    "recorder": {Stream.EVENTS},
    "emulator": {Stream.EVENTS},
    "boardsim": {Stream.EVENTS},
    "operator": {Stream.OPERATOR},  # the console's marks, on its own key, nothing else
    "monitor": set(),
}


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """Secrets, certificates and a TLS router with auth + ACL; yields (endpoint, creds, certs, tmp)."""
    tmp = tmp_path_factory.mktemp("lab")
    sdir = tmp / "secrets"
    secrets.init(sdir)
    certs = make_certs(tmp / "certs", "router", "controller", "monitor")
    port = free_port()
    router = Router(ROUTER_LAB, lab_router_overrides(port, sdir, certs), tmp / "router.log").start()
    creds = {r: secrets.load_credentials(sdir / f"{r}.toml") for r in secrets.ROLES}
    try:
        yield f"tls/127.0.0.1:{port}", creds, certs, tmp
    finally:
        router.stop()


def open_as(lab, role: str) -> zenoh.Session:
    endpoint, creds, certs, _ = lab
    c = creds[role]
    return zenoh.open(client_config(endpoint, c.user, c.password, ca=certs / "ca.pem"))


# --- secrets init -----------------------------------------------------------------------------------


def test_secrets_init_writes_private_files_and_never_overwrites(tmp_path):
    d = tmp_path / "s"
    written = secrets.init(d, ["controller", "monitor"])
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for f in written:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    ctl = secrets.load_credentials(d / "controller.toml")
    mon = secrets.load_credentials(d / "monitor.toml")
    assert ctl.user == "controller" and len(ctl.password) >= 32 and ctl.password != mon.password
    assert "password=<hidden>" in repr(ctl) and ctl.password not in repr(ctl)
    lines = (d / "router-users.txt").read_text().splitlines()
    assert sorted(lines) == sorted([f"controller:{ctl.password}", f"monitor:{mon.password}"])

    with pytest.raises(FileExistsError, match="controller.toml"):
        secrets.init(d, ["controller"])
    assert secrets.load_credentials(d / "controller.toml") == ctl  # untouched
    # A new role later: the dictionary keeps the others.
    secrets.init(d, ["plant"])
    users = {line.split(":")[0] for line in (d / "router-users.txt").read_text().splitlines()}
    assert users == {"controller", "monitor", "plant"}
    secrets.init(d, ["controller"], force=True)
    assert secrets.load_credentials(d / "controller.toml").password != ctl.password

    assert secrets.cli(["init", "--dir", str(d), "--roles", "monitor"]) == 1  # exists, no --force


def test_credentials_readable_by_others_are_refused(tmp_path):
    secrets.init(tmp_path, ["monitor"])
    f = tmp_path / "monitor.toml"
    f.chmod(0o644)
    with pytest.raises(ConfigError, match="chmod 600"):
        secrets.load_credentials(f)
    with pytest.raises(ValueError, match="invalid"):
        secrets.init(tmp_path / "x", ["bad:name"])


def test_make_certs_issues_verifiable_certificates_with_sans(tmp_path):
    certs = make_certs(tmp_path / "c", "router=DNS:zenoh.lab,IP:10.0.0.2", "monitor")
    for name in ("router", "monitor"):
        subprocess.run(["openssl", "verify", "-CAfile", certs / "ca.pem", certs / f"{name}.pem"], check=True,
                       capture_output=True)
        assert stat.S_IMODE((certs / f"{name}-key.pem").stat().st_mode) == 0o600
    text = subprocess.run(["openssl", "x509", "-in", certs / "router.pem", "-noout", "-text"], check=True,
                          capture_output=True, text=True).stdout
    assert "DNS:zenoh.lab" in text and "IP Address:10.0.0.2" in text and "IP Address:127.0.0.1" in text
    assert "CN = router" in text
    ca_before = (certs / "ca.pem").read_bytes()
    make_certs(certs, "controller")  # adds a host, keeps the CA
    assert (certs / "ca.pem").read_bytes() == ca_before and (certs / "controller.pem").exists()


# --- authentication and TLS -------------------------------------------------------------------------


def test_right_credentials_open(lab):
    s = open_as(lab, "monitor")
    s.close()


@pytest.mark.parametrize("who", ["no credentials", "wrong password", "unknown user"])
def test_bad_credentials_are_refused_at_open(lab, who):
    endpoint, creds, certs, _ = lab
    user, pw = {"no credentials": (None, None),
                "wrong password": ("controller", creds["monitor"].password),
                "unknown user": ("intruder", "secret")}[who]
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        zenoh.open(client_config(endpoint, user, pw, ca=certs / "ca.pem"))


def test_tls_without_the_lab_ca_is_refused(lab, tmp_path):
    endpoint, creds, certs, _ = lab
    c = creds["monitor"]
    with pytest.raises(zenoh.ZError):  # system roots only: the lab CA is unknown
        zenoh.open(client_config(endpoint, c.user, c.password))
    other = make_certs(tmp_path / "other", "x")  # a different CA
    with pytest.raises(zenoh.ZError):
        zenoh.open(client_config(endpoint, c.user, c.password, ca=other / "ca.pem"))
    with pytest.raises(zenoh.ZError):  # plain TCP on the TLS port
        zenoh.open(client_config(endpoint.replace("tls/", "tcp/"), c.user, c.password))


def test_mutual_tls_needs_a_lab_client_certificate(lab, tmp_path):
    _, creds, certs, tmp = lab
    port = free_port()
    router = Router(ROUTER_LAB, lab_router_overrides(port, tmp / "secrets", certs, mtls=True),
                    tmp_path / "router-mtls.log").start()
    try:
        endpoint, c = f"tls/127.0.0.1:{port}", creds["controller"]
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(endpoint, c.user, c.password, ca=certs / "ca.pem"))
        other = make_certs(tmp_path / "other", "controller")  # a certificate from another CA
        with pytest.raises(zenoh.ZError):
            zenoh.open(client_config(endpoint, c.user, c.password, ca=certs / "ca.pem",
                                     cert=other / "controller.pem", key=other / "controller-key.pem"))
        s = zenoh.open(client_config(endpoint, c.user, c.password, ca=certs / "ca.pem",
                                     cert=certs / "controller.pem", key=certs / "controller-key.pem"))
        s.close()
    finally:
        router.stop()


# --- access control ---------------------------------------------------------------------------------


#: What test_each_role_puts_only_its_own_streams puts on: the stream keys, and the batch keys a
#: lock-step run's agents also put their per-sample streams on (agents/bus/feed.py):
#: (key of a stream, the streams, what the watcher subscribes, the plant's probe stream).
PUT_KEYS = {"stream": (keys.stream, tuple(Stream), keys.everything(RIG), Stream.EVENTS),
            "batch": (keys.batch, tuple(sorted(SAMPLED)), f"{keys.PREFIX}/{RIG}/{keys.BATCH}/*", Stream.LEVELS)}


@pytest.mark.parametrize("kind", sorted(PUT_KEYS))
def test_each_role_puts_only_its_own_streams(lab, kind):
    """Every role puts on every stream (``batch``: on every stream's batch key); an independent
    recorder session sees exactly the allowed ones."""
    key_of, streams, watched, probe_stream = PUT_KEYS[kind]
    got: set[tuple[str, str]] = set()
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            got.add((sample.payload.to_bytes().decode(), str(sample.key_expr)))

    watcher = open_as(lab, "recorder")
    sessions = {r: open_as(lab, r) for r in ALLOWED_PUTS}
    probe = key_of(RIG, probe_stream)
    try:
        watcher.declare_subscriber(watched, on_sample)
        # The sub's declaration has reached the router once an allowed put gets through.
        assert wait_for(lambda: sessions["plant"].put(probe, b"probe") or ("probe", probe) in got)
        with lock:
            got.clear()
        expected = set()
        for role, s in sessions.items():
            for st in streams:
                s.put(key_of(RIG, st), role.encode())
                if st in ALLOWED_PUTS[role]:
                    expected.add((role, key_of(RIG, st)))
        assert wait_for(lambda: expected <= got)
        # Denied puts, if they were going to arrive, would have arrived with the allowed ones;
        # a settle period lets a straggler show up before asserting.
        wait_for(lambda: False, timeout_s=0.5)
        with lock:
            assert got - {("probe", probe)} == expected
    finally:
        for s in [watcher, *sessions.values()]:
            s.close()


def test_monitor_and_plant_cannot_command_the_pump(lab):
    """A controller-rights subscriber on pump receives the controller's command, never the others'."""
    pump = keys.stream(RIG, Stream.PUMP)
    got: list[str] = []
    plant_side = open_as(lab, "plant")  # the plant side subscribes pump
    ctl, mon, plant2 = open_as(lab, "controller"), open_as(lab, "monitor"), open_as(lab, "rig")
    try:
        plant_side.declare_subscriber(pump, lambda s: got.append(s.payload.to_bytes().decode()))
        assert wait_for(lambda: ctl.put(pump, "probe") or "probe" in got)
        time.sleep(0.05)  # the lab router drops a client's pump put within 1 ms of its previous one
        for s, who in [(mon, "monitor"), (plant2, "rig"), (ctl, "controller")]:
            # A well-formed, plausible command: only the sender's role tells it apart.
            s.put(pump, encode(Pump(t=1.0, seq=10, u=12.0, source=who)).hex())
        ctl_cmd = encode(Pump(t=1.0, seq=10, u=12.0, source="controller")).hex()
        assert wait_for(lambda: ctl_cmd in got)
        wait_for(lambda: False, timeout_s=0.5)
        assert [g for g in got if g != "probe"] == [ctl_cmd]
    finally:
        for s in (plant_side, ctl, mon, plant2):
            s.close()


def test_param_set_from_monitor_never_reaches_the_agent(lab):
    """Only the operator's query reaches a params queryable; the monitor's and the plant's get nothing."""
    key = keys.params(RIG, "controller")
    seen: list[str] = []

    def on_query(q):
        seen.append(str(q.selector))
        q.reply(q.key_expr, b"ok")

    agent = open_as(lab, "controller")
    others = {r: open_as(lab, r) for r in ("operator", "monitor", "plant", "scheduler")}
    try:
        agent.declare_queryable(key, on_query)
        assert wait_for(lambda: any(r.ok for r in others["operator"].get(key + "?probe", timeout=1.0)))
        seen.clear()
        replies = {}
        for role, s in others.items():
            replies[role] = [r.ok.payload.to_bytes() for r in s.get(key + f"?set&kp=0&by={role}", timeout=1.0) if r.ok]
        assert replies == {"operator": [b"ok"], "monitor": [], "plant": [], "scheduler": []}
        assert seen == [f"{key}?set&kp=0&by=operator"]
    finally:
        for s in [agent, *others.values()]:
            s.close()


def test_twotank_param_through_the_secure_router_operator_sets_monitor_cannot(lab):
    """A real controller agent (deploy/lab-secure.toml, its role's credentials, TLS) behind the lab
    router; `twotank param` with --credentials/--ca: the operator's set is applied, the monitor's set
    (and even its get) never reaches the agent."""
    import json
    import os
    import sys

    from labnet import REPO

    endpoint, _, certs, tmp = lab
    sdir, ca = tmp / "secrets", certs / "ca.pem"
    env = dict(os.environ, PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1")
    log = open(tmp / "param-controller.log", "wb")
    agent = subprocess.Popen(
        [sys.executable, "-m", "agents.apps.cli", "agent", "controller", "--config", str(REPO / "deploy" / "lab-secure.toml"),
         "--connect", endpoint, "--set", f"zenoh.credentials={sdir}/{{kind}}.toml", "--set", f"zenoh.tls_ca={ca}"],
        cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)

    def param(role: str, *args: str) -> subprocess.CompletedProcess:
        creds = role if "/" in role else sdir / f"{role}.toml"
        return subprocess.run([sys.executable, "-m", "agents.apps.cli", "param", *args, "--connect", endpoint, "--rig", "bench1",
                               "--agent", "controller", "--credentials", str(creds), "--ca", str(ca),
                               "--timeout-s", "2"], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)

    try:
        assert wait_for(lambda: param("operator", "get").returncode == 0 or agent.poll() is not None, timeout_s=30), \
            (tmp / "param-controller.log").read_text()
        got = param("operator", "set", "L=2.5")  # validated and queued for the next sample: the reply is the new set
        assert got.returncode == 0 and json.loads(got.stdout)["L"] == 2.5, got.stderr
        refused = param("monitor", "set", "L=9.0")
        assert refused.returncode == 1 and "no reply" in refused.stderr, refused.stderr
        assert param("monitor", "get").returncode == 1  # a monitor may not even query parameters
        wrong = param(str(sdir / "missing.toml"), "get")
        assert wrong.returncode == 2 and "missing.toml" in wrong.stderr
    finally:
        stop([agent], timeout_s=15)
        log.close()
    assert agent.returncode == 0
    text = (tmp / "param-controller.log").read_text()
    assert "parameter set accepted: {'L': 2.5}" in text and "9.0" not in text  # the monitor's never arrived


def test_only_agents_declare_liveliness_tokens(lab):
    """A monitor's (or operator's) token never appears; an agent's does; everyone can read liveliness."""
    alive: set[str] = set()
    reader = open_as(lab, "monitor")
    sessions = {r: open_as(lab, r) for r in ("controller", "monitor", "operator")}
    try:
        reader.liveliness().declare_subscriber(keys.alive_all(RIG), lambda s: alive.add(str(s.key_expr)),
                                               history=True)
        tokens = [s.liveliness().declare_token(keys.alive(RIG, f"{r}-x")) for r, s in sessions.items()]
        tokens.append(sessions["monitor"].liveliness().declare_token(keys.alive(RIG, "launcher")))
        tokens.append(sessions["operator"].liveliness().declare_token(keys.alive(RIG, "launcher")))
        want = {keys.alive(RIG, "controller-x"), keys.alive(RIG, "launcher")}
        assert wait_for(lambda: want <= alive)
        wait_for(lambda: False, timeout_s=0.5)
        assert alive == want  # the operator's launcher token only; nothing from the monitor
        listed = {str(r.ok.key_expr) for r in reader.liveliness().get(keys.alive_all(RIG), timeout=1.0) if r.ok}
        assert listed == want
        # Events: an agent role may report one, a monitor may not.
        ev = []
        reader.declare_subscriber(keys.stream(RIG, Stream.EVENTS), lambda s: ev.append(s.payload.to_bytes()))
        msg = encode(Event(t=0.0, seq=0, source="x", kind="test"))
        assert wait_for(lambda: sessions["controller"].put(keys.stream(RIG, Stream.EVENTS), msg) or ev)
        sessions["monitor"].put(keys.stream(RIG, Stream.EVENTS), b"monitor")
        sessions["controller"].put(keys.stream(RIG, Stream.EVENTS), b"after")
        assert wait_for(lambda: b"after" in ev)
        wait_for(lambda: False, timeout_s=0.5)
        assert b"monitor" not in ev
        del tokens
    finally:
        for s in [reader, *sessions.values()]:
            s.close()


# --- params keys per role, message size ----------------------------------------------------------

#: The params keys (agent names) each role may serve on the lab router: its own agents' only.
OWN_PARAMS = {"plant": {"plant", "plant-2", "rig"}, "rig": {"plant", "plant-2", "rig"}, "controller": {"controller", "controller_b"},
              "scheduler": {"scheduler"}, "metrics": {"metrics"}, "recorder": {"recorder"},
              "emulator": {"board", "emulator"}, "boardsim": {"board", "emulator"}, "operator": set(),
              "monitor": set()}
NAMES = sorted(set().union(*OWN_PARAMS.values()))


def test_each_role_serves_only_its_own_params_keys(lab):
    """Every role declares a params queryable for every agent name; the operator's get and set on each
    key reach exactly the queryables of the role that owns it, and only their replies come back (a
    metrics-role queryable on params/plant sees nothing and its fake reply never arrives)."""
    seen: set[tuple[str, str]] = set()
    lock = threading.Lock()

    def serve(role, name):
        def on_query(q):
            with lock:
                seen.add((role, name))
            q.reply(q.key_expr, role.encode())
        return on_query

    sessions = {r: open_as(lab, r) for r in OWN_PARAMS}
    op = open_as(lab, "operator")  # the querier serves nothing itself (a session's own queryables answer it locally)
    sessions["querier"] = op
    try:
        for role, s in sessions.items():
            for name in NAMES if role != "querier" else []:
                s.declare_queryable(keys.params(RIG, name), serve(role, name))
        # the declarations have reached the router once the controller's own queryable answers
        assert wait_for(lambda: any(r.ok for r in op.get(keys.params(RIG, "controller"), timeout=1.0)))
        wait_for(lambda: False, timeout_s=0.5)
        with lock:
            seen.clear()
        replied: dict[str, set[str]] = {}
        for name in NAMES:
            got = set()
            for sel in (keys.params(RIG, name), keys.params(RIG, name) + "?set"):
                got |= {r.ok.payload.to_bytes().decode() for r in op.get(sel, payload=b'{"x": 1}', timeout=1.0, target=zenoh.QueryTarget.ALL,
                                                           consolidation=zenoh.ConsolidationMode.NONE) if r.ok}
            replied[name] = got
    finally:
        for s in sessions.values():
            s.close()
    expected = {(role, name) for role, names in OWN_PARAMS.items() for name in names}
    assert seen == expected
    assert replied == {name: {role for role, names in OWN_PARAMS.items() if name in names} for name in NAMES}
    assert "metrics" not in replied["plant"] and ("metrics", "plant") not in seen


def test_each_role_declares_only_its_own_agents_liveliness_tokens(lab):
    """Every role declares a token for every agent name (and ``ctlfake``, ``launcher``): a reader sees
    exactly those of the role that owns the name — a controller-role client's ``alive/ctlfake`` and
    ``alive/plant`` are never seen, only the operator (``twotank run``) shows ``alive/launcher``."""
    alive: set[str] = set()
    lock = threading.Lock()
    names = NAMES + ["ctlfake", "launcher"]
    reader = open_as(lab, "monitor")
    sessions = {r: open_as(lab, r) for r in OWN_PARAMS}
    tokens = []
    try:
        def seen(s):
            with lock:
                (alive.add if s.kind == zenoh.SampleKind.PUT else alive.discard)(str(s.key_expr))

        reader.liveliness().declare_subscriber(keys.alive_all(RIG), seen, history=True)
        for role, sess in sessions.items():
            tokens += [sess.liveliness().declare_token(keys.alive(RIG, n)) for n in names]
        owners = {n: {r for r, own in OWN_PARAMS.items() if n in own} | ({"operator"} if n == "launcher" else set())
                  for n in names}
        want = {keys.alive(RIG, n) for n, roles in owners.items() if roles}
        assert wait_for(lambda: want <= alive)
        wait_for(lambda: False, timeout_s=0.5)
        assert alive == want  # nothing else: no ctlfake, no one's token declared by another role
        # which role's token it is: close each role's session and see which names go
        for role in ("controller", "metrics", "operator"):
            sessions.pop(role).close()
            gone = {n for n, roles in owners.items() if roles == {role}}
            assert wait_for(lambda: not ({keys.alive(RIG, n) for n in gone} & alive)), (role, alive)
        assert keys.alive(RIG, "plant") in alive and keys.alive(RIG, "ctlfake") not in alive
    finally:
        for sess in [reader, *sessions.values()]:
            sess.close()


def test_router_configs_bound_sizes_as_the_codec_does():
    """Every committed router config, and the router `twotank run` starts without one, drop payloads
    above twotank_msgs.MAX_BYTES on twotank/** and read no transport message above 1 MiB."""
    import json

    from agents.bus.deploy import ZenohConfig
    from agents.bus.session import SIZE_FILTER, zenoh_config
    from twotank_msgs import MAX_BYTES

    confs = {p.name: zenoh.Config.from_file(str(p)) for p in sorted(ROUTER_LAB.parent.glob("*.json5"))}
    confs["twotank router (no config)"] = zenoh_config(ZenohConfig(), mode="router", listen=["tcp/127.0.0.1:0"])
    assert len(confs) >= 3
    for name, c in confs.items():
        lpf = json.loads(c.get_json("low_pass_filter"))
        assert [(f["key_exprs"], f["size_limit"], sorted(f["flows"])) for f in lpf] == \
            [(["twotank/**"], MAX_BYTES, ["egress", "ingress"])], name
        assert set(lpf[0]["messages"]) == set(SIZE_FILTER[0]["messages"]), name
        assert json.loads(c.get_json("transport/link/rx/max_message_size")) == 1 << 20, name


@pytest.mark.parametrize("config", ["router-lab.json5", "router.json5", None])
def test_router_drops_payloads_above_the_size_bound(lab, tmp_path, config):
    """A put larger than twotank_msgs.MAX_BYTES (and a 1 MiB one) from an allowed role never reaches
    the subscriber; one at the bound does, and the sender's session stays usable."""
    from twotank_msgs import MAX_BYTES

    pump = keys.stream(RIG, Stream.PUMP)
    router = proc = None
    if config == "router.json5":
        port = free_port()
        router = Router(ROUTER_LAB.parent / config, {"listen/endpoints": [f"tcp/127.0.0.1:{port}"]},
                        tmp_path / "router.log").start()
        ep = f"tcp/127.0.0.1:{port}"
        sender, receiver = zenoh.open(client_config(ep)), zenoh.open(client_config(ep))
    elif config is None:  # the router `twotank run` starts: `twotank router --listen ...`, no config file
        import os
        import sys

        from labnet import REPO

        port = free_port()
        ep = f"tcp/127.0.0.1:{port}"
        proc = subprocess.Popen([sys.executable, "-m", "agents.apps.cli", "router", "--listen", ep], cwd=REPO,
                                env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        c = client_config(ep)
        c.insert_json5("connect/timeout_ms", "-1")
        sender, receiver = zenoh.open(c), zenoh.open(c)
    else:
        sender, receiver = open_as(lab, "controller"), open_as(lab, "plant")
    got: list[int] = []
    try:
        receiver.declare_subscriber(pump, lambda s: got.append(len(s.payload.to_bytes())))
        assert wait_for(lambda: sender.put(pump, b"probe") or 5 in got)
        for n in (MAX_BYTES + 1, 1 << 20, 4 << 20, MAX_BYTES, 100):
            time.sleep(0.01)  # the lab router drops a client's pump put within 1 ms of its previous one
            sender.put(pump, b"\x00" * n)
        assert wait_for(lambda: 100 in got)
        wait_for(lambda: False, timeout_s=0.5)
        assert [n for n in got if n != 5] == [MAX_BYTES, 100]
    finally:
        sender.close()
        receiver.close()
        if router is not None:
            router.stop()
        stop([proc])
