"""A connection flood, slow-drip and garbage clients cannot jam the rig, the
log of unauthenticated input is bounded, and the host refuses what the rig would (maps of another
system, incomplete maps, 1e308 s, non-rig URL schemes) with one clear line.

Every server binds 127.0.0.1 on a free port; counts and times are bounded and every test stops by
itself.
"""

from __future__ import annotations

import os
import selectors
import socket
import threading
import time

import h5py
import numpy as np
import pytest

import jaxctcr_rig as hw
import jaxctcr
from jaxctcr.hw import protocol as P
from jaxctcr import hw as H
from jaxctcr.cli import main as cli_main
from test_hw import KEY, STABLE, Raw, key_file, live_rig, make_map  # noqa: F401  (key_file: a fixture)


def _connect(port):
    return socket.create_connection(("127.0.0.1", port), timeout=5)


def _wait_closed(socks, until):
    """Read every socket until the peer closes it or ``until`` (monotonic); the sockets still open."""
    sel = selectors.DefaultSelector()
    for s in socks:
        s.setblocking(False)
        sel.register(s, selectors.EVENT_READ)
    left = set(socks)
    while left and time.monotonic() < until:
        for key, _ in sel.select(max(0.0, min(0.2, until - time.monotonic()))):
            s = key.fileobj
            try:
                data = s.recv(65536)
            except BlockingIOError:
                continue
            except OSError:
                data = b""
            if not data:
                sel.unregister(s)
                left.discard(s)
    sel.close()
    return left


def _log_size(path):
    return os.path.getsize(path) if os.path.exists(path) else 0


# ------------------------------------------------------------------------------------------------
# flood, slow drip, garbage
# ------------------------------------------------------------------------------------------------

def test_push_within_a_second_under_200_idle_sockets_and_slow_drip_clients(tmp_path, key_file):  # noqa: F811
    with live_rig(tmp_path, handshake_timeout=1.5) as (r, url, port):
        t_open = time.monotonic()
        idle = [_connect(port) for _ in range(200)]
        stop = threading.Event()
        ended = []

        def drip():  # one byte every 50 ms, never a newline (and never a hello)
            s = _connect(port)
            try:
                while not stop.is_set():
                    s.send(b"x")
                    time.sleep(0.05)
            except OSError:
                ended.append(time.monotonic())
            finally:
                s.close()

        drippers = [threading.Thread(target=drip, daemon=True) for _ in range(3)]
        for t in drippers:
            t.start()
        time.sleep(0.2)
        try:
            t0 = time.monotonic()
            ack = H.push_delays(url, STABLE, key_file, retries=0)
            took = time.monotonic() - t0
            assert ack["samples"] == [54, 48]
            assert took < 1.0, f"the push took {took:.2f} s under the flood"
            assert H.read_delays(url, key_file, retries=0)["tau"] == [0.054, 0.048]
            # the rig closes every connection that sent no hello at its handshake deadline, however
            # busy it keeps the line
            still = _wait_closed(idle, t_open + 1.5 + 2.0)
            assert not still, f"{len(still)} idle connections outlived the handshake deadline"
            for t in drippers:
                t.join(2.5)
            assert len(ended) == 3, "a slow-drip client outlived the handshake deadline"
            assert max(ended) - t_open < 1.5 + 2.0
            # and a host still gets in after the flood
            assert H.read_delays(url, key_file, retries=0)["tau"] == [0.054, 0.048]
        finally:
            stop.set()
            for s in idle:
                s.close()
        assert r.applies == 1
    recs = hw.read_log(tmp_path / "audit.jsonl")
    closes = [e for e in recs if e.get("event") == "unauth-close"]
    assert sum(e["why"] == "handshake-timeout" for e in closes) >= 200
    assert all(e["bytes"] < 200 for e in closes)
    assert hw.verify_log(tmp_path / "audit.jsonl", KEY) == len(recs)


