"""Pushing the delay pair to the rig controller (hw/ emulator + jaxctcr.hw), over loopback.

Every server here binds 127.0.0.1 on a free port and stops by itself (context managers, subprocesses
with --duration and timeouts).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import queue
import secrets
import socket
import subprocess
import sys
import threading
import time

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import jaxctcr_rig as hw
import jaxctcr
from jaxctcr.hw import protocol as P
from jaxctcr import hw as H
from jaxctcr.cli import main as cli_main

KEY = hashlib.sha256(b"jaxctcr rig test key").digest() + b"-32+ bytes"
OTHER_KEY = hashlib.sha256(b"somebody else's key").digest()
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

STABLE = (0.054, 0.048)  # the paper's T2 point
UNSTABLE = (0.1, 0.1)


# ------------------------------------------------------------------------------------------------
# helpers
# ------------------------------------------------------------------------------------------------

@contextlib.contextmanager
def live_rig(tmp_path=None, **cfg):
    cfg.setdefault("overrun_limit", 5.0)  # CI machines stall; the overrun test sets its own
    log = None if tmp_path is None else str(tmp_path / "audit.jsonl")
    r = hw.Rig(KEY, hw.RigConfig(**cfg), log=log)
    try:
        port = r.serve_tcp("127.0.0.1", 0)
        yield r, f"tcp://127.0.0.1:{port}", port
    finally:
        r.stop()


@pytest.fixture
def live(tmp_path):
    with live_rig(tmp_path) as x:
        yield x


@pytest.fixture
def key_file(tmp_path):
    p = tmp_path / "rig.key"
    p.write_bytes(KEY)
    p.chmod(0o600)
    return str(p)


class Raw:
    """A hand-driven protocol connection (to send exactly the frames a test wants)."""

    def __init__(self, port, key=KEY):
        self.key = key
        self.link = P.SocketLink(socket.create_connection(("127.0.0.1", port), timeout=5))
        self.nonce = None
        self.seq = 0

    def close(self):
        self.link.close()

    def send(self, line: bytes) -> bytes:
        self.link.send(line if line.endswith(b"\n") else line + b"\n")
        return self.link.readline(time.monotonic() + 5)

    def body(self, reply: bytes) -> dict:
        return P.decode_frame(self.key, P.REPLY_PREFIX, reply)[0]

    def ask(self, line: bytes) -> dict:
        return self.body(self.send(line))

    def hello(self):
        b = self.ask(P.encode_frame(self.key, P.REQUEST_PREFIX, {
            "v": 1, "op": "hello", "cn": secrets.token_hex(16), "ts": time.time()}))
        assert b["ok"], b
        self.nonce, self.seq = b["nonce"], 0
        return b

    def frame(self, op="push", seq=None, ts=None, nonce=None, **fields) -> bytes:
        if seq is None:
            self.seq += 1
            seq = self.seq
        if op == "push":
            fields = {"tau": [0.02, 0.03], "map": "", "force": False, "reason": None, **fields}
        body = {"v": 1, "op": op, "nonce": nonce or self.nonce, "seq": seq,
                "ts": time.time() if ts is None else ts, **fields}
        return P.encode_frame(self.key, P.REQUEST_PREFIX, body)


def make_map(path, system=None, **attrs):
    """A small map file laid out as `jaxctcr map` writes it (the values are placeholders)."""
    system = jaxctcr.cart_pendulum() if system is None else system
    with h5py.File(path, "w") as fh:
        fh.attrs["kind"] = "map"
        fh.attrs["system"] = json.dumps(system.to_json())
        fh.attrs["jaxctcr_version"] = jaxctcr.__version__
        for k, v in attrs.items():
            fh.attrs[k] = v
        fh.create_dataset("tau1", data=np.linspace(0, 0.18, 4))
        fh.create_dataset("tau2", data=np.linspace(0, 0.17, 4))
        fh.create_dataset("rightmost_re", data=np.full((4, 4), -1.0))
        fh.create_dataset("rightmost_im", data=np.zeros((4, 4)))
    return str(path)


def alive(r, timeout=3.0):
    k = r.sample
    return r.wait_sample(k + 5, timeout)


# ------------------------------------------------------------------------------------------------
# end to end
# ------------------------------------------------------------------------------------------------

def test_push_ack_readback_end_to_end(live, key_file):
    r, url, _ = live
    assert r.in_force()[:2] == (7, 7)
    ack = H.push_delays(url, STABLE, key_file)
    assert ack["applied"] == [0.054, 0.048] and ack["samples"] == [54, 48] and ack["map"] == ""
    n = ack["sample"]
    assert isinstance(n, int) and n >= 0
    st = H.read_delays(url, key_file)
    assert st["tau"] == [0.054, 0.048] and st["sample"] == n and st["mode"] == "run"
    assert st["now"] >= n
    # the loop really used the new pair from sample n on, and the old one just before
    assert r.wait_sample(n + 3)
    tr = dict((k, (a, b)) for k, a, b in r.trace(n - 1, n + 2))
    if n >= 1:
        assert tr[n - 1] == (7, 7)
    assert tr[n] == (54, 48) and tr[n + 1] == (54, 48)
    assert r.applies == 1
    # the pair stays in force after the host has gone
    time.sleep(0.2)
    assert H.read_delays(url, key_file)["tau"] == [0.054, 0.048]


def test_cli_push_and_rig_status(live, key_file, capsys):
    r, url, _ = live
    assert cli_main(["push", "--rig", url, "--tau", "0.02", "0.03", "--key-file", key_file, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"applied", "sample"} and out["applied"] == [0.02, 0.03]
    assert cli_main(["rig-status", "--rig", url, "--key-file", key_file, "--json"]) == 0
    st = json.loads(capsys.readouterr().out)
    assert st == {"tau": [0.02, 0.03], "sample": out["sample"]}
    assert cli_main(["rig-status", "--rig", url, "--key-file", key_file]) == 0
    assert "tau1 = 0.02 s" in capsys.readouterr().out
    # a refusal is a non-zero exit with the rig's reason on stderr
    assert cli_main(["push", "--rig", url, "--tau", "0.005", "0.03", "--key-file", key_file, "--json"]) != 0
    err = capsys.readouterr().err
    assert "below the rig's inherent delay" in err and "0.007" in err
    assert cli_main(["push", "--rig", url, "--tau", "0.05", "0.03", "--key-file", key_file, "--force"]) != 0
    assert "--reason" in capsys.readouterr().err
    assert r.applies == 1


def test_unreachable_rig_is_a_clear_bounded_error(key_file):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    t0 = time.monotonic()
    with pytest.raises(H.RigUnreachable, match="no answer from the rig .* after 2 attempt"):
        H.read_delays(f"tcp://127.0.0.1:{port}", key_file, timeout=0.5, retries=1)
    assert time.monotonic() - t0 < 5


def test_silent_peer_times_out(key_file):
    """A server that accepts but never answers: bounded retries, then RigUnreachable."""
    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(3)
    conns = []

    def accept():
        with contextlib.suppress(OSError):
            for _ in range(3):
                conns.append(srv.accept()[0])

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    try:
        t0 = time.monotonic()
        with pytest.raises(H.RigUnreachable, match="TimeoutError"):
            H.push_delays(f"tcp://127.0.0.1:{srv.getsockname()[1]}", STABLE, key_file, timeout=0.3, retries=1)
        assert time.monotonic() - t0 < 4
    finally:
        srv.close()
        for c in conns:
            c.close()


def test_connection_limit_is_a_clear_refusal(key_file):
    with live_rig(max_connections=1) as (r, url, port):
        first = Raw(port)
        first.hello()
        with pytest.raises(H.RigRefused, match="already serves 1 connections") as ei:
            H.read_delays(url, key_file, retries=0)
        assert ei.value.code == "busy"
        first.close()
        t0 = time.monotonic()  # the slot comes back once the first host has gone
        while time.monotonic() - t0 < 5:
            try:
                assert H.read_delays(url, key_file, retries=0)["tau"] == [0.007, 0.007]
                break
            except H.RigRefused:
                time.sleep(0.05)
        else:
            raise AssertionError("the connection slot was not released")


# ------------------------------------------------------------------------------------------------
# authentication and replays
# ------------------------------------------------------------------------------------------------

def test_wrong_key_is_refused_and_nothing_applied(live):
    r, url, port = live
    with pytest.raises(H.RigAuthError, match="key file does not match"):
        H.push_delays(url, STABLE, OTHER_KEY)
    assert r.applies == 0 and r.in_force()[:2] == (7, 7)
    # a frame signed with another key, sent by hand, is rejected too (and the reply says why)
    raw = Raw(port)
    raw.hello()
    forged = P.encode_frame(OTHER_KEY, P.REQUEST_PREFIX, {
        "v": 1, "op": "push", "nonce": raw.nonce, "seq": 1, "ts": time.time(),
        "tau": [0.02, 0.03], "map": "", "force": False, "reason": None})
    b = raw.ask(forged)
    assert b["ok"] is False and b["error"] == "bad_mac" and "key" in b["message"]
    assert r.applies == 0
    raw.close()


def test_forged_reply_is_not_trusted(key_file):
    """A fake rig that answers 'ok' without the key: the host refuses to believe it."""
    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(3)

    def fake():
        with contextlib.suppress(OSError):
            c, _ = srv.accept()
            with c:
                c.recv(4096)
                body = {"v": 1, "ok": True, "op": "hello", "cn": "00" * 16, "nonce": "11" * 16, "re": None}
                c.sendall(P.encode_frame(OTHER_KEY, P.REPLY_PREFIX, body))
                time.sleep(0.5)

    t = threading.Thread(target=fake, daemon=True)
    t.start()
    try:
        with pytest.raises(H.RigAuthError, match="failed the HMAC check"):
            H.read_delays(f"tcp://127.0.0.1:{srv.getsockname()[1]}", key_file, timeout=1, retries=0)
    finally:
        srv.close()
        t.join(3)


def test_replayed_frames_are_rejected_and_resends_are_idempotent(live):
    r, url, port = live
    raw = Raw(port)
    raw.hello()
    f1 = raw.frame(tau=[0.02, 0.03])
    f2 = raw.frame(tau=[0.04, 0.05])
    a1 = raw.send(f1)
    assert raw.body(a1)["ok"]
    a2 = raw.send(f2)
    b2 = raw.body(a2)
    assert b2["ok"] and b2["samples"] == [40, 50]
    assert r.applies == 2
    # replaying the older frame: old sequence number
    b = raw.ask(f1)
    assert b["ok"] is False and b["error"] == "replay" and "old sequence number" in b["message"]
    assert r.in_force()[:2] == (40, 50) and r.applies == 2
    # resending the last applied frame: the same reply, byte for byte, and no second apply
    assert raw.send(f2) == a2
    assert r.applies == 2 and r.in_force().since == b2["sample"]
    # a stale (or future) timestamp is a replay too
    for ts in (time.time() - 60, time.time() + 60):
        b = raw.ask(raw.frame(tau=[0.06, 0.07], ts=ts))
        assert b["ok"] is False and b["error"] == "replay" and "timestamp" in b["message"]
    # a frame of this session replayed on another connection: stale session
    other = Raw(port)
    other.hello()
    b = other.ask(raw.frame(tau=[0.06, 0.07]))
    assert b["ok"] is False and b["error"] == "stale_session"
    # ... and so is a frame from before a new hello on the same connection
    f_old = raw.frame(tau=[0.08, 0.09])
    raw.hello()
    b = raw.ask(f_old)
    assert b["ok"] is False and b["error"] == "stale_session"
    assert r.applies == 2 and r.in_force()[:2] == (40, 50)
    raw.close()
    other.close()


def test_resend_after_reconnect_is_not_applied_twice(live):
    r, url, port = live
    a = Raw(port)
    a.hello()
    f = a.frame(tau=[0.03, 0.04])
    reply = a.send(f)
    assert a.body(reply)["ok"] and r.applies == 1
    a.close()
    b = Raw(port)  # the host lost the reply, reconnects and resends the same bytes
    assert b.send(f) == reply
    assert r.applies == 1
    b.close()


def test_client_resends_identical_frame_when_reply_is_lost(live, key_file, monkeypatch):
    """The client's retry path: drop the first reply; the resend gets the cached ack."""
    r, url, _ = live
    client = H.RigClient(url, key_file, timeout=0.5, retries=2)
    sent = []
    orig_await = H.RigClient._await
    state = {"dropped": False}

    def lossy(self, match):
        body = orig_await(self, match)
        if body.get("op") == "push" and not state["dropped"]:
            state["dropped"] = True
            raise TimeoutError("reply lost (test)")
        return body

    monkeypatch.setattr(H.RigClient, "_await", lossy)
    orig_send = P.SocketLink.send
    monkeypatch.setattr(P.SocketLink, "send", lambda self, data: (sent.append(data), orig_send(self, data))[1])
    with client:
        ack = client.push((0.03, 0.04))
    pushes = [f for f in sent if f.startswith(P.REQUEST_PREFIX) and b'"op":"push"' in f]
    assert len(pushes) == 2 and pushes[0] == pushes[1]
    assert ack["samples"] == [30, 40] and r.applies == 1


