"""The send window alone: no thread, no port, no clock -- replies fed by hand, bytes checked."""

from __future__ import annotations

import random

import pytest

from fourdmesh.printer import protocol
from fourdmesh.printer.window import Outgoing, SendWindow, WindowError


def job(text: str) -> Outgoing:
    return Outgoing("job", text, payload=text)


def fill(win: SendWindow, lines: list[Outgoing], t: float = 0.0) -> list[bytes]:
    """Offer lines in order until one does not fit; the writes."""
    out = []
    while lines:
        data = win.offer(lines[0], t)
        if data is None:
            break
        out.append(data)
        lines.pop(0)
    return out


def test_every_unacknowledged_byte_counts_and_room_is_kept_for_a_probe():
    win = SendWindow(rx_limit_bytes=63, max_lines=8)
    lines = [job(f"G1 X{i}") for i in range(10)]
    sent = fill(win, lines)
    assert sent == [protocol.frame(n + 1, f"G1 X{n}") for n in range(len(sent))]
    assert sum(map(len, sent)) == win.inflight_bytes <= 63 - len(b"M105\n")
    nxt = len(sent)
    assert win.inflight_bytes + len(protocol.frame(nxt + 1, f"G1 X{nxt}")) > 63 - len(b"M105\n")
    assert win.offer(Outgoing("probe", "M105"), 0.0) == b"M105\n"   # the reserve
    assert win.inflight_bytes <= 63
    # Nothing more goes out until something is acknowledged -- not even the oldest line is
    # assumed read (a firmware that reads nothing until all has arrived).
    assert fill(win, lines) == []
    assert [i.text for i in win.ok(0.01)] == ["G1 X0"]
    assert fill(win, lines) == [protocol.frame(nxt + 1, f"G1 X{nxt}")]


def test_a_resend_moves_the_pointer_and_the_echoes_are_coalesced_by_counting():
    win = SendWindow(rx_limit_bytes=10_000, max_lines=10)
    fill(win, [job(f"G1 X{i}") for i in range(1, 7)])          # N1..N6 in flight
    assert [i.n for i in win.ok(0.0)] == [1]
    # Line 3 was corrupted: Marlin refuses it, then each of 4, 5, 6 in turn.
    assert win.resend(3, 0.0) is True
    assert win.ok(0.0) == []                                    # the refusal's ok
    assert win.take_resends(0.0) == [protocol.frame(n, f"G1 X{n}") for n in range(3, 7)]
    for _ in range(3):
        assert win.resend(3, 0.0, from_error=True) is False     # "Error:...Last Line: 2"
        assert win.resend(3, 0.0) is False                      # its "Resend: 3"
        assert win.ok(0.0) == []                                # its ok
    assert win.counts.resends == 1 and win.counts.echoes == 3
    assert [i.n for i in win.ok(0.0)] == [2]
    assert [i.n for i in win.ok(0.0)] == [3]                    # the resent line 3 ran
    assert win.take_resends(0.0) == []
    acked = [i.n for _ in range(3) for i in win.ok(0.0)]
    assert acked == [4, 5, 6] and win.idle


def test_a_resend_for_a_line_believed_acknowledged_is_honoured():
    win = SendWindow(rx_limit_bytes=10_000, max_lines=10)
    fill(win, [job(f"G1 X{i}") for i in range(1, 5)])
    for _ in range(4):
        win.ok(0.0)
    assert win.idle
    assert win.resend(2, 0.0) is True                           # the printer's word wins
    win.ok(0.0)
    assert win.take_resends(0.0) == [protocol.frame(n, f"G1 X{n}") for n in (2, 3, 4)]


def test_lines_outside_the_history_are_a_clear_error():
    win = SendWindow(rx_limit_bytes=10_000, max_lines=10, history_lines=2)
    fill(win, [job(f"G1 X{i}") for i in range(1, 6)])
    with pytest.raises(WindowError, match="only lines 4..5 are kept"):
        win.resend(2, 0.0)
    with pytest.raises(WindowError, match="lines 1..5 were sent"):
        win.resend(9, 0.0)


def test_the_answer_of_a_probe_acknowledges_everything_before_it():
    win = SendWindow(rx_limit_bytes=10_000, max_lines=10)
    fill(win, [job(f"G1 X{i}") for i in range(1, 5)])
    win.offer(Outgoing("probe", "M105"), 0.0)
    fill(win, [job("G1 X9")])
    # Every ok of lines 1..4 was lost; the probe's "ok T:" comes.
    acked = win.ok(0.5, temperatures=True)
    assert [i.text for i in acked] == ["G1 X1", "G1 X2", "G1 X3", "G1 X4", "M105"]
    assert [i.text for i in win.live()] == ["G1 X9"]
    assert win.ok(0.6, temperatures=True) == []                 # a late answer acknowledges nothing


