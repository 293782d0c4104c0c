"""What the lab service refuses, each with a clear message and nothing stored: a wrong password,
a login flood, a form without or with a forged CSRF token, another user's experiment, path
traversal, an oversized upload, a law file that is not a law, an expired session, an unknown API
token; and what it never does: put user text unescaped on a page, keep a password in clear."""

from __future__ import annotations

import sqlite3
import time

import pytest

from labnet import free_port
from labweb import ROOT, Service, rig_without_board, twotank_lab, write_config

#: One worker runs them all, in order, with one service (the later tests read what the earlier left).
pytestmark = pytest.mark.xdist_group("lab-security")

NOT_A_LAW = b"import os\nprint('hello')\n"
LOOKS_LIKE_A_LAW = b'''"""A law's shape: GAINS, prepare, init, step, INTERNALS (docs/laws.md), a fake one."""
GAINS = None
INTERNALS = ()
def prepare(gains, model, ts_s):
    return ()
def init(P, sample):
    return ()
def step(sample, reference, state, P):
    return 5.0, state, {}
'''


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lab-sec")
    deploy, _, _ = rig_without_board(tmp)
    port = free_port()
    cfg = write_config(tmp / "lab.toml", port, tmp / "data", f"""
[targets.sim]
kind = "simulation"
deploy = "{ROOT / 'deploy' / 'paper-nominal.toml'}"
[targets.rig1]
kind = "rig"
deploy = "{deploy}"
""", extra="[limits]\nupload_max_bytes = 4096\n[login]\nmax_failures = 3\nwindow_s = 600.0\n")
    for name, role in (("sam", "student"), ("tia", "student"), ("flo", "student"), ("ian", "instructor")):
        p = twotank_lab("user", "add", name, "--role", role, "--config", str(cfg), stdin=f"{name}-password\n")
        assert p.returncode == 0, p.stderr
    svc = Service(cfg, port, tmp / "service.log").start()
    yield {"svc": svc, "data": tmp / "data", "cfg": cfg}
    svc.stop()


def counts(lab) -> tuple[int, int, list[str]]:
    """(experiments, sessions, staged files): what a refused request must not have added to."""
    c = sqlite3.connect(lab["data"] / "lab.sqlite3")
    try:
        n = c.execute("SELECT COUNT(*) FROM experiments").fetchone()[0]
        s = c.execute("SELECT COUNT(*) FROM sessions").fetchone()[0]
    finally:
        c.close()
    return n, s, sorted(p.name for p in (lab["data"] / "staging").iterdir())


def logged_in(lab, name: str):
    w = lab["svc"].web()
    assert w.login(name, f"{name}-password").status == 303
    return w


FORM = {"scenario": "paper-nominal", "target": "sim", "law": "bc", "duration_s": "5"}


def test_a_wrong_password_is_refused_and_opens_no_session(lab):
    before = counts(lab)
    w = lab["svc"].web()
    r = w.login("sam", "not-the-password")
    assert r.status == 401 and "wrong user name or password" in r.msg
    assert "twotank_lab" not in w.cookies
    r = w.login("nobody", "whatever-it-is")
    assert r.status == 401 and "wrong user name or password" in r.msg  # the same answer: no user enumeration
    assert w.get("/experiments").status == 303  # still not logged in: to the login page
    assert counts(lab) == before


def test_failed_logins_are_rate_limited_even_with_the_right_password_then(lab):
    w = lab["svc"].web()
    for _ in range(3):
        assert w.login("flo", "guess-guess").status == 401
    r = w.login("flo", "flo-password")
    assert r.status == 429 and "too many failed logins" in r.msg and "try again in" in r.msg
    assert "twotank_lab" not in w.cookies
    assert logged_in(lab, "sam")  # another account from the same address still logs in


def test_a_form_without_or_with_a_forged_csrf_token_is_refused_and_nothing_stored(lab):
    w = logged_in(lab, "sam")
    before = counts(lab)
    r = w.post("/experiments", FORM, csrf=None, files={"law_file": ("", b"")})
    assert r.status == 403 and "no CSRF token" in r.msg
    r = w.post("/experiments", FORM, csrf="forged-" + "x" * 30, files={"law_file": ("", b"")})
    assert r.status == 403 and "not this session's" in r.msg
    other = logged_in(lab, "tia").csrf()  # a real token, of another session
    r = w.post("/experiments", FORM, csrf=other, files={"law_file": ("", b"")})
    assert r.status == 403 and "not this session's" in r.msg
    assert counts(lab)[0] == before[0] and counts(lab)[2] == before[2]
    r = lab["svc"].web().post("/login", {"name": "sam", "password": "sam-password"}, csrf=None)
    assert r.status == 403 and "login form's CSRF token" in r.msg


def test_another_users_experiment_is_not_found_whatever_is_asked(lab):
    sam, tia = logged_in(lab, "sam"), logged_in(lab, "tia")
    eid = sam.submit(**FORM)
    for path in (f"/experiments/{eid}", f"/experiments/{eid}/status.json", f"/experiments/{eid}/live",
                 f"/experiments/{eid}/files/summary.json", f"/api/experiments/{eid}"):
        r = tia.get(path)
        assert r.status == 404 and f"no experiment #{eid} of yours" in r.msg, (path, r)
    for action in ("cancel", "abort", "move?to=front"):
        r = tia.post(f"/experiments/{eid}/{action}", {})
        assert r.status in (403, 404), (action, r)
    assert tia.get(f"/experiments/{eid + 1000}").status == 404  # as one that does not exist
    assert logged_in(lab, "ian").get(f"/experiments/{eid}").status == 200  # the instructor sees it


