"""The rig emulator's transports: TCP (one network thread serving every connection until its
authenticated hello, then a thread per session) and a serial line. A mixin of :class:`Rig`."""

from __future__ import annotations

import collections
import errno
import selectors
import socket
import threading
import time

from jaxctcr.hw.protocol import REQUEST_PREFIX, TOO_LONG, ProtocolError, SerialLink, SocketLink, decode_frame


class Session:
    """The per-link state: the rig's nonce (set by hello), the last sequence number, the last reply,
    and the counters of what the link sent (unauthenticated input is logged bounded)."""

    __slots__ = ("id", "peer", "nonce", "seq", "last", "lines", "bad", "bad_bytes", "bad_logged",
                 "last_auth", "authed_line")

    def __init__(self, sid: int, peer: str):
        self.id, self.peer = sid, peer
        self.nonce = None
        self.seq = 0
        self.last = None  # (digest of the signed bytes, reply frame)
        self.lines = 0
        self.bad = 0  # lines logged bounded: unauthenticated, or authenticated outside a session
        self.bad_bytes = 0
        self.bad_logged = 0
        self.last_auth = time.monotonic()  # the last authenticated frame (the idle timer)
        self.authed_line = False


class _Pending:
    """A TCP connection that has not completed its hello (served by the network thread)."""

    __slots__ = ("sock", "link", "sess", "deadline", "bytes", "first")

    def __init__(self, sock, link, sess, deadline):
        self.sock, self.link, self.sess, self.deadline = sock, link, sess, deadline
        self.bytes = 0
        self.first = b""


