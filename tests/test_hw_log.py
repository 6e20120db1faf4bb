"""A cut tail, an edited last record, reordered or removed records or
segments are detected (hw.verify_log, python -m jaxctcr_rig.rig --verify-log); the log rotates with its chain
intact; a second rig on the same log refuses to start; a torn last line is recovered and recorded.
"""

from __future__ import annotations

import json
import os
import shutil

import pytest

import jaxctcr_rig as hw
from jaxctcr_rig import _audit as A
from jaxctcr_rig.rig import main as rig_main
from jaxctcr import hw as H
from test_hw import KEY, OTHER_KEY, STABLE, RigProcess, key_file, live_rig  # noqa: F401  (key_file: a fixture)


def _make_log(tmp_path, pushes=3, **cfg):
    with live_rig(tmp_path, **cfg) as (r, url, port):
        with H.RigClient(url, KEY) as c:
            for i in range(pushes):
                c.push((0.01 + 0.001 * i, 0.02))
    return tmp_path / "audit.jsonl"


def _lines(p):
    return p.read_bytes().splitlines(keepends=True)


def _verify_cli(path, key_file, capsys):  # noqa: F811
    capsys.readouterr()
    rc = rig_main(["--verify-log", str(path), "--key-file", key_file])
    cap = capsys.readouterr()
    return rc, cap.out + cap.err


def test_intact_log_verifies_and_cli_says_so(tmp_path, key_file, capsys):  # noqa: F811
    log = _make_log(tmp_path)
    n = len(hw.read_log(log))
    assert hw.verify_log(log) == n  # the chain and the head's numbers without the key
    assert hw.verify_log(log, KEY) == n  # and every HMAC with it
    assert hw.verify_log(log, key_file) == n
    rc, out = _verify_cli(log, key_file, capsys)
    assert rc == 0 and f"intact: {n} records" in out and "HMAC checked" in out
    head = A.read_head(log, KEY)
    assert head["n"] == n and head["segment"] == 1
    # with another key nothing verifies
    with pytest.raises(hw.LogVerifyError, match="HMAC"):
        hw.verify_log(log, OTHER_KEY)


def test_cut_tail_is_detected(tmp_path, key_file, capsys):  # noqa: F811
    log = _make_log(tmp_path)
    lines = _lines(log)
    for cut in (1, 3):
        log.write_bytes(b"".join(lines[:-cut]))
        for key in (None, KEY):
            with pytest.raises(hw.LogVerifyError, match=rf"ends at line {len(lines) - cut} .* tail .*was cut") as ei:
                hw.verify_log(log, key)
            assert ei.value.line == len(lines) - cut + 1
        rc, out = _verify_cli(log, key_file, capsys)
        assert rc == 1 and "NOT INTACT" in out and "was cut" in out and len(out.strip().splitlines()) == 1
    # cut to nothing
    log.write_bytes(b"")
    with pytest.raises(hw.LogVerifyError, match="was cut"):
        hw.verify_log(log, KEY)


def test_edited_last_record_is_detected(tmp_path, key_file, capsys):  # noqa: F811
    log = _make_log(tmp_path)
    lines = _lines(log)
    last = lines[-1]
    assert b'"event": "stop"' in last
    edited = last.replace(b'"event": "stop"', b'"event": "stoq"')
    log.write_bytes(b"".join(lines[:-1] + [edited]))
    with pytest.raises(hw.LogVerifyError, match=rf"line {len(lines)} .*HMAC") as ei:
        hw.verify_log(log, KEY)
    assert ei.value.line == len(lines)
    with pytest.raises(hw.LogVerifyError, match=rf"line {len(lines)} .*differs from the one the head record"):
        hw.verify_log(log)  # without the key the head still catches it
    rc, out = _verify_cli(log, key_file, capsys)
    assert rc == 1 and f"line {len(lines)}" in out
    # an edit that also fixes the MAC needs the key: with another key the MAC fails all the same
    rec = json.loads(last)
    rec.pop("mac")
    rec["event"] = "stoq"
    forged = A.encode_record(rec, OTHER_KEY)
    log.write_bytes(b"".join(lines[:-1] + [forged]))
    with pytest.raises(hw.LogVerifyError, match="HMAC"):
        hw.verify_log(log, KEY)


