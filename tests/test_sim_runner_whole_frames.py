"""A host that reads too slowly loses whole frames, never parts of one (as over USB CDC).

The emulator's pty link, its queue link and the MicroPython board's direct pty writer all
go through ``firmware_py.boards._whole_frames``: a frame the sink took only part of is
completed first, and frames there is no room for are dropped whole and counted. The host
then sees sequence gaps (exactly as many frames as were dropped) and no CRC errors.
"""
import os
import random
import select
import shutil

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.boards._whole_frames import MIN_CAPACITY, WholeFrameWriter, frame_end
from protocol import wire
from sim_hil.host_serial import PtyLink, QueueLink
from sim_hil.runner import Emulator

HAVE_MP = shutil.which("micropython") is not None


def _frames(n, seed=1):
    """n frames with consecutive seqs 0..n-1, of varied lengths (some bytes stuffed)."""
    rnd = random.Random(seed)
    out = []
    for i in range(n):
        if i % 4 == 1:
            out.append(wire.encode("PING", i, nonce=rnd.getrandbits(32)))
        else:
            out.append(wire.encode("TORQUE_COMMAND", i,
                                   tau=[rnd.uniform(-2, 2) for _ in range(12)]))
    return out


def _seq_gaps(msgs):
    """Frames missing between consecutive seqs (16-bit wrap), as a host counts them."""
    gaps = 0
    for a, b in zip(msgs, msgs[1:]):
        gaps += ((b.seq - a.seq) & 0xFFFF) - 1
    return gaps


def _drain(fd):
    data = b""
    while select.select([fd], [], [], 0)[0]:
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        data += chunk
    return data


class _Sink:
    """A sink that takes at most the next of ``budgets`` bytes per call (0 = full)."""

    def __init__(self, budgets):
        self.budgets = list(budgets)
        self.out = bytearray()
        self.calls = 0

    def __call__(self, mv):
        k = self.budgets[self.calls % len(self.budgets)] if self.budgets else len(mv)
        self.calls += 1
        k = min(k, len(mv))
        self.out += mv[:k]
        return k


def test_frame_end_finds_each_frame():
    a, b = wire.encode("PING", 1, nonce=0x7E7D7E7D), wire.encode("PING", 2, nonce=5)
    data = a + b
    assert frame_end(data, 0) == len(a)
    assert frame_end(data, len(a)) == len(data)
    assert frame_end(b"xyz" + a, 0) == 3          # stray bytes up to the next flag
    assert frame_end(b"\x7e\x01\x02", 0) == 3     # an unterminated frame: to the end


@settings(max_examples=150, deadline=None)
@given(budgets=st.lists(st.integers(0, 300), min_size=1, max_size=40),
       capacity=st.integers(0, 6000), n=st.integers(1, 120), batch=st.integers(1, 5),
       seed=st.integers(0, 1000))
def test_writer_never_cuts_a_frame_and_counts_every_drop(budgets, capacity, n, batch, seed):
    frames = _frames(n, seed)
    sink = _Sink(budgets)
    writer = WholeFrameWriter(sink, capacity)
    assert writer.capacity == max(capacity, MIN_CAPACITY)
    for i in range(0, n, batch):                  # one or several frames per write
        writer.write(b"".join(frames[i:i + batch]))
    sink.budgets = []                             # then the reader catches up
    assert writer.flush() == 0 and writer.pending == 0
    dec = wire.Decoder()
    msgs = dec.feed(bytes(sink.out))
    assert dec.stats["crc_errors"] == 0 and dec.stats["malformed"] == 0, dec.stats
    assert dec.stats["frames"] == len(msgs)
    seqs = [m.seq for m in msgs]
    assert seqs == sorted(seqs)
    # every frame arrived whole or was counted as dropped; the drops are the seq gaps
    assert len(msgs) + writer.frames_dropped == n
    missing = n - len(set(seqs))
    assert missing == writer.frames_dropped
    assert writer.bytes_dropped == sum(len(f) for f in frames) - len(sink.out)
    if msgs:
        assert _seq_gaps(msgs) + msgs[0].seq + (n - 1 - msgs[-1].seq) == writer.frames_dropped