# ------------------------------------------------------------------------------------------------
# range checks: reject, never clip
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("tau, code, words", [
    ((0.006, 0.02), "below_inherent", "below the rig's inherent delay"),
    ((0.02, 0.0), "below_inherent", "at least 0.007"),
    ((-0.01, 0.02), "below_inherent", "inherent"),
    ((0.02, 0.501), "above_buffer", "above the rig's delay buffer"),
    ((0.02, 3.0), "above_buffer", "--max-delay"),
    ((0.0205, 0.02), "off_grid", "use 0.020 or 0.021"),
    ((0.02, 0.0070001), "off_grid", "1 ms sample grid"),
])
def test_out_of_range_and_off_grid_are_rejected(live, key_file, tau, code, words):
    r, url, _ = live
    with pytest.raises(H.RigRefused, match=words) as ei:
        H.push_delays(url, tau, key_file)
    assert ei.value.code == code
    assert r.applies == 0 and r.in_force()[:2] == (7, 7)


def test_boundary_pairs_are_accepted_exactly(live, key_file):
    r, url, _ = live
    assert H.push_delays(url, (0.007, 0.5), key_file)["samples"] == [7, 500]
    # float noise well below the grid tolerance is the grid value, not a clipped one
    assert H.push_delays(url, (0.1 + 0.2 - 0.3 + 0.03, 0.054), key_file)["samples"] == [30, 54]
    assert r.applies == 2


