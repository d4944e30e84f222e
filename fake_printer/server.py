"""Serving the simulated firmware on a pseudo-terminal or a TCP socket.

One thread, one poll() loop: it sleeps until the firmware's next event, a byte from the host
or the next stats write, so an idle printer costs no CPU. A pty gives no "opened" event, so
while nobody holds the slave end (the master reports POLLHUP) the loop checks every 50 ms.
"""

from __future__ import annotations

import ctypes
import json
import json.encoder
import os
import select
import socket
import struct
import threading
import time
import tty

from .config import PrinterConfig
from .firmware import Firmware

_IDLE_CHECK_S = 0.05
_STATS_EVERY_S = 1.0
# Lines taken per loop turn before the answers so far go out: the host refills its window
# while the rest are read, instead of the two taking turns (one idle while the other works).
_LINES_PER_TURN = 12
_TX_LIMIT_BYTES = 1 << 20  # a host that never reads loses output, as a UART would
_json_str = json.encoder.encode_basestring_ascii   # what json.dumps uses for a str
_XYZE = ("x", "y", "z", "e")


class FakePrinter:
    """In-process simulated printer: start_pty() or start_tcp(), then stop()."""

    def __init__(self, config: PrinterConfig | None = None, **overrides):
        cfg = config or PrinterConfig()
        for key, value in overrides.items():
            if not hasattr(cfg, key):
                raise TypeError(f"unknown fake printer option {key!r}")
            setattr(cfg, key, value)
        cfg.validate()
        self.config = cfg
        self._lock = threading.RLock()
        # Block-buffered, flushed once per loop turn (see _loop): a write per command would
        # cost more than the command.
        self._log_file = open(cfg.log_path, "a") if cfg.log_path else None
        self.firmware = Firmware(cfg, time.monotonic(), log=self._write_log if cfg.log_path else None)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._stop = False
        self._stats_requested = False
        self._stats_seq = 0
        self._thread: threading.Thread | None = None
        self._link: _Link | None = None
        self.address: str | None = None
        self.tx_bytes = 0
        self.tx_dropped = 0
        self.finished = threading.Event()

    # ---- public API ------------------------------------------------------------------------
    def open_pty(self) -> str:
        self._link = _PtyLink()
        self.address = self._link.path
        return self.address

    def open_tcp(self, port: int = 0) -> str:
        self._link = _TcpLink(port)
        self.address = f"socket://127.0.0.1:{self._link.port}"
        return self.address

    def start_pty(self) -> str:
        path = self.open_pty()
        self._start_thread()
        return path

    def start_tcp(self, port: int = 0) -> str:
        url = self.open_tcp(port)
        self._start_thread()
        return url

    def stop(self, timeout_s: float = 5.0) -> None:
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def request_stop(self) -> None:
        """Safe from a signal handler: sets a flag and wakes the loop."""
        self._stop = True
        self._wake()

    def request_stats(self) -> None:
        """Safe from a signal handler: write the stats file at the next loop turn."""
        self._stats_requested = True
        self._wake()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    @property
    def stats(self) -> dict:
        with self._lock:
            data = self.firmware.stats_dict()
        link = self._link
        data["tx_bytes"] = link.tx_bytes if link is not None else self.tx_bytes
        data["tx_dropped"] = link.tx_dropped if link is not None else self.tx_dropped
        data["address"] = self.address
        data["config"] = {k: v for k, v in vars(self.config).items() if not isinstance(v, dict)}
        return data

    def write_stats(self) -> None:
        path = self.config.stats_path
        if not path:
            return
        self._stats_seq += 1
        data = self.stats
        data["seq"] = self._stats_seq
        tmp = f"{path}.tmp{os.getpid()}"
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True)
        os.replace(tmp, path)

    def serve_forever(self) -> None:
        """Run the loop in the calling thread until stop/disconnect."""
        try:
            self._loop()
        finally:
            self._close()

    # ---- loop ------------------------------------------------------------------------------
    def _start_thread(self) -> None:
        self._thread = threading.Thread(target=self.serve_forever, name="fake_printer", daemon=True)
        self._thread.start()

    def _write_log(self, entry: dict) -> None:
        if self._log_file is not None:
            self._log_file.write(_log_line(entry))

    def _loop(self) -> None:
        link, fw = self._link, self.firmware
        poller = select.poll()
        poller.register(self._wake_r, select.POLLIN)
        next_stats = time.monotonic()
        while not self._stop:
            now = time.monotonic()
            with self._lock:
                self._service_link(link, now)
                fw.advance(now, max_lines=_LINES_PER_TURN)
                if self._log_file is not None:
                    self._log_file.flush()   # before the oks: a reader who has an ok finds its line
                link.queue_output(fw.take_output())
                link.flush()
                if fw.want_disconnect:
                    fw.want_disconnect = False
                    if not link.drop_client():
                        return  # a pty cannot be reopened: the printer is gone
                    fw.disconnect()
            if now >= next_stats or self._stats_requested:
                self._stats_requested = False
                self.write_stats()
                next_stats = now + _STATS_EVERY_S
            self._sleep(poller, link, min(fw.next_wakeup(now), next_stats) - time.monotonic())

    def _service_link(self, link, now: float) -> None:
        event = link.check_connection()
        if event == "connected":
            self.firmware.connect(now)
        elif event == "disconnected":
            self.firmware.disconnect()
        data = link.read()
        if data:
            self.firmware.receive(data, now)

    def _sleep(self, poller, link, timeout_s: float) -> None:
        fds = link.poll_fds()
        if not link.connected():
            timeout_s = min(timeout_s, _IDLE_CHECK_S)
        # select(), not poll(): poll counts whole milliseconds, and at 250000 baud a line
        # arrives every ~1.7 ms; rounding each wait up would delay every answer (and, as the
        # wire clocks bytes in from when they are read, leave the line idle).
        readers = [self._wake_r] + [fd for fd, mask in fds if mask & select.POLLIN]
        writers = [fd for fd, mask in fds if mask & select.POLLOUT]
        try:
            select.select(readers, writers, [], max(0.0, timeout_s) if timeout_s < 1e6 else None)
        except (OSError, ValueError):
            pass
        try:
            while os.read(self._wake_r, 4096):
                pass
        except BlockingIOError:
            pass

    def _close(self) -> None:
        if self._link is not None:
            self.tx_bytes, self.tx_dropped = self._link.tx_bytes, self._link.tx_dropped
            self._link.close()
        self.write_stats()
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None
        for fd in (self._wake_r, self._wake_w):
            os.close(fd)
        self._wake_r = self._wake_w = -1
        self.finished.set()