def test_pty_link_drops_whole_frames_when_nobody_reads():
    link = PtyLink(pending_limit=4096)
    reader = os.open(link.path, os.O_RDWR | os.O_NOCTTY)
    try:
        frames = _frames(3000)
        for f in frames:                           # nobody reads: the pty fills up
            link.firmware.write(f)
        st = link.stats()
        assert st["frames_to_host_dropped"] > 0
        data = _drain(reader)
        link.firmware.read()                       # lets the link finish a begun frame
        data += _drain(reader)
        dec = wire.Decoder()
        msgs = dec.feed(data)
        assert dec.stats["crc_errors"] == 0 and dec.stats["malformed"] == 0, dec.stats
        assert len(msgs) + st["frames_to_host_dropped"] == len(frames)
        assert _seq_gaps(msgs) + len(frames) - 1 - msgs[-1].seq == st["frames_to_host_dropped"]
        assert st["bytes_to_host_dropped"] == sum(len(f) for f in frames) - len(data)
        # the reader is back: nothing more is dropped
        for i in range(3000, 3010):
            link.firmware.write(wire.encode("PING", i, nonce=i))
            assert [m.seq for m in wire.Decoder().feed(_drain(reader))] == [i]
        assert link.stats()["frames_to_host_dropped"] == st["frames_to_host_dropped"]
    finally:
        os.close(reader)
        link.close()


def test_queue_link_drops_whole_frames_beyond_its_limit():
    frames = _frames(200)
    link = QueueLink(host_buffer_limit=2000)
    for f in frames:
        link.firmware.write(f)
    st = link.stats()
    data = link.host.read_available()
    assert len(data) <= 2000
    dec = wire.Decoder()
    msgs = dec.feed(data)
    assert dec.stats["crc_errors"] == 0 and dec.stats["malformed"] == 0
    assert len(msgs) + st["frames_to_host_dropped"] == len(frames)
    assert st["bytes_to_host_dropped"] == sum(len(f) for f in frames) - len(data)


def _slow_reader_run(firmware, mp_options=None):
    """Lockstep emulator on the pty link; the client reads nothing for 2 s of firmware
    output, then everything. Returns (decoder stats, messages, emulator stats)."""
    with Emulator(firmware=firmware, link="pty", seed=3, mp_options=mp_options) as emu:
        client = os.open(emu.serial_path, os.O_RDWR | os.O_NOCTTY)
        try:
            emu.run_for(0.05)
            data = _drain(client)                  # a reading client
            emu.run_for(2.0)                       # ... that stops reading
            emu.run_for(0.001)
            data += _drain(client)                 # ... and reads again
            for _ in range(20):                    # reading along, tick by tick
                emu.run_for(0.001)
                data += _drain(client)
            stats = emu.stats()
            dropped = emu.frames_to_host_dropped
        finally:
            os.close(client)
    dec = wire.Decoder()
    msgs = dec.feed(data)
    return dec.stats, msgs, stats, dropped


def test_emulator_client_that_stops_reading_sees_gaps_not_crc_errors():
    dec_stats, msgs, stats, dropped = _slow_reader_run("cpython")
    assert dropped > 0 and stats["link"]["frames_to_host_dropped"] == dropped
    assert dec_stats["crc_errors"] == 0 and dec_stats["malformed"] == 0, dec_stats
    assert _seq_gaps(msgs) == dropped
    assert stats["link"]["bytes_to_host"] - stats["link"]["bytes_to_host_dropped"] == \
        dec_stats["bytes"]


@pytest.mark.skipif(not HAVE_MP, reason="micropython not installed")
@pytest.mark.parametrize("direct", [False, True])
def test_micropython_firmware_client_that_stops_reading(direct):
    dec_stats, msgs, stats, dropped = _slow_reader_run(
        "micropython", {"direct_pty": True} if direct else None)
    assert dropped > 0
    assert dec_stats["crc_errors"] == 0 and dec_stats["malformed"] == 0, dec_stats
    assert _seq_gaps(msgs) == dropped
    assert stats["link"]["frames_to_host_dropped"] == dropped