def test_host_rejects_non_finite_or_malformed_tau(live, key_file):
    r, url, _ = live
    for bad in ((float("nan"), 0.02), (0.02, float("inf")), (0.02,), "abc"):
        with pytest.raises(ValueError):
            H.push_delays(url, bad, key_file)
    assert r.applies == 0


def test_key_file_errors(tmp_path, live):
    _, url, _ = live
    short = tmp_path / "short.key"
    short.write_bytes(b"x" * 16)
    with pytest.raises(ValueError, match="at least 32"):
        H.read_delays(url, str(short))
    with pytest.raises(ValueError, match="no such file"):
        H.read_delays(url, str(tmp_path / "missing.key"))
    assert cli_main(["rig-status", "--rig", url, "--key-file", str(short)]) == 2


def test_bad_rig_addresses():
    assert P.parse_rig_url("tcp://127.0.0.1:5757") == ("tcp", ("127.0.0.1", 5757))
    assert P.parse_rig_url("serial:/dev/ttyUSB0?baud=9600") == ("serial", ("/dev/ttyUSB0", 9600))
    assert P.parse_rig_url("socket://127.0.0.1:1") == ("serial", ("socket://127.0.0.1:1", 115200))
    for bad in ("", "127.0.0.1:5757", "tcp://127.0.0.1", "tcp://:80", "serial:", "serial:/dev/x?baud=fast",
                "serial:/dev/x?speed=1"):
        with pytest.raises(ValueError, match="rig address"):
            P.parse_rig_url(bad)


# ------------------------------------------------------------------------------------------------
# the map check
# ------------------------------------------------------------------------------------------------