def test_full_pending_table_drops_the_oldest_for_a_new_host(key_file):  # noqa: F811
    with live_rig(max_pending=5, handshake_timeout=30.0) as (r, url, port):
        idle = [_connect(port) for _ in range(5)]
        time.sleep(0.1)
        assert H.push_delays(url, STABLE, key_file, retries=0)["samples"] == [54, 48]
        # the oldest waiting connection made room
        assert not _wait_closed(idle[:1], time.monotonic() + 2.0)
        for s in idle:
            s.close()


def test_garbage_never_renews_a_timer(key_file):  # noqa: F811
    with live_rig(handshake_timeout=0.6, idle_timeout=0.6) as (r, url, port):
        # before the hello: a line every 0.1 s does not extend the handshake deadline
        s = _connect(port)
        t0 = time.monotonic()
        closed_at = None
        s.settimeout(0.05)
        while time.monotonic() - t0 < 3.0:
            try:
                s.sendall(b"hello?\n")
            except OSError:
                closed_at = time.monotonic()
                break
            try:
                while True:
                    data = s.recv(65536)
                    if not data:
                        closed_at = time.monotonic()
                        break
            except socket.timeout:
                pass
            if closed_at:
                break
            time.sleep(0.05)
        s.close()
        assert closed_at is not None and closed_at - t0 < 1.4, "garbage extended the handshake deadline"
        # after the hello: garbage does not renew the idle timer ...
        raw = Raw(port)
        raw.hello()
        t0 = time.monotonic()
        gone = None
        while time.monotonic() - t0 < 3.0:
            try:
                b = raw.ask(b"not a frame")
                assert b["ok"] is False and b["error"] == "malformed"
            except (OSError, TimeoutError, P.ProtocolError):
                gone = time.monotonic()
                break
            time.sleep(0.1)
        raw.close()
        assert gone is not None and gone - t0 < 1.4, "garbage renewed the idle timer"
        # ... but authenticated requests do
        raw = Raw(port)
        raw.hello()
        t0 = time.monotonic()
        while time.monotonic() - t0 < 1.5:
            assert raw.ask(raw.frame(op="read"))["ok"]
            time.sleep(0.1)
        raw.close()


def test_handshake_deadline_is_announced(key_file):  # noqa: F811
    with live_rig(handshake_timeout=0.3) as (r, url, port):
        s = _connect(port)
        s.settimeout(3)
        line = s.makefile("rb").readline()
        body = P.decode_frame(KEY, P.REPLY_PREFIX, line)[0]
        assert body["error"] == "handshake_timeout" and "hello" in body["message"]
        assert s.recv(10) == b""
        s.close()


def test_a_replayed_hello_gets_no_session(key_file):  # noqa: F811
    with live_rig(max_connections=2) as (r, url, port):
        a = Raw(port)
        hello = P.encode_frame(KEY, P.REQUEST_PREFIX, {"v": 1, "op": "hello", "cn": "5a" * 16, "ts": time.time()})
        assert a.ask(hello)["ok"]
        b = Raw(port)
        for _ in range(3):  # the captured hello, replayed within the time window
            reply = b.ask(hello)
            assert reply["ok"] is False and reply["error"] == "replay"
        # no slot was taken: a real host still gets the second one
        assert H.read_delays(url, key_file, retries=0)["tau"] == [0.007, 0.007]
        a.close()
        b.close()


