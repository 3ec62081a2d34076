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


def test_a_datagram_gives_its_whole_valid_frames_only() -> None:
    """What goes up from a station: the frames of one datagram, v2, signed and v1, with
    a byte of noise before, a frame with a bad CRC between and a frame cut short after
    (the start of a 255-byte one: FD FF): the three good frames, and the other
    1 + 44 + 20 + 2 bytes counted. Nothing waits for the next datagram."""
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
    damaged = command[:-1] + bytes([command[-1] ^ 1])
    data = b"\x00" + command + damaged + signed + heartbeat + command[:20] + b"\xfd\xff"
    fs = FrameSync(extra)
    assert fs.datagram(data) == ([command, signed, heartbeat], 1 + 44 + 20 + 2)
    assert fs.datagram(command[20:]) == ([], 24)  # the rest of the cut one: no frame
    assert fs.buf == b"" and fs.bad_bytes == 67 + 24
    assert fs.frame_at(heartbeat) == 0 and fs.frame_at(damaged) is None
    assert fs.frame_at(b"\x00" + command, 1) == 76


def test_false_starts_in_a_datagram_are_bounded() -> None:
    """A datagram of start bytes each announcing a known message (ATTITUDE, 28 bytes)
    with a bad CRC: after MAX_FALSE_STARTS the rest is given up, and a good frame
    behind them is not looked for (a station's datagram has no false start)."""
    from services.mav_ingest.framing import MAX_FALSE_STARTS

    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    good = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
    false = bytes([0xFD, 28, 0, 0, 0, 1, 1, 30, 0, 0]) + bytes(30)  # 40 bytes, bad CRC
    fs = FrameSync(extra)
    assert fs.datagram(false * MAX_FALSE_STARTS + good) == ([good], 40 * MAX_FALSE_STARTS)
    many = false * (MAX_FALSE_STARTS + 1) + good
    assert fs.datagram(many) == ([], len(many))