def test_unstable_pair_refused_with_map_and_accepted_with_force_and_reason(live, key_file, tmp_path, capsys):
    r, url, _ = live
    m = make_map(tmp_path / "map.h5")
    digest = hashlib.sha256(open(m, "rb").read()).hexdigest()
    chk = H.check_pair(m, UNSTABLE)
    assert chk["stable"] is False and chk["nu"] >= 1 and chk["root"].real > 0
    with pytest.raises(H.UnstablePairError, match=r"unstable .*--force --reason"):
        H.push_delays(url, UNSTABLE, key_file, map=m)
    assert r.applies == 0
    with pytest.raises(ValueError, match="reason"):
        H.push_delays(url, UNSTABLE, key_file, map=m, force=True)
    assert cli_main(["push", "--rig", url, "--tau", "0.1", "0.1", "--key-file", key_file, "--map", m]) != 0
    assert "unstable" in capsys.readouterr().err
    assert r.applies == 0
    ack = H.push_delays(url, UNSTABLE, key_file, map=m, force=True, reason="demonstrate the unstable pocket")
    assert ack["applied"] == [0.1, 0.1] and ack["map"] == digest
    st = H.read_delays(url, key_file)
    assert st["tau"] == [0.1, 0.1] and st["map"] == digest
    # stable pairs go through with the map's hash and no force
    assert H.check_pair(m, STABLE)["stable"] is True
    ack = H.push_delays(url, STABLE, key_file, map=m)
    assert ack["samples"] == [54, 48] and ack["map"] == digest
    assert H.push_delays(url, (0.007, 0.007), key_file, map=m)["samples"] == [7, 7]
    assert cli_main(["push", "--rig", url, "--tau", "0.054", "0.048", "--key-file", key_file, "--map", m,
                     "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["applied"] == [0.054, 0.048]
    r.stop()
    applies = [e for e in hw.read_log(tmp_path / "audit.jsonl") if e.get("event") == "apply"]
    forced = [e for e in applies if e["force"]]
    assert len(forced) == 1 and forced[0]["reason"] == "demonstrate the unstable pocket"
    assert forced[0]["map"] == digest


def test_the_map_check_uses_the_real_rightmost_root_engine(tmp_path):
    """No seam replaced: check_pair agrees with jaxctcr.rightmost_roots on the map's system."""
    m = make_map(tmp_path / "map.h5")
    for tau in (UNSTABLE, STABLE):
        ref = jaxctcr.rightmost_roots(jaxctcr.cart_pendulum(), np.array(tau), count=1)
        chk = H.check_pair(m, tau)
        assert chk["nu"] == int(ref.nu) and abs(chk["root"] - complex(ref.roots[0])) < 1e-8


def test_foreign_or_corrupt_map_files_are_clear_errors(live, key_file, tmp_path):
    r, url, _ = live
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5 at all\n")
    with pytest.raises(H.MapFileError, match="not a readable HDF5 file"):
        H.push_delays(url, STABLE, key_file, map=str(text))
    bare = tmp_path / "bare.h5"
    with h5py.File(bare, "w") as fh:
        fh.create_dataset("x", data=[1, 2])
    with pytest.raises(H.MapFileError, match="no 'system' attribute"):
        H.push_delays(url, STABLE, key_file, map=str(bare))
    bad = tmp_path / "bad.h5"
    with h5py.File(bad, "w") as fh:
        fh.attrs["system"] = "{not json"
    with pytest.raises(H.MapFileError, match="not valid JSON"):
        H.push_delays(url, STABLE, key_file, map=str(bad))
    wrong = tmp_path / "wrong.h5"
    with h5py.File(wrong, "w") as fh:
        fh.attrs["system"] = json.dumps({"kind": "banana"})
    with pytest.raises(H.MapFileError, match="kind"):
        H.push_delays(url, STABLE, key_file, map=str(wrong))
    three = tmp_path / "three.h5"
    make_map(three, jaxctcr.DelaySystem([[-1.0]], [[[0.1]], [[0.1]], [[0.1]]]))
    with pytest.raises(H.MapFileError, match="3 delays"):
        H.push_delays(url, STABLE, key_file, map=str(three))
    with pytest.raises(H.MapFileError, match="no such file"):
        H.push_delays(url, STABLE, key_file, map=str(tmp_path / "absent.h5"))
    assert cli_main(["push", "--rig", url, "--tau", "0.054", "0.048", "--key-file", key_file,
                     "--map", str(text)]) == 2
    assert r.applies == 0


# ------------------------------------------------------------------------------------------------
# the loop: one sample boundary, watchdogs
# ------------------------------------------------------------------------------------------------

def test_both_delays_switch_at_the_same_sample(live, key_file):
    r, url, _ = live
    pairs = [(0.010, 0.200), (0.200, 0.010), (0.030, 0.090), (0.090, 0.030)] * 5
    acks = []
    with H.RigClient(url, key_file) as c:
        for p in pairs:
            acks.append(c.push(p))
    assert r.wait_sample(acks[-1]["sample"] + 2)
    start = acks[0]["sample"] - 1
    trace = r.trace(start, acks[-1]["sample"] + 2)
    assert trace and trace[0][0] == start
    allowed = {(7, 7)} | {tuple(a["samples"]) for a in acks}
    used = [(a, b) for _, a, b in trace]
    assert set(used) <= allowed, f"a mixed pair was used: {set(used) - allowed}"
    # every change of either delay happens exactly at an acknowledged sample, both at once
    changes = [k for (k, a, b), (_, a0, b0) in zip(trace[1:], trace[:-1]) if (a, b) != (a0, b0)]
    ack_samples = {a["sample"] for a in acks}
    assert set(changes) <= ack_samples
    assert len(changes) == len(acks)  # consecutive pairs differ, so every push is one change
    for a in acks:  # each pair took effect, both delays together, at the sample its ack names
        k = a["sample"]
        assert (trace[k - start][1], trace[k - start][2]) == tuple(a["samples"])
        assert (trace[k - 1 - start][1], trace[k - 1 - start][2]) != tuple(a["samples"])


def test_host_silence_on_a_lease_falls_back_to_the_safe_pair(tmp_path, key_file):
    with live_rig(tmp_path, safe=(0.008, 0.009)) as (r, url, _):
        assert r.in_force()[:2] == (8, 9)  # start-up pair is the safe pair
        with H.RigClient(url, key_file) as c:
            lease = c.lease(0.25)
            assert lease["fallback"] == [0.008, 0.009]
            c.push(STABLE)
            # a living host: heartbeats keep the pair for well over the period
            t_end = time.monotonic() + 0.8
            while time.monotonic() < t_end:
                c.heartbeat()
                time.sleep(0.03)
            st = c.read()
            assert st["tau"] == [0.054, 0.048] and st["mode"] == "run" and st["lease"]["yours"]
            # then the host goes silent
            t0 = time.monotonic()
            while r.in_force().origin != "fallback" and time.monotonic() - t0 < 5:
                time.sleep(0.01)
            waited = time.monotonic() - t0
            assert r.in_force()[:2] == (8, 9), "the lease did not expire"
            assert waited >= 0.2
            with pytest.raises(H.RigRefused, match="holds no supervised lease") as ei:
                c.heartbeat()
            assert ei.value.code == "no_lease"
        st = H.read_delays(url, key_file)
        assert st["tau"] == [0.008, 0.009] and st["mode"] == "fallback" and st["lease"] is None
        # a new push is a deliberate act: it is applied and the rig runs again
        assert H.push_delays(url, STABLE, key_file)["samples"] == [54, 48]
    events = [e.get("event") for e in hw.read_log(tmp_path / "audit.jsonl")]
    assert "lease-expired" in events


def test_lease_expiry_with_safe_off_switches_motors_off(key_file):
    with live_rig(safe=None) as (r, url, _):
        with H.RigClient(url, key_file) as c:
            c.lease(0.05)
            t0 = time.monotonic()
            while r.fault is None and time.monotonic() - t0 < 5:
                time.sleep(0.01)
        assert r.fault and "lease expired" in r.fault
        with pytest.raises(H.RigRefused, match="latched fault") as ei:
            H.push_delays(url, STABLE, key_file)
        assert ei.value.code == "fault"
        assert H.read_delays(url, key_file)["mode"] == "fault"


def test_released_lease_does_not_fall_back(live, key_file):
    r, url, _ = live
    with H.RigClient(url, key_file) as c:
        c.lease(0.05)
        c.push(STABLE)
        c.release()
    time.sleep(0.3)
    assert r.in_force()[:2] == (54, 48) and r.in_force().origin == "push"


def test_sensor_timeout_latches_a_fault(live, key_file):
    r, url, _ = live
    H.push_delays(url, STABLE, key_file)
    r.inject("sensor")
    t0 = time.monotonic()
    while r.fault is None and time.monotonic() - t0 < 5:
        time.sleep(0.005)
    assert r.fault and r.fault.startswith("sensor timeout")
    st = H.read_delays(url, key_file)
    assert st["mode"] == "fault" and "sensor timeout" in st["fault"]
    with pytest.raises(H.RigRefused, match="motors are off") as ei:
        H.push_delays(url, (0.02, 0.02), key_file)
    assert ei.value.code == "fault" and r.applies == 1


def test_loop_stall_is_caught_by_the_watchdog(key_file):
    with live_rig(overrun_limit=0.2) as (r, url, _):
        assert alive(r)
        assert r.fault is None, r.fault
        r.inject("stall", 1.5)
        t0 = time.monotonic()
        while r.fault is None and time.monotonic() - t0 < 5:
            time.sleep(0.005)
        # caught by the watchdog thread while the loop is still hung, not after it comes back
        assert r.fault and r.fault.startswith("watchdog"), r.fault
        assert time.monotonic() - t0 < 1.2
        with pytest.raises(H.RigRefused) as ei:
            H.push_delays(url, STABLE, key_file)
        assert ei.value.code == "fault"


@pytest.mark.parametrize("plant", ["nonlinear", "linear"])
def test_emulated_loop_is_stable_where_the_map_says(plant):
    """Off the clock: the emulator's closed loop holds the pendulum at T1 and T2, loses it at (0.1, 0.1)."""
    peak = {}
    for pair in ((7, 7), (54, 48), (100, 100)):
        r = hw.Rig(KEY, hw.RigConfig(plant=plant, x0=(0.0, 0.02, 0.0, 0.0)), log=None)
        r._force = hw.InForce(pair[0], pair[1], 0, "", "push")
        r.advance(1000)
        th0 = abs(r.state[1])
        r.advance(2000)
        peak[pair] = (th0, abs(r.state[1]), r.state)
        r.stop()
    for pair in ((7, 7), (54, 48)):
        th0, th1, state = peak[pair]
        assert th1 < 2e-3 and all(np.isfinite(state)), (pair, state)
    th0, th1, state = peak[(100, 100)]
    assert th1 > 0.05 and all(np.isfinite(state)), state  # diverged (to the stops), never overflowed


# ------------------------------------------------------------------------------------------------
# restart, audit log, CLI process
# ------------------------------------------------------------------------------------------------

class RigProcess:
    """``python -m jaxctcr_rig.rig`` in a subprocess that stops by itself (--duration)."""

    def __init__(self, key_file, log, port=0, duration=60):
        env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "jaxctcr_rig.rig", "--port", str(port), "--key-file", key_file, "--log", log,
             "--duration", str(duration), "--overrun-limit", "5"],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=lambda: [self.lines.put(x) for x in self.proc.stdout], daemon=True).start()
        try:
            line = self.lines.get(timeout=60)
        except queue.Empty:
            self.stop()
            raise AssertionError("the rig process did not start within 60 s")
        assert "listening on tcp://127.0.0.1:" in line, line
        self.port = int(line.split("tcp://127.0.0.1:")[1].split()[0])
        self.url = f"tcp://127.0.0.1:{self.port}"

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


