"""The plant's per-frame bit accounting (frame lengths of feedback and command frames, in
the kernel and on the general path) equals the bit-by-bit reference from the CAN 2.0 text
on every frame that crossed the buses, with set-points changing every millisecond."""
import random
import struct

from sim_hil.plant import Plant

from _can_reference import reference_length


def test_bus_bits_equal_the_reference_over_every_frame():
    plant = Plant(scene="flat", seed=5, can="direct", initial="standing")
    rng = random.Random(11)
    want_bits = [0, 0]
    want_frames = [0, 0]
    try:
        for ms in range(400):
            for b, bus in enumerate(plant.firmware_buses):
                for cmd_id in (0x200, 0x1FF):
                    # random set-points (a few repeats, so memo hits are covered too)
                    ma = [rng.choice((0, 250, -250, rng.randint(-3000, 3000)))
                          for _ in range(4)]
                    data = struct.pack(">hhhh", *ma)
                    assert bus.send(cmd_id, data)
                    want_bits[b] += reference_length(cmd_id, bytes(data))
                    want_frames[b] += 1
            plant.step()
            for b, bus in enumerate(plant.firmware_buses):
                while True:
                    f = bus.recv()
                    if f is None:
                        break
                    want_bits[b] += reference_length(f[0], bytes(f[1]))
                    want_frames[b] += 1
        stats = plant.can_stats()
        for b in range(2):
            s = stats[b]
            assert s["dropped_frames"] == 0 and s["overwritten_frames"] == 0, s
            assert s["pending_frames"] == 0, s
            assert s["frames"] == want_frames[b], (s, want_frames[b])
            assert s["bits"] == want_bits[b], (s["bits"], want_bits[b])
    finally:
        plant.close()