def test_garbage_flood_grows_the_log_bounded(tmp_path, key_file):  # noqa: F811
    """40 000 garbage lines (50 connections x 800) and 5 000 inside a session: the log stays small."""
    log = tmp_path / "audit.jsonl"
    with live_rig(tmp_path, handshake_timeout=2.0) as (r, url, port):
        socks = []
        junk = b"GET / HTTP/1.1 garbage garbage garbage garbage\n" * 800
        for _ in range(50):
            s = _connect(port)
            try:
                s.sendall(junk)
            except OSError:
                pass
            socks.append(s)
        assert not _wait_closed(socks, time.monotonic() + 5.0)
        for s in socks:
            s.close()
        # inside an authenticated session: every line answered, only the first few logged
        raw = Raw(port)
        raw.hello()
        n = 5000
        got = []

        def reader():
            try:
                for _ in range(n):
                    got.append(raw.link.readline(time.monotonic() + 10))
            except (OSError, TimeoutError):
                pass

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        raw.link.send(b"\x00garbage line\n" * n)
        t.join(30)
        assert len(got) == n
        assert raw.ask(raw.frame(op="read"))["ok"]
        raw.close()
        assert H.push_delays(url, STABLE, key_file)["samples"] == [54, 48]
    size = _log_size(log)
    assert size < 150_000, f"the audit log grew to {size} bytes"
    recs = hw.read_log(log)
    sess = [e for e in recs if e.get("event") == "disconnect" and e.get("unauth_lines", 0) >= n]
    assert len(sess) == 1 and sess[0]["unauth_logged"] <= 2
    bounded = [e for e in recs if e["kind"] == "in" and e.get("bounded")]
    assert bounded and all(len(e["frame"]) <= 200 * 4 for e in bounded)
    assert hw.verify_log(log, KEY) == len(recs)
    assert r.applies == 1


# ------------------------------------------------------------------------------------------------
# the host: maps, ranges, addresses, key files
# ------------------------------------------------------------------------------------------------

def test_rig_reports_its_system():
    with live_rig() as (r, url, port):
        digest = P.system_digest(jaxctcr.cart_pendulum())
        assert r.system_digest == digest
        with H.RigClient(url, KEY) as c:
            assert c.hello()["system"] == digest
            assert c.read()["system"] == digest


def test_push_map_must_be_complete_and_of_the_rigs_system(tmp_path, key_file, capsys):  # noqa: F811
    with live_rig() as (r, url, port):
        good = make_map(tmp_path / "good.h5")
        assert H.push_delays(url, STABLE, key_file, map=good)["samples"] == [54, 48]
        # another system (other LQR weights, so other gains)
        other = make_map(tmp_path / "other.h5", jaxctcr.cart_pendulum(lqr_R=2.0))
        with pytest.raises(H.SystemMismatchError, match="another system than the rig runs"):
            H.push_delays(url, (0.02, 0.02), key_file, map=other)
        # a checkpoint: by its name, its ledger, or its complete flag
        part = make_map(tmp_path / "run.h5.partial", complete=0)
        with h5py.File(part, "a") as fh:
            fh.create_dataset("tile_done", data=np.array([1, 0, 0], np.uint8))
        with pytest.raises(H.MapFileError, match=r"incomplete checkpoint .*--resume"):
            H.push_delays(url, (0.02, 0.02), key_file, map=part)
        renamed = tmp_path / "renamed.h5"
        os.rename(part, renamed)
        with pytest.raises(H.MapFileError, match=r"incomplete checkpoint of `jaxctcr map` \(1 of 3 tiles done\)"):
            H.push_delays(url, (0.02, 0.02), key_file, map=str(renamed))
        flagged = make_map(tmp_path / "flagged.h5", complete=0)
        with pytest.raises(H.MapFileError, match="incomplete"):
            H.push_delays(url, (0.02, 0.02), key_file, map=flagged)
        sim = make_map(tmp_path / "sim.h5", kind="simulation")
        with pytest.raises(H.MapFileError, match="'simulation' file, not a map"):
            H.push_delays(url, (0.02, 0.02), key_file, map=sim)
        assert r.applies == 1
        for bad, words in ((other, "another system"), (str(renamed), "incomplete checkpoint"),
                           (str(tmp_path / "run.h5.partial"), "(a .partial file)")):
            capsys.readouterr()
            assert cli_main(["push", "--rig", url, "--tau", "0.02", "0.02", "--key-file", key_file,
                             "--map", bad]) != 0
            err = capsys.readouterr().err
            assert words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert r.applies == 1