def test_rig_restart_mid_session(tmp_path, key_file):
    log = str(tmp_path / "audit.jsonl")
    first = RigProcess(key_file, log)
    try:
        client = H.RigClient(first.url, key_file, timeout=2.0, retries=3)
        a = client.push((0.02, 0.03))
        captured = client.last_frame
        assert client.read()["tau"] == [0.02, 0.03]
    finally:
        assert first.stop() == 0
    second = RigProcess(key_file, log, port=first.port)
    try:
        st0 = H.read_delays(second.url, key_file)
        assert st0["tau"] == [0.007, 0.007] and st0["now"] < 60_000  # a fresh rig at its safe pair
        # the same client object carries on: its link is dead, it reconnects and starts a new session
        b = client.push((0.04, 0.05))
        assert b["samples"] == [40, 50]
        st = client.read()
        assert st["tau"] == [0.04, 0.05] and st["sample"] == b["sample"]
        # a frame captured before the restart is refused after it
        raw = Raw(second.port)
        reply = raw.ask(captured)
        assert reply["ok"] is False and reply["error"] == "stale_session"
        raw.close()
        assert H.read_delays(second.url, key_file)["tau"] == [0.04, 0.05]
        client.close()
    finally:
        assert second.stop() == 0
    # one append-only log across both runs, chain intact, every request answered
    recs = hw.read_log(log)
    assert [e["event"] for e in recs if e.get("event") in ("boot", "stop")] == ["boot", "stop", "boot", "stop"]
    assert hw.verify_log(log) == len(recs)
    assert sum(e["kind"] == "in" for e in recs) == sum(e["kind"] == "out" for e in recs) > 0
    assert a["sample"] >= 0


