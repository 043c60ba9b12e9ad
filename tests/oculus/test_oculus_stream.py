"""Stream parser: any chunking, garbage, dummy/unknown messages, fuzzed input never raises."""

from __future__ import annotations

import struct
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.codec import Header, SimplePing
from oaworkstation.sensors.oculus.stream import StreamParser


@pytest.fixture(scope="module")
def three(shared_data):
    return (shared_data / "oculus" / "three_pings_8bit.raw").read_bytes()


def _ids(msgs):
    return [SimplePing.decode(m.data).ping_id for m in msgs if m.header.msg_id == 0x23]


def _chunks(data: bytes, sizes):
    i, k = 0, 0
    while i < len(data):
        n = sizes[k % len(sizes)]
        yield data[i:i + n]
        i += n
        k += 1


@pytest.mark.parametrize("sizes", [[1], [7, 1, 3000], [16], [200_000], [10_000_000]])
def test_any_chunking_gives_the_same_messages(three, sizes):
    data = three if sizes != [1] else three[:182_016 * 1 + 5000]
    p = StreamParser()
    msgs = list(p.feed_all(_chunks(data, sizes)))
    expect = [415323, 415324, 415325][:len(msgs)]
    assert _ids(msgs) == expect and len(msgs) == (1 if sizes == [1] else 3)
    assert p.stats.malformed == 0 and p.stats.garbage_bytes == 0
    assert msgs[0].data == three[:182_016]


def test_skips_dummy_unknown_and_garbage(three):
    dummy = Header(codec.MSG_DUMMY, 0, 0, 7892).encode()
    unknown = Header(0x42, 0, 8, 7892).encode() + b"12345678"
    garbage = b"\x00SO\x01garbage" + b"SO" + struct.pack("<HHHHIH", 1, 0, 0x23, 0, 0xFFFFFFF0, 0) + b"junk"
    stream = dummy + three[:182_016] + garbage + unknown + dummy + three[182_016:] + b"SO"
    p = StreamParser()
    msgs = list(p.feed_all(_chunks(stream, [4096])))
    assert _ids(msgs) == [415323, 415324, 415325]
    assert p.stats.dummy == 2 and p.stats.unknown == 1
    assert p.stats.garbage_bytes > 0 and p.stats.malformed >= 1
    assert p.pending_bytes <= 2


def test_huge_declared_payload_does_not_allocate():
    evil = b"SO" + struct.pack("<HHHHIH", 0, 0, 0x23, 2, 0xFFFFFFFF, 0) + bytes(300)
    tracemalloc.start()
    p = StreamParser()
    for _ in range(50):
        p.feed(evil)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 5_000_000
    assert p.pending_bytes < 1000 and p.stats.malformed >= 50


def test_lying_ping_header_resyncs_to_the_next_message(three):
    # a plausible ping header whose body is inconsistent: the real pings behind it must survive
    fake = bytearray(three[:202])
    fake[8:10] = b"\x02\x00"  # claims v2, so the v1 body reads as a nonsense v2 structure
    p = StreamParser()
    msgs = list(p.feed_all(_chunks(bytes(fake) + three, [65536])))
    assert _ids(msgs) == [415323, 415324, 415325]


def test_corrupted_image_bytes_still_decode(three):
    """Zeroed image bytes are not a framing error: the ping decodes with exactly those samples changed."""
    data = bytearray(three)
    data[5000:5100] = bytes(100)
    msgs = StreamParser().feed(bytes(data))
    clean = StreamParser().feed(three)
    assert _ids(msgs) == _ids(clean) == [415323, 415324, 415325]
    hit, clean_first = SimplePing.decode(msgs[0].data), SimplePing.decode(clean[0].data)
    assert (hit.n_ranges, hit.n_beams, hit.range_resolution_m) == (clean_first.n_ranges, clean_first.n_beams,
                                                                  clean_first.range_resolution_m)
    np.testing.assert_array_equal(hit.bearings_deg, clean_first.bearings_deg)
    a, b = np.frombuffer(hit.sample_bytes(), np.uint8), np.frombuffer(clean_first.sample_bytes(), np.uint8)
    changed = np.flatnonzero(a != b)
    offset = hit.image_offset  # where the samples start in the message
    assert changed.size > 0 and changed.min() >= 5000 - offset and changed.max() < 5100 - offset
    assert not a[5000 - offset:5100 - offset].any()
    for m, c in zip(msgs[1:], clean[1:]):  # the other pings are untouched
        assert m.data == c.data


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=3000), st.lists(st.integers(1, 700), min_size=1, max_size=5))
def test_fuzz_random_bytes_never_raise(blob, sizes):
    p = StreamParser()
    for m in p.feed_all(_chunks(b"SO" + blob, sizes)):
        m.decode()
    assert p.pending_bytes <= len(blob) + 2


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                  HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.integers(0, 182_015), st.integers(0, 255)), min_size=1, max_size=30),
       st.integers(1, 100_000), st.integers(0, 3))
def test_fuzz_mutated_real_capture(one_ping, mutations, chunk, cut):
    data = bytearray(one_ping * 2)
    for pos, val in mutations:
        data[pos] = val
    data = bytes(data)[: len(data) - cut * 1000]
    p = StreamParser()
    count = 0
    for m in p.feed_all(_chunks(data, [chunk])):
        obj = m.decode()
        if isinstance(obj, SimplePing):
            assert obj.image.shape == (obj.n_ranges, obj.n_beams)
            count += 1
    # only the first copy is mutated: the second, untouched one always survives unless cut
    if not cut:
        assert count >= 1
    assert p.pending_bytes <= len(data)


@pytest.fixture(scope="module")
def one_ping(shared_data):
    return (shared_data / "oculus" / "one_ping_8bit.raw").read_bytes()


def test_synthetic_v2_pings_with_gain_stream():
    rng = np.random.default_rng(1)
    pings = []
    for k in range(5):
        img = rng.integers(0, 65535, size=(50, 512), dtype=np.uint16)
        pings.append(SimplePing.build(img, np.linspace(-65, 65, 512), 0.004, codec.FireMessage(flags=0x4F),
                                      gains=np.full(50, 7 + k), ping_id=k).encode())
    p = StreamParser()
    msgs = list(p.feed_all(_chunks(b"".join(pings), [333])))
    decoded = [m.decode() for m in msgs]
    assert [d.ping_id for d in decoded] == list(range(5))
    assert all(d.has_gain and d.data_bits == 16 for d in decoded)


def test_big_ping_header_alone_commits_nothing(three):
    # a ping header claiming 60 MB, then silence: no buffer is committed before its structure arrives
    hdr = b"SO" + struct.pack("<HHHHIH", 0, 0, 0x23, 2, 60_000_000, 0)
    p = StreamParser()
    tracemalloc.start()
    p.feed(hdr)
    p.feed(bytes(50))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 1_000_000 and p.pending_bytes == 66
    # its "structure" is the start of a real ping, inconsistent with 60 MB: rejected, the pings behind survive
    msgs = p.feed(three)
    assert _ids(msgs) == [415323, 415324, 415325]
