"""The resynchronising MAVLink framer against pymavlink's own encoder."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from liveris.lab.fakes.noise import noisy_stream
from services.mav_ingest.framing import FrameSync, x25


def extra(msgid: int) -> int | None:
    entry = mavlink.mavlink_map.get(msgid)
    return entry.crc_extra if entry else None


def test_x25_check_value() -> None:
    assert x25(b"123456789") == 0x6F91  # CRC-16/MCRF4XX check value


def test_x25_is_the_bitwise_crc() -> None:
    """Against the CRC worked bit by bit (reflected polynomial 0x8408), on random
    bytes and starting values, and chained: pymavlink's x25crc accumulates."""
    import random

    def bitwise(data: bytes, crc: int) -> int:
        for b in data:
            crc ^= b
            for _ in range(8):
                crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1
        return crc

    rng = random.Random(7)
    for _ in range(300):
        data, crc = rng.randbytes(rng.randrange(0, 300)), rng.randrange(0x10000)
        assert x25(data, crc) == bitwise(data, crc)
    assert x25(b"6789", x25(b"12345")) == 0x6F91


def test_a_false_start_does_not_swallow_the_frames_behind_it() -> None:
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    good = [mav.attitude_encode(k, 0, 0, 0, 0, 0, 0).pack(mav) for k in range(3)]
    # noise that looks like a MAVLink 2 header announcing 200 bytes of payload
    noise = bytes([0xFD, 200, 0, 0, 0, 1, 1, 30, 0, 0])
    fs = FrameSync(extra)
    frames = list(fs.feed(noise + b"".join(good)))
    assert frames == good
    assert fs.bad_bytes == len(noise)


def test_split_feeds_and_every_undamaged_cycle() -> None:
    s = noisy_stream(total_bytes=200_000, seed=3)
    fs = FrameSync(extra)
    mav = mavlink.MAVLink(None)
    got = set()
    for i in range(0, len(s.data), 7):  # arbitrary chunking must not matter
        for f in fs.feed(s.data[i : i + 7]):
            m = mav.decode(bytearray(f))
            if m.get_type() == "HIGHRES_IMU":
                got.add(m.time_usec // 1000)
    assert s.intact <= got


def test_segments_join_into_the_stream_as_it_came() -> None:
    """What is forwarded to ground stations: every byte once, in order, each frame
    whole in its own segment (signature included), noise and frames of messages the
    dialect does not know passed on as runs of their own."""
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    attitude = mav.attitude_encode(5, 0.1, 0.2, 0.3, 0, 0, 0).pack(mav)
    signer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.link_id = 1
    signer.signing.sign_outgoing = True
    signed = signer.heartbeat_encode(2, 3, 0, 0, 4).pack(signer)
    assert len(signed) == 12 + 9 + 13  # header, payload, CRC, signature
    # a frame of message id 0xABCDEF, unknown to ardupilotmega: a length-3 payload
    unknown = bytes([0xFD, 3, 0, 0, 7, 1, 1, 0xEF, 0xCD, 0xAB, 1, 2, 3, 0x12, 0x34])
    noise = bytes([0x00, 0xFE, 0x55])
    stream = attitude + noise + signed + unknown + attitude
    fs = FrameSync(extra)
    got: list[tuple[bytes, bool]] = []
    for i in range(0, len(stream), 7):  # arbitrary chunking must not matter
        got += fs.segments(stream[i : i + 7])
    assert b"".join(chunk for chunk, _ in got) == stream
    assert [chunk for chunk, ok in got if ok] == [attitude, signed, attitude]
    # between the frames: the runs that are none (a run may end at a read's end)
    runs, run = [], b""
    for chunk, ok in got:
        if ok:
            runs, run = [*runs, run], b""
        else:
            run += chunk
    assert runs == [b"", noise, unknown]
    assert fs.buf == b""


def test_frame_spans_walks_a_stations_datagram_by_its_headers() -> None:
    """The frames of one datagram, v2, signed and v1, with a byte of noise before and
    a frame cut short after: each one's message id and place, by hand."""
    from services.mav_ingest.framing import frame_spans

    v2 = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    command = v2.command_long_encode(1, 1, 511, 0, 30, 1e6, 0, 0, 0, 0, 0).pack(v2)
    signer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.sign_outgoing = True
    signed = signer.request_data_stream_encode(1, 1, 10, 4, 1).pack(signer)
    v1 = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    v1.WIRE_PROTOCOL_VERSION = "1.0"
    heartbeat = v1.heartbeat_encode(6, 8, 0, 0, 4, 3).pack(v1, force_mavlink1=True)
    assert (len(command), len(signed), len(heartbeat)) == (44, 18 + 13, 17)
    data = b"\x00" + command + signed + heartbeat + command[:20]
    assert list(frame_spans(data)) == [(76, 1, 45), (66, 45, 76), (0, 76, 93)]