def test_audit_log_records_everything_and_detects_tampering(tmp_path, key_file):
    log = tmp_path / "audit.jsonl"
    with live_rig(tmp_path) as (r, url, port):
        H.push_delays(url, STABLE, key_file)
        with pytest.raises(H.RigRefused):
            H.push_delays(url, (0.001, 0.02), key_file)
        raw = Raw(port)
        raw.send(b"garbage\xff")
        raw.close()
    recs = hw.read_log(log)
    ins = [e for e in recs if e["kind"] == "in"]
    outs = [e for e in recs if e["kind"] == "out"]
    assert len(ins) == len(outs) == 5  # 2 x (hello, push) + garbage
    assert any("garbage" in e["frame"] for e in ins)
    assert any('"error":"below_inherent"' in e["frame"] for e in outs)
    assert hw.verify_log(log) == len(recs)
    lines = log.read_bytes().splitlines(keepends=True)
    lines[3] = lines[3].replace(b'"kind"', b'"kinD"')
    log.write_bytes(b"".join(lines))
    with pytest.raises(ValueError, match="line 5 does not chain"):
        hw.verify_log(log)
    log.write_bytes(b"".join(lines[2:]))
    with pytest.raises(ValueError, match="truncated"):
        hw.verify_log(log)


def test_rig_cli_refuses_bad_settings(tmp_path, key_file):
    short = tmp_path / "short.key"
    short.write_bytes(b"k" * 8)
    from jaxctcr_rig.rig import main as rig_main

    assert rig_main(["--port", "0", "--key-file", str(short), "--log", str(tmp_path / "l")]) == 2
    assert rig_main(["--port", "0", "--key-file", key_file, "--safe", "0.0075", "0.01",
                     "--log", str(tmp_path / "l")]) == 2
    assert rig_main(["--key-file", key_file, "--log", str(tmp_path / "l")]) == 2


# ------------------------------------------------------------------------------------------------
# serial transport (pyserial, same framing)
# ------------------------------------------------------------------------------------------------

def test_serial_url_to_tcp_rig(live, key_file):
    """The host over pyserial's socket:// handler, the rig on TCP: same bytes on the wire."""
    r, _, port = live
    url = f"socket://127.0.0.1:{port}"
    ack = H.push_delays(url, STABLE, key_file)
    assert ack["samples"] == [54, 48]
    assert H.read_delays(url, key_file)["tau"] == [0.054, 0.048]


def _relay(srv, stop):
    """Accept two connections and pipe them into each other (a null-modem cable)."""
    a, _ = srv.accept()
    b, _ = srv.accept()

    def pipe(x, y):
        x.settimeout(0.2)
        while not stop.is_set():
            try:
                data = x.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                return
            if not data:
                return
            with contextlib.suppress(OSError):
                y.sendall(data)

    ts = [threading.Thread(target=pipe, args=(a, b), daemon=True), threading.Thread(target=pipe, args=(b, a), daemon=True)]
    for t in ts:
        t.start()
    stop.wait(30)
    for s in (a, b):
        s.close()


def test_rig_serving_a_serial_port(key_file, tmp_path):
    """Both ends on pyserial (socket:// through a null-modem relay), the rig on its serial server."""
    import serial

    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(10)
    stop = threading.Event()
    t = threading.Thread(target=_relay, args=(srv, stop), daemon=True)
    t.start()
    url = f"socket://127.0.0.1:{srv.getsockname()[1]}"
    r = hw.Rig(KEY, hw.RigConfig(overrun_limit=5.0), log=str(tmp_path / "audit.jsonl"))
    try:
        r.serve_serial(serial.serial_for_url(url, timeout=0.2))
        time.sleep(0.1)  # the relay pairs the rig's connection first
        with H.RigClient(url, key_file) as c:
            assert c.push(STABLE)["samples"] == [54, 48]
            assert c.read()["tau"] == [0.054, 0.048]
            with pytest.raises(H.RigRefused, match="off the 1 ms|1 ms sample grid"):
                c.push((0.0125, 0.02))
    finally:
        r.stop()
        stop.set()
        srv.close()
        t.join(5)