def test_edited_middle_record_and_reordering_name_the_first_bad_line(tmp_path, key_file, capsys):  # noqa: F811
    log = _make_log(tmp_path)
    lines = _lines(log)
    i = 5  # 0-based: line 6
    bad = lines[:i] + [lines[i].replace(b'"kind": "', b'"kind": "x')] + lines[i + 1:]
    log.write_bytes(b"".join(bad))
    with pytest.raises(hw.LogVerifyError, match=r"line 6 .*HMAC") as ei:
        hw.verify_log(log, KEY)
    assert ei.value.line == 6
    with pytest.raises(hw.LogVerifyError, match="line 7 does not chain to line 6"):
        hw.verify_log(log)
    swapped = lines[:i] + [lines[i + 1], lines[i]] + lines[i + 2:]
    log.write_bytes(b"".join(swapped))
    with pytest.raises(hw.LogVerifyError, match="line 6 does not chain to line 5") as ei:
        hw.verify_log(log, KEY)
    assert ei.value.line == 6
    rc, out = _verify_cli(log, key_file, capsys)
    assert rc == 1 and "line 6" in out
    dropped = lines[:i] + lines[i + 1:]
    log.write_bytes(b"".join(dropped))
    with pytest.raises(hw.LogVerifyError, match="line 6 does not chain"):
        hw.verify_log(log, KEY)
    log.write_bytes(b"".join(lines[2:]))
    with pytest.raises(hw.LogVerifyError, match="truncated"):
        hw.verify_log(log, KEY)


def test_head_record_is_required_and_authenticated(tmp_path, key_file, capsys):  # noqa: F811
    log = _make_log(tmp_path)
    head = tmp_path / "audit.jsonl.head"
    saved = head.read_bytes()
    head.unlink()
    with pytest.raises(hw.LogVerifyError, match="head record is missing"):
        hw.verify_log(log, KEY)
    rec = json.loads(saved)
    rec.pop("mac")
    head.write_bytes(A.encode_record(rec, OTHER_KEY))
    with pytest.raises(hw.LogVerifyError, match="head record fails its HMAC"):
        hw.verify_log(log, KEY)
    # a cut tail with a head re-written to match, by someone without the key
    lines = _lines(log)
    log.write_bytes(b"".join(lines[:-2]))
    rec.update(n=len(lines) - 2, size=sum(map(len, lines[:-2])), last=A._sha(lines[-3]))
    head.write_bytes(A.encode_record(rec, None))
    with pytest.raises(hw.LogVerifyError, match="head record fails its HMAC"):
        hw.verify_log(log, KEY)
    rc, out = _verify_cli(log, key_file, capsys)
    assert rc == 1 and "head record" in out


def test_rotation_keeps_the_chain_across_files(tmp_path, key_file, capsys):  # noqa: F811
    log = _make_log(tmp_path, pushes=40, log_max_bytes=4096, log_keep=3)
    segs = sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("audit.jsonl.") and p.name[12:].isdigit())
    assert len(segs) == 3, segs  # older segments removed by the policy
    assert all(os.path.getsize(tmp_path / s) < 4096 + 4200 for s in segs)
    total = sum(len(_lines(tmp_path / s)) for s in segs) + len(_lines(log))
    assert hw.verify_log(log, KEY) == total
    rc, out = _verify_cli(log, key_file, capsys)
    assert rc == 0 and "in 4 files" in out and "older segments were removed" in out
    first = json.loads(_lines(log)[0])
    assert first["event"] == "segment" and first["segment"] == int(segs[-1].rsplit(".", 1)[1]) + 1
    # a removed or cut old segment is detected
    mid = tmp_path / segs[1]
    saved = mid.read_bytes()
    mid.unlink()
    with pytest.raises(hw.LogVerifyError, match=rf"{segs[1]}: this segment of the log is missing"):
        hw.verify_log(log, KEY)
    mid.write_bytes(saved[: saved.rindex(b"\n", 0, len(saved) - 1) + 1])
    with pytest.raises(hw.LogVerifyError, match="does not chain to the last line of the previous segment"):
        hw.verify_log(log, KEY)
    mid.write_bytes(saved)
    oldest = tmp_path / segs[0]
    oldest.unlink()
    with pytest.raises(hw.LogVerifyError, match="missing"):
        hw.verify_log(log, KEY)


def test_a_restarted_rig_continues_the_rotated_chain(tmp_path):
    _make_log(tmp_path, pushes=15, log_max_bytes=4096, log_keep=50)
    log = _make_log(tmp_path, pushes=15, log_max_bytes=4096, log_keep=50)
    recs = hw.read_log(log)
    n = hw.verify_log(log, KEY)
    assert n > len(recs)
    boots = 0
    for p in sorted(tmp_path.iterdir()):
        if p.name.startswith("audit.jsonl"):
            if p.suffix in (".head", ".lock"):
                continue
            boots += sum(e.get("event") == "boot" for e in hw.read_log(p))
    assert boots == 2


def test_second_rig_on_the_same_log_refuses(tmp_path, key_file, capsys):  # noqa: F811
    log = str(tmp_path / "audit.jsonl")
    with live_rig(tmp_path) as (r, url, port):
        with pytest.raises(hw.AuditLogError, match=rf"in use by another rig \(pid {os.getpid()} "):
            hw.Rig(KEY, log=log)
        assert rig_main(["--port", "0", "--key-file", key_file, "--log", log, "--duration", "1"]) == 2
        err = capsys.readouterr().err
        assert "in use by another rig" in err and "another --log" in err and len(err.strip().splitlines()) == 1
        assert H.read_delays(url, KEY)["tau"] == [0.007, 0.007]  # the first is undisturbed
    assert hw.verify_log(log, KEY) == len(hw.read_log(log))
    # released when the first stops
    hw.Rig(KEY, log=log).stop()
    assert hw.verify_log(log, KEY) == len(hw.read_log(log))