class Transports:
    """Serving :meth:`Rig.handle_line` over TCP and serial links (mixed into :class:`Rig`)."""


    def serve_tcp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Listen on host:port (loopback by default); returns the port. Starts the loop if needed.

        One network thread serves every connection until its authenticated hello (with a deadline of
        ``handshake_timeout`` from the accept, never extended); only then does the connection take
        one of the ``max_connections`` session slots and a thread of its own."""
        self.start()
        srv = socket.create_server((host, port), backlog=128)
        srv.setblocking(False)
        self._servers.append(srv)
        port = srv.getsockname()[1]
        self.log.record("event", event="listen", transport=f"tcp://{host}:{port}")
        t = threading.Thread(target=self._run_net, args=(srv,), name="rig-net", daemon=True)
        t.start()
        self._threads.append(t)
        return port

    # -- the network thread: connections before their hello ------------------------------------
    def _run_net(self, srv):
        sel = selectors.DefaultSelector()
        pending: collections.OrderedDict = collections.OrderedDict()  # accept order == deadline order
        try:
            sel.register(srv, selectors.EVENT_READ, None)
        except (OSError, ValueError):
            return
        try:
            while not self._stopping.is_set():
                timeout = 0.2
                if pending:
                    first = next(iter(pending.values()))
                    timeout = max(0.0, min(timeout, first.deadline - time.monotonic()))
                try:
                    events = sel.select(timeout)
                except (OSError, ValueError):
                    return
                for key, _ in events:
                    if key.data is None:
                        if not self._accept_some(srv, sel, pending):
                            return
                    elif key.data.sock.fileno() in pending:
                        self._read_pending(key.data, sel, pending)
                now = time.monotonic()
                while pending:
                    p = next(iter(pending.values()))
                    if p.deadline > now:
                        break
                    self._drop(p, sel, pending, "handshake-timeout", self._error(
                        "handshake_timeout", f"no authenticated hello within {self.config.handshake_timeout:g} s of "
                        "connecting; closing. A host sends hello at once after it connects"))
                self._log_suppressed()
        finally:
            for p in list(pending.values()):
                self._drop(p, sel, pending, "rig-stopped")
            sel.close()

    def _accept_some(self, srv, sel, pending) -> bool:
        cfg = self.config
        for _ in range(64):
            try:
                conn, addr = srv.accept()
            except (BlockingIOError, InterruptedError):
                return True
            except OSError as exc:
                if exc.errno in (errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM):
                    # out of descriptors: make room by dropping the oldest connection without a hello
                    if pending:
                        self._drop(next(iter(pending.values())), sel, pending, "evicted (out of descriptors)")
                    else:
                        time.sleep(0.01)
                    return True
                return not self._stopping.is_set() and exc.errno in (errno.ECONNABORTED, errno.EPROTO)
            if len(pending) >= cfg.max_pending:
                self._drop(next(iter(pending.values())), sel, pending, "evicted (too many connections without hello)")
            try:
                conn.setblocking(False)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                conn.close()
                continue
            peer = f"tcp:{addr[0]}:{addr[1]}"
            p = _Pending(conn, SocketLink(conn, peer), Session(self._next_id(), peer),
                         time.monotonic() + cfg.handshake_timeout)
            pending[conn.fileno()] = p
            sel.register(conn, selectors.EVENT_READ, p)
        return True

    def _send_nowait(self, sock, data: bytes) -> bool:
        try:
            return sock.send(data) == len(data)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return False

    def _drop(self, p: _Pending, sel, pending, why: str, notice: bytes | None = None) -> None:
        pending.pop(p.sock.fileno(), None)
        try:
            sel.unregister(p.sock)
        except (KeyError, ValueError, OSError):
            pass
        if notice is not None:
            self._send_nowait(p.sock, notice)
        try:
            p.sock.close()
        except OSError:
            pass
        s = p.sess
        if self._budget.take():
            self.log.record_nowait(
                "event", event="unauth-close", conn=s.id, peer=s.peer, why=why, bytes=p.bytes, lines=s.lines,
                unauth_logged=s.bad_logged, first=p.first.decode("ascii", "backslashreplace"))

    def _read_pending(self, p: _Pending, sel, pending) -> None:
        cfg = self.config
        try:
            data = p.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(p, sel, pending, "reset")
            return
        if not data:
            self._drop(p, sel, pending, "closed by the peer")
            return
        if not p.first:
            p.first = data[:64]
        p.bytes += len(data)
        link = p.link
        link._pending.extend(link._lines.feed(data))
        while link._pending:
            line = link._pending.pop(0)
            if not self._pre_auth_line(p, line, sel, pending):
                return  # promoted to a session, or dropped
        if p.bytes > cfg.pre_auth_bytes:
            self._drop(p, sel, pending, "too much input before hello", self._error(
                "malformed", f"more than {cfg.pre_auth_bytes} bytes without an authenticated hello; closing"))

    def _pre_auth_line(self, p: _Pending, line, sel, pending) -> bool:
        """Handle one line of a connection without a session; False once it is no longer pending."""
        cfg = self.config
        body = None
        if line is not TOO_LONG:
            try:
                body, _ = decode_frame(self._key, REQUEST_PREFIX, line)
            except ProtocolError:
                body = None
        if isinstance(body, dict) and body.get("op") == "hello":
            if not self._slots.acquire(blocking=False):
                reply = self._error("busy", f"the rig already serves {cfg.max_connections} connections (authenticated "
                                    "sessions); close one and retry", body)
                p.sess.lines += 1
                self._log_bounded(p.sess, line, reply, time.time())
                self._drop(p, sel, pending, "busy", reply)
                return False
            reply = self.handle_line(p.sess, line)
            if p.sess.nonce is not None:
                self._promote(p, sel, pending, reply)
                return False
            self._slots.release()
        else:
            reply = self.handle_line(p.sess, line)
        if not self._send_nowait(p.sock, reply):
            self._drop(p, sel, pending, "does not read its replies")
            return False
        if p.sess.lines >= cfg.pre_auth_lines:
            self._drop(p, sel, pending, "too many lines before hello", self._error(
                "malformed", f"{cfg.pre_auth_lines} lines without an authenticated hello; closing"))
            return False
        return True

    def _promote(self, p: _Pending, sel, pending, reply: bytes) -> None:
        pending.pop(p.sock.fileno(), None)
        try:
            sel.unregister(p.sock)
        except (KeyError, ValueError, OSError):
            pass
        self.log.record("event", event="connect", conn=p.sess.id, peer=p.sess.peer)
        t = threading.Thread(target=self._serve_session, args=(p.link, p.sess, reply), name="rig-conn", daemon=True)
        t.start()
        self._threads = [x for x in self._threads if x.is_alive()] + [t]

    def _serve_session(self, link, sess, first_reply):
        try:
            link.sock.setblocking(True)
            try:
                link.send(first_reply)
            except (OSError, ValueError):
                link.close()
                self.end_session(sess, "reset")
                return
            self._serve_link(link, sess, idle=self.config.idle_timeout)
        finally:
            self._slots.release()

    def serve_serial(self, port, baud: int = 115200) -> None:
        """Serve one pyserial port (an open port object, a device path or any pyserial URL)."""
        self.start()
        if isinstance(port, str):
            import serial

            port = (serial.serial_for_url(port, baudrate=baud, timeout=0.2) if "://" in port
                    else serial.Serial(port, baudrate=baud, timeout=0.2))
        name = getattr(port, "portstr", None) or getattr(port, "name", None) or "serial"
        self.log.record("event", event="listen", transport=f"serial:{name}")
        sess = self.new_session(f"serial:{name}")
        t = threading.Thread(target=self._serve_link, args=(SerialLink(port, name), sess),
                             kwargs={"idle": None}, name="rig-serial", daemon=True)
        t.start()
        self._threads.append(t)

    def _serve_link(self, link, sess, idle=None):
        why = "rig-stopped"
        try:
            while not self._stopping.is_set():
                try:
                    line = link.readline(time.monotonic() + 0.2)
                except TimeoutError:
                    if idle is not None and time.monotonic() - sess.last_auth > idle:
                        why = "idle"
                        self.log.record("event", event="idle-close", conn=sess.id)
                        return
                    self._log_suppressed()
                    continue
                except (OSError, ValueError):
                    why = "closed"
                    return
                reply = self.handle_line(sess, line)
                try:
                    link.send(reply)
                except (OSError, ValueError):
                    why = "reset"
                    return
                if idle is not None and time.monotonic() - sess.last_auth > idle:
                    why = "idle"  # a stream of garbage never renews the idle timer
                    self.log.record("event", event="idle-close", conn=sess.id)
                    return
        finally:
            link.close()
            self.end_session(sess, why)