def test_a_stall_is_judged_from_the_ok_gaps():
    win = SendWindow(rx_limit_bytes=10_000, max_lines=100, max_stall_s=5.0)
    t = 0.0
    fill(win, [job(f"G1 X{i}") for i in range(1, 40)], t)
    for _ in range(30):
        t += 0.002
        win.ok(t)
    assert not win.stalled(t + 0.03)
    assert win.stalled(t + 0.05)                                # a lost ok costs ~0.04 s, not 5 s
    slow = SendWindow(rx_limit_bytes=10_000, max_lines=100, max_stall_s=5.0)
    fill(slow, [job(f"G1 X{i}") for i in range(1, 40)], 0.0)
    t = 0.0
    for _ in range(10):
        t += 0.5                                                # long moves: oks every 0.5 s
        slow.ok(t)
    assert not slow.stalled(t + 1.0) and slow.stalled(t + 5.1)


def test_numbering_everything_frames_host_commands_and_m110_resets_the_count():
    win = SendWindow(rx_limit_bytes=10_000, max_lines=10, number_all=True, next_n=2)
    assert win.offer(Outgoing("host", "M155 S2"), 0.0) == protocol.frame(2, "M155 S2")
    assert win.offer(Outgoing("host", "M110 N40"), 0.0) == protocol.frame(40, "M110 N40")
    assert win.offer(job("G1 X1"), 0.0) == protocol.frame(41, "G1 X1")
    plain = SendWindow(rx_limit_bytes=10_000, max_lines=10, next_n=7)
    assert plain.offer(Outgoing("host", "M155 S2"), 0.0) == b"M155 S2\n"
    assert plain.offer(job("G1 X1"), 0.0) == protocol.frame(7, "G1 X1")


class MarlinModel:
    """A tiny Marlin line checker over a FIFO wire with a flushing RX buffer: enough to drive
    the window through random corruption and lost oks, and to check what ran."""

    def __init__(self, rng: random.Random, corrupt: float, drop_ok: float):
        self.rng, self.corrupt, self.drop_ok = rng, corrupt, drop_ok
        self.last = 0
        self.ran: list[str] = []
        self.replies: list[tuple] = []

    def receive(self, data: bytes) -> None:
        for raw in data.split(b"\n")[:-1]:
            text = raw.decode()
            if not text.startswith("N"):
                self._ok(temps=text == "M105")
                continue
            body, _, cs = text.rpartition("*")
            n = int(body[1:].split()[0])
            if n != self.last + 1:
                if self.last - 1 <= n <= self.last:
                    continue                                    # a duplicate: dropped silently
                self._refuse()
            elif self.rng.random() < self.corrupt or int(cs) != protocol.checksum(body):
                self._refuse()
            else:
                self.last = n
                self.ran.append(body.split(" ", 1)[1])
                self._ok()

    def _refuse(self) -> None:
        self.replies += [("error", self.last), ("resend", self.last + 1), ("ok", False)]

    def _ok(self, temps: bool = False) -> None:
        if temps or self.rng.random() >= self.drop_ok:
            self.replies.append(("ok", temps))


@pytest.mark.parametrize("seed", range(6))
def test_random_faults_never_lose_or_repeat_a_line(seed):
    rng = random.Random(seed)
    printer = MarlinModel(rng, corrupt=0.03, drop_ok=0.03)
    win = SendWindow(rx_limit_bytes=127, max_lines=4)
    lines = [job(f"G1 X{i} Y{rng.randint(0, 200)}") for i in range(1, 601)]
    want = [item.text for item in lines]
    t = 0.0
    for _ in range(20_000):
        t += 0.001
        out = win.take_resends(t)
        if not win.resending:
            out += fill(win, lines, t)
        # The wire delivers a random part of what was written (a FIFO), replies come back.
        printer.receive(b"".join(out))
        while printer.replies:
            kind, value = printer.replies.pop(0)
            if kind == "ok":
                win.ok(t, temperatures=value)
            elif kind == "resend":
                win.resend(value, t)
            else:
                win.resend(value + 1, t, from_error=True)
        if win.stalled(t):
            printer.receive(win.offer(Outgoing("probe", "M105"), t, force=True))
            win.restart_stall_clock(t)
        if not lines and win.idle:
            break
    assert printer.ran == want