def test_framing_over_pyserial_loop():
    """loop:// echoes what is written: a frame survives the serial byte path intact and in pieces."""
    import serial

    port = serial.serial_for_url("loop://", timeout=0.2)
    link = P.SerialLink(port)
    frames = [P.encode_frame(KEY, P.REQUEST_PREFIX, {"v": 1, "op": "read", "nonce": "cd" * 16, "seq": i,
                                                     "ts": 1.5}) for i in (1, 2)]
    for f in frames:
        for i in range(0, len(f), 7):
            link.send(f[i:i + 7])
    for i, f in enumerate(frames, 1):
        line = link.readline(time.monotonic() + 2)
        body, signed = P.decode_frame(KEY, P.REQUEST_PREFIX, line)
        assert body["seq"] == i and line == f
    with pytest.raises(TimeoutError):
        link.readline(time.monotonic() + 0.05)
    link.close()


# ------------------------------------------------------------------------------------------------
# malformed input: the rig never crashes and never applies a bad frame
# ------------------------------------------------------------------------------------------------

def test_overlong_and_odd_lines_get_an_error_and_the_link_survives(live):
    r, _, port = live
    raw = Raw(port)
    raw.link.send(b"x" * 10000 + b"\n")
    b = raw.body(raw.link.readline(time.monotonic() + 5))
    assert b["error"] == "malformed" and "longer" in b["message"]
    for line in (b"", b"\r", b"CTCR/2 Q {} " + b"0" * 64, P.REPLY_PREFIX + b"{} " + b"0" * 64,
                 b"CTCR/1 Q {\"v\":1} " + b"A" * 64):
        b = raw.ask(line)
        assert b["ok"] is False and b["error"] in ("malformed", "version"), b
    raw.hello()
    # authenticated but wrong: duplicate keys, NaN, huge numbers, unknown field, bool seq
    sig = lambda text: P.REQUEST_PREFIX + text + b" " + P.mac_hex(KEY, P.REQUEST_PREFIX + text)  # noqa: E731
    n = raw.nonce.encode()
    bodies = [
        b'{"force":false,"map":"","nonce":"' + n + b'","op":"push","reason":null,"seq":5,"tau":[0.02,0.03],'
        b'"tau":[0.001,0.001],"ts":' + str(time.time()).encode() + b',"v":1}',
        b'{"force":false,"map":"","nonce":"' + n + b'","op":"push","reason":null,"seq":6,"tau":[NaN,0.03],'
        b'"ts":' + str(time.time()).encode() + b',"v":1}',
        b'{"force":false,"map":"","nonce":"' + n + b'","op":"push","reason":null,"seq":7,"tau":[1e999,0.03],'
        b'"ts":' + str(time.time()).encode() + b',"v":1}',
        b'{"force":false,"map":"","nonce":"' + n + b'","op":"push","reason":null,"seq":true,"tau":[0.02,0.03],'
        b'"ts":' + str(time.time()).encode() + b',"v":1}',
        b'{"extra":1,"force":false,"map":"","nonce":"' + n + b'","op":"push","reason":null,"seq":9,'
        b'"tau":[0.02,0.03],"ts":' + str(time.time()).encode() + b',"v":1}',
    ]
    for body in bodies:
        b = raw.ask(sig(body))
        assert b["ok"] is False and b["error"] == "malformed", b
    huge = (b'{"force":false,"map":"","nonce":"' + n + b'","op":"push","reason":null,"seq":10,"tau":[1'
            + b'0' * 400 + b',0.03],"ts":' + str(time.time()).encode() + b',"v":1}')
    b = raw.ask(sig(huge))
    assert b["ok"] is False and b["error"] == "bad_value" and "finite number" in b["message"], b
    b = raw.ask(sig(b'[' * 1500 + b']' * 1500))
    assert b["ok"] is False and b["error"] in ("malformed", "version")
    assert r.applies == 0 and alive(r)
    raw.seq = 10  # the refused seq-10 push used up its sequence number
    assert raw.ask(raw.frame(tau=[0.02, 0.03]))["ok"] and r.applies == 1
    raw.close()


def _would_apply(body, nonce, max_samples=500):
    """Independent statement of what a valid push is (the spec in PROTOCOL.md)."""
    fields = {"v", "op", "nonce", "seq", "ts", "tau", "map", "force", "reason"}
    if not isinstance(body, dict) or set(body) != fields:
        return False
    num = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    if not (type(body["v"]) is int and body["v"] == 1 and body["op"] == "push" and body["nonce"] == nonce):
        return False
    if not (type(body["seq"]) is int and 1 <= body["seq"] < 2 ** 63):
        return False
    if not (num(body["ts"]) and abs(body["ts"]) < 1e12 and abs(body["ts"] - time.time()) <= 10):
        return False
    m, f, rs = body["map"], body["force"], body["reason"]
    if not (m == "" or (isinstance(m, str) and len(m) == 64 and set(m) <= set("0123456789abcdef"))):
        return False
    if type(f) is not bool or not (rs is None or (isinstance(rs, str) and len(rs) <= 1000)):
        return False
    if f and not (rs or "").strip():
        return False
    tau = body["tau"]
    if not (isinstance(tau, list) and len(tau) == 2):
        return False
    for t in tau:
        if not num(t) or abs(t) > 1e6:
            return False
        x = t / 0.001
        if abs(x - round(x)) > 1e-6 or not 7 <= round(x) <= max_samples:
            return False
    return True



json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2 ** 70, 2 ** 70),
                      st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=20))
json_any = st.recursive(json_leaf, lambda c: st.one_of(st.lists(c, max_size=3),
                                                       st.dictionaries(st.text(max_size=5), c, max_size=3)),
                        max_leaves=6)
