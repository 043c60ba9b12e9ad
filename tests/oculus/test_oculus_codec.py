"""Codec: exact decoding of the real captures, round trips of every structure."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from oaworkstation.sensors.oculus import codec
from oaworkstation.sensors.oculus.codec import FireMessage, Header, SimplePing, StatusMessage
from oaworkstation.sensors.oculus.stream import iter_raw_messages


@pytest.fixture(scope="module")
def three(shared_data):
    return (shared_data / "oculus" / "three_pings_8bit.raw").read_bytes()


@pytest.fixture(scope="module")
def one(shared_data):
    return (shared_data / "oculus" / "one_ping_8bit.raw").read_bytes()


def test_real_capture_every_readme_value(one, three):
    assert len(one) == 182_016 and len(three) == 546_048
    assert three[:len(one)] == one
    msgs = list(iter_raw_messages(three))
    assert len(msgs) == 3
    for k, m in enumerate(msgs):
        h = m.header
        assert (h.oculus_id, h.src_device_id, h.dst_device_id, h.msg_id, h.msg_version) == (0x4F53, 7892, 0, 0x23, 0)
        assert h.payload_size == 182_000
        p = SimplePing.decode(m.data)
        assert p.version == 1 and p.msg_version == 0
        assert p.fire.master_mode == 2 and p.fire.flags == 0x19
        assert p.fire.range == 2.0 and p.fire.gain_percent == 50.0
        assert p.fire.speed_of_sound == pytest.approx(1490.658551, abs=1e-6)
        assert p.speed_of_sound_used == pytest.approx(1490.658551, abs=1e-6)
        assert p.ping_id == 415323 + k
        assert p.frequency_hz == pytest.approx(2_098_880.6, abs=0.05)
        assert p.data_size == 0 and p.data_bits == 8 and p.image.dtype == np.uint8
        assert p.range_resolution_m == 0.0028421889710794315
        assert (p.n_ranges, p.n_beams) == (703, 256) and p.image.shape == (703, 256)
        assert (p.image_offset, p.image_size, p.message_size) == (2048, 179_968, 182_016)
        assert p.fire.ping_rate == 195
        assert p.gains is None and not p.has_gain
        b = p.bearings_deg
        assert b[0] == -30.0 and b[-1] == 30.0 and np.all(np.diff(b) > 0)
        steps = np.diff(b)
        assert steps[:10].mean() / steps[123:133].mean() > 1.1  # not evenly spaced: wider at the edges
        assert abs(np.diff(np.sin(np.radians(b))).std()) < 2e-4  # about asin-spaced
        # the image starts at imageOffset, not after the bearing table
        start = m.data[2048:2048 + 256]
        assert bytes(p.image[0]) == start
        assert p.image_sha256() == hashlib.sha256(m.data[2048:2048 + 179_968]).hexdigest()
        assert p.ranges_m[0] == pytest.approx(0.5 * p.range_resolution_m)
        assert p.encode() == m.data  # byte-exact re-encoding (gap bytes kept)


def test_summary_keys(one):
    s = codec.ping_summary(SimplePing.decode(one))
    assert list(s) == ["ping_id", "msg_version", "master_mode", "frequency_hz", "range_m", "gain_percent",
                       "speed_of_sound_used", "range_resolution_m", "n_ranges", "n_beams", "data_bits", "has_gain",
                       "bearing_first_deg", "bearing_last_deg", "image_sha256", "image_mean"]
    assert s["bearing_first_deg"] == -30.0 and s["n_ranges"] == 703


@pytest.mark.parametrize("version", [1, 2])
def test_fire_round_trip_and_sizes(version):
    f = FireMessage(master_mode=2, ping_rate=2, gamma=255, flags=0x4B, range=7.5, gain_percent=33.0,
                    speed_of_sound=1500.0, salinity=35.0, ext_flags=0x200 if version == 2 else 0, version=version)
    raw = f.encode()
    assert len(raw) == (89 if version == 2 else 53)
    g = FireMessage.decode(raw)
    assert g.encode() == raw
    assert (g.master_mode, g.range, g.salinity, g.version) == (2, 7.5, 35.0, version)
    assert g.data_bits == (32 if version == 2 else 16)


def test_fire_v1_with_msg_version_zero():
    raw = bytearray(FireMessage(version=1).encode())
    raw[8:10] = b"\0\0"
    f = FireMessage.decode(bytes(raw))
    assert f.version == 1 and f.encode() == bytes(raw)


def test_status_round_trip():
    s = StatusMessage(device_id=1234, part_number=1032, status=(1 << 15) | (2 << 3) | 1,
                      ip_addr="192.168.2.10", ip_mask="255.255.255.0", mac_address=(1, 2, 3, 4, 5, 6),
                      temperatures=tuple(float(i) for i in range(8)), pressure=1.5)
    raw = s.encode()
    assert len(raw) == 142
    assert raw[52:56] == bytes([192, 168, 2, 10])  # ipAddr in network byte order
    t = StatusMessage.decode(raw)
    assert t.ip_addr == "192.168.2.10" and t.model == "M750d" and t.encode() == raw
    bits = t.status_bits()
    assert bits == {"master_state": 1, "pause_reason": 2, "high_temperature": False, "over_temperature": True,
                    "transmit_error": False}


def test_bad_inputs_raise_protocol_error(one):
    with pytest.raises(codec.ProtocolError, match="oculusId"):
        Header.decode(b"\0" * 16)
    with pytest.raises(codec.ProtocolError, match="payloadSize"):
        SimplePing.decode(one[:1000])
    bad = bytearray(one)
    bad[114:118] = (12345).to_bytes(4, "little")  # imageSize
    with pytest.raises(codec.ProtocolError, match="imageSize"):
        SimplePing.decode(bytes(bad))
    bad = bytearray(one)
    bad[97] = 7  # dataSize
    with pytest.raises(codec.ProtocolError, match="dataSize"):
        SimplePing.decode(bytes(bad))


@settings(max_examples=60, deadline=None)
@given(bits=st.sampled_from([8, 16, 24, 32]), version=st.sampled_from([1, 2]), n_r=st.integers(1, 40),
       n_b=st.sampled_from([1, 3, 256]), with_gain=st.booleans(), gap=st.binary(max_size=20),
       seed=st.integers(0, 2**31 - 1))
def test_ping_round_trip_property(bits, version, n_r, n_b, with_gain, gap, seed):
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 2**bits, size=(n_r, n_b), dtype=np.uint64)
    gains = rng.integers(0, 2**32, size=n_r, dtype=np.uint64) if with_gain else None
    fire = FireMessage(version=version, flags=0x09 | (0x02 if bits == 16 else 0))
    bearings = np.linspace(-65, 65, n_b)
    p = SimplePing.build(img, bearings, 0.004, fire, data_bits=bits, gains=gains, ping_id=seed, gap=gap,
                         ping_start_time=12.5 if version == 2 else 12)
    raw = p.encode()
    q = SimplePing.decode(raw)
    assert q.encode() == raw
    assert q.data_bits == bits and q.version == version and q.msg_version == version
    assert np.array_equal(q.image, img) and q.image.shape == (n_r, n_b)
    assert q.image.dtype == {8: np.uint8, 16: np.uint16, 24: np.uint32, 32: np.uint32}[bits]
    assert (q.gains is None) == (not with_gain)
    if with_gain:
        assert np.array_equal(q.gains, gains)
    assert np.allclose(q.bearings_deg, np.round(bearings * 100) / 100)
    assert q.message_size == len(raw) == q.header.payload_size + 16 == q.image_offset + q.image_size
    assert q.ping_start_time == (12.5 if version == 2 else 12)
    assert q.image_sha256() == p.image_sha256()
