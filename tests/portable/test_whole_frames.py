"""WholeFrameWriter (firmware_py.boards._whole_frames) under CPython and MicroPython: a sink
that takes only part of a write never receives a cut frame; frames with no room are
dropped whole and counted (what a USB CDC endpoint does when the host stops reading)."""
from firmware_py.boards._whole_frames import MIN_CAPACITY, WholeFrameWriter, frame_end
from protocol import wire


class Sink:
    """Takes at most ``budget`` bytes per call (None: everything)."""

    def __init__(self, budget):
        self.budget = budget
        self.out = bytearray()

    def __call__(self, data):
        k = len(data) if self.budget is None else min(self.budget, len(data))
        self.out.extend(bytes(data[:k]))
        return k


FIRST_SEQ = 0x17F      # 200 seqs from here have no 0x7D/0x7E byte (never stuffed)


def frames(n, first_seq=FIRST_SEQ):
    """n PING frames with consecutive seqs, all of one length (no byte stuffed: the nonce
    of each is the first that gives a frame of the unstuffed length)."""
    out = []
    for i in range(n):
        nonce = 0
        while True:
            f = wire.encode("PING", first_seq + i, nonce=nonce)
            if 0x7D not in f and f.count(b"\x7e") == 2:
                break
            nonce += 1
        out.append(f)
    return out


def decoded(data):
    dec = wire.Decoder()
    msgs = dec.feed(bytes(data))
    assert dec.stats["crc_errors"] == 0, dec.stats
    assert dec.stats["malformed"] == 0, dec.stats
    return [m.seq for m in msgs]


def test_frame_end():
    a = frames(1)[0]
    assert frame_end(a + a, 0) == len(a)
    assert frame_end(a + a, len(a)) == 2 * len(a)
    assert frame_end(b"ab" + a, 0) == 2


def test_everything_passes_when_the_sink_takes_it():
    sink = Sink(None)
    w = WholeFrameWriter(sink, 0)
    assert w.capacity == MIN_CAPACITY
    fs = frames(5)
    for f in fs:
        assert w.write(f) == 0
    assert bytes(sink.out) == b"".join(fs)
    assert w.frames_dropped == 0 and w.pending == 0


def test_a_begun_frame_is_finished_and_the_rest_dropped_whole():
    fs = frames(200)
    size = len(fs[0])
    assert all(len(f) == size for f in fs)
    sink = Sink(size // 2)                # the pty takes half a frame, then nothing
    w = WholeFrameWriter(sink, MIN_CAPACITY)
    w.write(fs[0])
    assert w.pending == size - size // 2  # the cut frame's rest waits
    sink.budget = 0
    dropped = 0
    for f in fs[1:]:                      # a memoryview, as the core writes its buffer
        dropped += w.write(memoryview(bytearray(f)))
    kept = (MIN_CAPACITY - (size - size // 2)) // size
    assert 0 < kept < 199
    assert dropped == 199 - kept and w.frames_dropped == dropped
    assert w.bytes_dropped == dropped * size
    sink.budget = None                    # the host reads again
    assert w.flush() == 0
    seqs = decoded(sink.out)
    assert seqs == list(range(FIRST_SEQ, FIRST_SEQ + kept + 1))
    w.write(frames(1, 600)[0])
    assert decoded(sink.out)[-1] == 600


def test_several_frames_in_one_write_cut_in_the_second():
    fs = frames(3)
    sink = Sink(len(fs[0]) + 3)
    w = WholeFrameWriter(sink, MIN_CAPACITY)
    w.write(b"".join(fs))
    assert w.pending == len(fs[1]) + len(fs[2]) - 3
    sink.budget = None
    w.flush()
    assert decoded(sink.out) == [FIRST_SEQ, FIRST_SEQ + 1, FIRST_SEQ + 2]
    assert w.frames_dropped == 0