def _log_line(entry: dict) -> str:
    """``json.dumps(entry) + "\\n"`` for the executed-command record, written out by hand (a
    line per command: json.dumps was most of the printer's time per line). Anything not of
    the usual shape goes through json.dumps; tests/test_fake_printer.py checks both agree."""
    n, cmd, pos, t = entry.get("n"), entry.get("cmd"), entry.get("pos"), entry.get("t")
    if len(entry) == 4 and type(pos) is dict and len(pos) == 4 and tuple(pos) == _XYZE:
        x, y, z, e = pos["x"], pos["y"], pos["z"], pos["e"]
        if (type(x) is float and type(y) is float and type(z) is float and type(e) is float
                and type(t) is float and (n is None or type(n) is int) and type(cmd) is str
                and x - x + y - y + z - z + e - e + t - t == 0.0):   # all finite (inf - inf is nan)
            return (f'{{"n": {"null" if n is None else n}, "cmd": {_json_str(cmd)}, "pos": {{"x": {x!r}, '
                    f'"y": {y!r}, "z": {z!r}, "e": {e!r}}}, "t": {t!r}}}\n')
    return json.dumps(entry) + "\n"


class _Link:
    """Bytes to and from one host. Subclasses say how a host connects."""

    def __init__(self):
        self.fd: int | None = None
        self._tx = bytearray()
        self.tx_bytes = 0
        self.tx_dropped = 0

    def connected(self) -> bool:
        return self.fd is not None

    def poll_fds(self) -> list[tuple[int, int]]:
        if self.fd is None:
            return []
        mask = select.POLLIN | (select.POLLOUT if self._tx else 0)
        return [(self.fd, mask)]

    def queue_output(self, data: bytes) -> None:
        if not data or self.fd is None:
            return
        self._tx += data
        if len(self._tx) > _TX_LIMIT_BYTES:
            excess = len(self._tx) - _TX_LIMIT_BYTES
            del self._tx[:excess]
            self.tx_dropped += excess

    def flush(self) -> None:
        while self._tx and self.fd is not None:
            try:
                sent = os.write(self.fd, self._tx)
            except BlockingIOError:
                return
            except OSError:
                self._lost()
                return
            self.tx_bytes += sent
            del self._tx[:sent]

    def read(self) -> bytes:
        if self.fd is None:
            return b""
        chunks = []
        for _ in range(16):  # bounded, so a host that never pauses cannot starve the firmware
            try:
                data = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            except OSError:
                self._lost()
                break
            if not data:
                self._lost()
                break
            chunks.append(data)
        return b"".join(chunks)

    def _lost(self) -> None:
        """The host went away (EIO on a pty master, EOF on a socket)."""
        self._tx.clear()
        self._pending_event = "disconnected"