on_grid = st.integers(7, 500).map(lambda n: n / 1000)  # pushable
near = st.integers(-5, 600).map(lambda n: n / 1000)  # on the grid, some out of range
tau_value = st.one_of(on_grid, on_grid, on_grid, near, st.floats(-1, 1), st.floats(0.006, 0.51), json_any)


@pytest.fixture(scope="module")
def fuzz_rig():
    with live_rig() as (r, url, port):
        raw = Raw(port)
        raw.hello()
        yield r, raw
        raw.close()


SETTINGS = settings(max_examples=150, deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                             HealthCheck.too_slow])


def _check_reply_and_state(r, raw, reply, before):
    body = raw.body(reply)  # every reply is a well-formed, authenticated frame
    assert body["ok"] is False, body
    assert r.applies == before[0] and r.in_force() == before[1]


@SETTINGS
@given(data=st.binary(max_size=300))
def test_fuzz_random_lines(fuzz_rig, data):
    r, raw = fuzz_rig
    line = data.replace(b"\n", b"")
    before = (r.applies, r.in_force())
    _check_reply_and_state(r, raw, raw.send(line + b"\n"), before)


@SETTINGS
@given(tau=st.tuples(st.integers(7, 500), st.integers(7, 500)), pos=st.integers(0, 10 ** 6),
       kind=st.sampled_from(["flip", "truncate", "insert", "swap-mac"]), junk=st.binary(min_size=1, max_size=8),
       flip=st.integers(1, 255))
def test_fuzz_mutated_valid_frames(fuzz_rig, tau, pos, kind, junk, flip):
    r, raw = fuzz_rig
    good = raw.frame(tau=[tau[0] / 1000, tau[1] / 1000]).rstrip(b"\n")
    i = pos % len(good)
    if kind == "flip":
        bad = good[:i] + bytes([good[i] ^ flip]) + good[i + 1:]
    elif kind == "truncate":
        bad = good[:i]
    elif kind == "insert":
        bad = good[:i] + junk + good[i:]
    else:
        bad = good[:-64] + P.mac_hex(OTHER_KEY, good[:-65])
    bad = bad.replace(b"\n", b"\x00")
    assume(bad != good)
    before = (r.applies, r.in_force())
    _check_reply_and_state(r, raw, raw.send(bad + b"\n"), before)


@SETTINGS
@given(field=st.sampled_from(["v", "op", "nonce", "seq", "ts", "map", "force", "reason", "+extra", "-drop"]
                             + ["tau"] * 6),
       value=json_any, tau=st.tuples(tau_value, tau_value), force=st.sampled_from([False, False, True]),
       reason=st.one_of(st.none(), st.text(max_size=5), st.just("bench test"), st.just("bench test")))
def test_fuzz_authenticated_bodies(fuzz_rig, field, value, tau, force, reason):
    """Correctly signed frames with arbitrary content: applied iff the spec says the push is valid."""
    r, raw = fuzz_rig
    raw.seq += 1
    body = {"v": 1, "op": "push", "nonce": raw.nonce, "seq": raw.seq, "ts": time.time(),
            "tau": list(tau), "map": "", "force": force, "reason": reason}
    if field == "+extra":
        body["zz"] = value
    elif field == "-drop":
        body.pop(["tau", "seq", "ts", "map"][raw.seq % 4])
    elif field != "tau":
        body[field] = value
    try:
        frame = P.encode_frame(KEY, P.REQUEST_PREFIX, body)
    except (ValueError, P.ProtocolError):  # too long or unencodable: not a frame
        assume(False)
    max_sent = raw.seq - 1  # every seq sent so far on this session is <= max_sent
    seq = body.get("seq")
    valid = _would_apply(body, raw.nonce)
    fresh = type(seq) is int and seq > max_sent
    before = (r.applies, r.in_force())
    reply = raw.body(raw.send(frame))
    if valid and fresh:
        assert reply["ok"] is True, (body, reply)
        assert r.applies == before[0] + 1
        assert reply["samples"] == [round(t / 0.001) for t in body["tau"]]
    elif valid:  # an old seq: applied only if the rig had not consumed it (sequence gaps are allowed)
        assert reply["ok"] is True or reply["error"] == "replay", (body, reply)
        assert r.applies == before[0] + (1 if reply["ok"] else 0)
    else:
        assert reply["ok"] is False, (body, reply)
        assert r.applies == before[0] and r.in_force() == before[1]
    if type(seq) is int and raw.seq < seq < 2 ** 63:
        raw.seq = seq
    assert alive(r)


@settings(max_examples=400, deadline=None, database=None)
@given(line=st.binary(max_size=200), key=st.sampled_from([KEY, OTHER_KEY]))
def test_fuzz_decoder_only_raises_protocol_errors(line, key):
    try:
        body, signed = P.decode_frame(key, P.REQUEST_PREFIX, line)
    except P.ProtocolError as exc:
        assert exc.code in ("malformed", "version", "bad_mac")
    else:  # only a correctly signed frame decodes; random bytes never are
        raise AssertionError(f"random bytes decoded: {line!r}")


def test_rig_package_installs_as_jaxctcr_rig_not_hw():
    """The folder hw/ installs as ``jaxctcr_rig``: no top-level ``hw`` lands in users' environments."""
    tomllib = pytest.importorskip("tomllib")
    with open(os.path.join(ROOT, "pyproject.toml"), "rb") as f:
        conf = tomllib.load(f)["tool"]["setuptools"]
    assert "hw" not in conf["packages"] and "jaxctcr_rig" in conf["packages"]
    assert conf["package-dir"] == {"jaxctcr_rig": "hw"}
    assert hw.__name__ == "jaxctcr_rig" and hw.Rig.__module__ == "jaxctcr_rig._emulator"