def test_second_rig_process_is_named(tmp_path, key_file):  # noqa: F811
    log = str(tmp_path / "audit.jsonl")
    proc = RigProcess(key_file, log, duration=30)
    try:
        with pytest.raises(hw.AuditLogError, match=rf"pid {proc.proc.pid} "):
            hw.Rig(KEY, log=log)
    finally:
        assert proc.stop() == 0
    assert hw.verify_log(log, KEY) == len(hw.read_log(log))


def test_torn_last_line_is_recovered_and_recorded(tmp_path, key_file, capsys):  # noqa: F811
    log = _make_log(tmp_path)
    intact = log.read_bytes()
    torn = b'{"conn":3,"frame":"CTCR/1 Q {\\"cn\\":\\"ab'  # a crash in the middle of a write
    log.write_bytes(intact + torn)
    with pytest.raises(hw.LogVerifyError, match="torn"):
        hw.verify_log(log, KEY)
    rc, out = _verify_cli(log, key_file, capsys)
    assert rc == 1 and "torn" in out
    with live_rig(tmp_path) as (r, url, port):
        H.push_delays(url, STABLE, KEY)
    recs = hw.read_log(log)
    rec = [e for e in recs if e.get("event") == "recover"]
    assert len(rec) == 1 and rec[0]["what"] == "torn-line" and rec[0]["bytes"] == len(torn)
    assert rec[0]["first"].startswith('{"conn":3')
    assert log.read_bytes().startswith(intact) and torn not in log.read_bytes()
    assert hw.verify_log(log, KEY) == len(recs)


def test_records_written_after_the_last_head_update_are_adopted(tmp_path):
    """A crash between writing records and rewriting the head leaves authentic unsealed records."""
    log = _make_log(tmp_path)
    head = tmp_path / "audit.jsonl.head"
    old_head = head.read_bytes()
    log2 = _make_log(tmp_path)  # the same log, continued
    assert log2 == log
    head.write_bytes(old_head)  # as if the second run had died before sealing anything
    n = hw.verify_log(log, KEY)  # authentic records past the head are accepted with the key ...
    rep = hw.check_log(log, KEY)
    assert rep["unsealed"] > 0 and rep["records"] == n
    with live_rig(tmp_path):  # ... and adopted, with a record saying so, by the next rig
        pass
    recs = hw.read_log(log)
    assert [e["what"] for e in recs if e.get("event") == "recover"] == ["unsealed"]
    assert hw.check_log(log, KEY)["unsealed"] == 0


def test_rig_refuses_a_tampered_log_and_adopts_an_old_one(tmp_path, key_file, capsys):  # noqa: F811
    log = _make_log(tmp_path)
    lines = _lines(log)
    log.write_bytes(b"".join(lines[:3] + [lines[3].replace(b'"kind": "', b'"kind": "y')] + lines[4:]))
    with pytest.raises(hw.AuditLogError, match=r"fails verification .*line 4 .*move it"):
        hw.Rig(KEY, log=str(log))
    assert rig_main(["--port", "0", "--key-file", key_file, "--log", str(log)]) == 2
    assert "fails verification" in capsys.readouterr().err
    # a log of an older rig (no MACs, no head) is continued, and the adoption recorded
    old = tmp_path / "old" / "audit.jsonl"
    old.parent.mkdir()
    prev, out = "", []
    for i in range(3):
        line = (json.dumps({"kind": "event", "event": "boot", "n": i, "prev": prev, "t": 1.0}, sort_keys=True)
                + "\n").encode()
        prev = A._sha(line)
        out.append(line)
    old.write_bytes(b"".join(out))
    hw.Rig(KEY, log=str(old)).stop()
    recs = hw.read_log(old)
    assert [e["what"] for e in recs if e.get("event") == "recover"] == ["adopt"]
    assert hw.verify_log(old, KEY) == len(recs)


def test_live_log_verifies_while_the_rig_runs(tmp_path, key_file):  # noqa: F811
    with live_rig(tmp_path) as (r, url, port):
        H.push_delays(url, STABLE, KEY)
        r.log.flush()
        snap = tmp_path / "snap"
        snap.mkdir()
        for name in ("audit.jsonl", "audit.jsonl.head"):
            shutil.copy(tmp_path / name, snap / name)
        assert hw.verify_log(tmp_path / "audit.jsonl", KEY) > 0
        assert hw.verify_log(snap / "audit.jsonl", KEY) > 0