def test_path_traversal_in_a_download_or_an_upload_name_reaches_nothing(lab):
    sam = logged_in(lab, "sam")
    eid = sam.submit(**FORM)
    for name in ("..%2F..%2Flab.sqlite3", "%2E%2E%2Flab.sqlite3", "..", ".hidden.json", "lab.sqlite3",
                 "..%5C..%5Clab.sqlite3", "command.json"):
        r = sam.get(f"/experiments/{eid}/files/{name}")
        assert r.status in (400, 404), (name, r)
        assert b"SQLite format" not in r.body
    r = sam.get(f"/experiments/{eid}/files/../../lab.sqlite3")
    assert r.status == 404 and b"SQLite format" not in r.body
    evil = lab["data"] / "evil.py"
    r = sam.post("/experiments", {**FORM, "law": ""}, files={"law_file": ("../../evil.py", LOOKS_LIKE_A_LAW)})
    assert not evil.exists() and not (lab["data"].parent / "evil.py").exists()
    assert r.status in (303, 400), r  # queued as law.py in its own directory, or refused by this build
    if r.status == 303:
        new = int(r.headers["location"].rsplit("/", 1)[1])
        assert (lab["data"] / "experiments" / f"{new:06d}" / "law.py").read_bytes() == LOOKS_LIKE_A_LAW


def test_an_oversized_upload_is_refused_before_it_is_read(lab):
    sam = logged_in(lab, "sam")
    before = counts(lab)
    big = LOOKS_LIKE_A_LAW + b"#" * 200_000
    r = sam.post("/experiments", {**FORM, "law": ""}, files={"law_file": ("big.py", big)})
    assert r.status == 413 and "larger than this lab's limit" in r.msg
    just_over = LOOKS_LIKE_A_LAW + b"#" * (4097 - len(LOOKS_LIKE_A_LAW))
    r = sam.post("/experiments", {**FORM, "law": ""}, files={"law_file": ("over.py", just_over)})
    assert r.status == 413 and "4096 bytes" in r.msg
    assert counts(lab)[0] == before[0] and counts(lab)[2] == before[2]


def test_a_law_file_that_is_not_a_law_is_refused_and_nothing_stored(lab):
    sam = logged_in(lab, "sam")
    before = counts(lab)
    for name, data, why in (("hello.py", NOT_A_LAW, "not a law"), ("bin.py", b"\xff\xfe\x00garbage", "not UTF-8"),
                            ("broken.py", b"def step(:\n", "not Python"), ("law.txt", LOOKS_LIKE_A_LAW, ".py")):
        r = sam.post("/experiments", {**FORM, "law": ""}, files={"law_file": (name, data)})
        assert r.status == 400 and why in r.msg, (name, r)
    assert counts(lab)[0] == before[0] and counts(lab)[2] == before[2]


def test_an_uploaded_law_that_fails_the_contract_is_refused_naming_the_check(lab):
    sam = logged_in(lab, "sam")
    before = counts(lab)
    r = sam.post("/experiments", {**FORM, "target": "rig1", "law": ""}, files={"law_file": ("mine.py", LOOKS_LIKE_A_LAW)})
    assert r.status == 400 and "the law check failed: imports: " in r.msg and "not a law: no GAINS" in r.msg, r.msg
    assert counts(lab)[0] == before[0] and counts(lab)[2] == before[2]


def test_an_expired_session_is_refused_and_nothing_stored(lab):
    sam = logged_in(lab, "sam")
    token = sam.csrf()
    c = sqlite3.connect(lab["data"] / "lab.sqlite3")
    c.execute("UPDATE sessions SET expires = ? WHERE user_id = (SELECT id FROM users WHERE name = 'sam')", (time.time() - 1,))
    c.commit()
    c.close()
    before = counts(lab)
    r = sam.post("/experiments", FORM, csrf=token, files={"law_file": ("", b"")})
    assert r.status == 401 and "your session expired" in r.msg
    assert counts(lab)[0] == before[0]
    r = sam.get("/experiments")
    assert r.status == 303 and "/login?why=" in r.headers["location"]
    r = sam.get("/experiments/1/status.json")
    assert r.status == 401 and "session" in r.json()["error"]


def test_an_unknown_api_token_is_refused(lab):
    w = lab["svc"].web()
    r = w.request("GET", "/api/experiments", headers={"Authorization": "Bearer nope"})
    assert r.status == 401 and "not known" in r.json()["error"]


def test_user_text_is_escaped_and_pages_carry_a_strict_policy(lab):
    sam = logged_in(lab, "sam")
    eid = sam.submit(**FORM, note="<script>alert(1)</script>")
    r = sam.get(f"/experiments/{eid}")
    assert "<script>alert(1)</script>" not in r.text and "&lt;script&gt;alert(1)&lt;/script&gt;" in r.text
    assert "default-src 'self'" in r.headers["content-security-policy"]
    assert r.headers["x-frame-options"] == "DENY"
    cookie = next(c for c in sam.login("sam", "sam-password").set_cookies if c.startswith("twotank_lab="))
    assert "HttpOnly" in cookie and "SameSite=lax" in cookie and "Path=/" in cookie