def test_huge_tau_is_above_buffer_not_internal(key_file, tmp_path):  # noqa: F811
    with live_rig() as (r, url, port):
        for tau, code in (((1e308, 0.02), "above_buffer"), ((0.02, 1e308), "above_buffer"),
                          ((-1e308, 0.02), "below_inherent"), ((1e300, 1e300), "above_buffer")):
            with pytest.raises(H.RigRefused) as ei:
                H.push_delays(url, tau, key_file)
            assert ei.value.code == code, ei.value
        # with a map the host checks the rig's range before the root engine (nothing is sent)
        m = make_map(tmp_path / "m.h5")
        t0 = time.monotonic()
        with pytest.raises(H.RigRefused, match="above the rig's delay buffer") as ei:
            H.push_delays(url, (1e308, 0.02), key_file, map=m)
        assert ei.value.code == "above_buffer" and time.monotonic() - t0 < 5
        # and by hand, a signed frame with 1e308
        raw = Raw(port)
        raw.hello()
        b = raw.ask(raw.frame(tau=[1e308, 0.02]))
        assert b["ok"] is False and b["error"] == "above_buffer", b
        raw.close()
        assert r.applies == 0


def test_host_warns_about_a_readable_key_file(tmp_path, capsys):
    with live_rig() as (r, url, port):
        kf = tmp_path / "open.key"
        kf.write_bytes(KEY)
        kf.chmod(0o644)
        with pytest.warns(H.KeyFileWarning, match="readable by group/others .*chmod 600"):
            H.read_delays(url, str(kf))
        capsys.readouterr()
        assert cli_main(["rig-status", "--rig", url, "--key-file", str(kf)]) == 0
        err = capsys.readouterr().err
        assert err.startswith("jaxctcr rig-status: warning: key file") and "chmod 600" in err
        assert cli_main(["push", "--rig", url, "--tau", "0.02", "0.03", "--key-file", str(kf)]) == 0
        assert "jaxctcr push: warning:" in capsys.readouterr().err


def test_non_rig_url_schemes_are_refused_at_once(key_file, capsys):  # noqa: F811
    for url in ("http://127.0.0.1:5757", "https://rig.example/", "ftp://x:1"):
        with pytest.raises(ValueError, match="is not a rig transport"):
            P.parse_rig_url(url)
        t0 = time.monotonic()
        assert cli_main(["rig-status", "--rig", url, "--key-file", key_file]) == 2
        err = capsys.readouterr().err
        assert "not a rig transport" in err and "tcp://HOST:PORT" in err and len(err.strip().splitlines()) == 1
        assert time.monotonic() - t0 < 1.0
    for ok in ("socket://127.0.0.1:1", "rfc2217://h:1", "loop://", "tcp://127.0.0.1:1", "serial:/dev/ttyS0"):
        P.parse_rig_url(ok)


def test_rig_cli_settings_are_one_line_errors(tmp_path, key_file, capsys):  # noqa: F811
    from jaxctcr_rig.rig import main as rig_main

    for extra, words in ((["--log-max-bytes", "10"], "log_max_bytes"), (["--handshake-timeout", "0"], "handshake"),
                         (["--max-connections", "0"], "max_connections"), (["--log-keep", "-1"], "log_keep")):
        assert rig_main(["--port", "0", "--key-file", key_file, "--log", str(tmp_path / "l"), *extra]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1, err
    d = tmp_path / "dir"
    d.mkdir()
    assert rig_main(["--port", "0", "--key-file", key_file, "--log", str(d)]) == 2
    assert "is a directory" in capsys.readouterr().err
    assert rig_main(["--port", "0", "--key-file", key_file, "--log", str(tmp_path / "no" / "l")]) == 2
    assert "does not exist" in capsys.readouterr().err