class _PtyLink(_Link):
    """A pty has no "opened" event of its own: inotify on the slave path reports each open
    (so a quick close-and-reopen still reboots the board, as DTR would); without inotify the
    master's POLLHUP is checked every 50 ms while nobody holds the slave."""

    def __init__(self):
        super().__init__()
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        # Closing our slave end makes the master report POLLHUP until a host opens the path.
        os.close(slave)
        os.set_blocking(self.master, False)
        self._pending_event = None
        self._inotify = _open_inotify(self.path)

    def poll_fds(self) -> list[tuple[int, int]]:
        fds = super().poll_fds()
        if self._inotify is not None:
            fds.append((self._inotify, select.POLLIN))
        return fds

    def connected(self) -> bool:
        return self.fd is not None or self._inotify is not None

    def check_connection(self) -> str | None:
        event, self._pending_event = self._pending_event, None
        if event == "disconnected":
            self.fd = None
        if self.master is None:
            return event
        if self._inotify is not None:
            if _inotify_opens(self._inotify):
                self.fd = self.master
                return "connected"
            return event
        if self.fd is None and not _hung_up(self.master):
            self.fd = self.master
            return "connected"
        return event

    def drop_client(self) -> bool:
        self.close()
        return False

    def close(self) -> None:
        if self._inotify is not None:
            os.close(self._inotify)
            self._inotify = None
        if self.master is not None:
            os.close(self.master)
            self.master = None
            self.fd = None


_IN_OPEN = 0x20


def _open_inotify(path: str) -> int | None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        if fd < 0:
            return None
        if libc.inotify_add_watch(fd, path.encode(), _IN_OPEN) < 0:
            os.close(fd)
            return None
        return fd
    except (OSError, AttributeError):
        return None


def _inotify_opens(fd: int) -> int:
    opens = 0
    while True:
        try:
            data = os.read(fd, 4096)
        except BlockingIOError:
            return opens
        offset = 0
        while offset + 16 <= len(data):
            _wd, mask, _cookie, name_len = struct.unpack_from("iIII", data, offset)
            opens += bool(mask & _IN_OPEN)
            offset += 16 + name_len


def _hung_up(fd: int) -> bool:
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    revents = poller.poll(0)
    return bool(revents and revents[0][1] & select.POLLHUP)


class _TcpLink(_Link):
    def __init__(self, port: int):
        super().__init__()
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", port))
        self.server.listen(1)
        self.server.setblocking(False)
        self.port = self.server.getsockname()[1]
        self.client: socket.socket | None = None
        self._pending_event = None

    def poll_fds(self) -> list[tuple[int, int]]:
        if self.client is None:
            return [(self.server.fileno(), select.POLLIN)]
        return super().poll_fds()

    def connected(self) -> bool:
        return True  # accept() wakes the loop; no periodic check needed

    def check_connection(self) -> str | None:
        event, self._pending_event = self._pending_event, None
        if event == "disconnected":
            self.drop_client()
            return event
        if self.client is None:
            try:
                self.client, _addr = self.server.accept()
            except (BlockingIOError, InterruptedError):
                return None
            self.client.setblocking(False)
            self.client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.fd = self.client.fileno()
            return "connected"
        return None

    def drop_client(self) -> bool:
        if self.client is not None:
            self.client.close()
        self.client = None
        self.fd = None
        self._tx.clear()
        return True

    def close(self) -> None:
        self.drop_client()
        self.server.close()
