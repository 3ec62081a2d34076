"""What a stranger on mav-ingest's ground-station port costs its streams.

    python bench/mav_hostile.py [--trials 3] [--seconds 5] [--limit-s 5] [--services DIR]

mav-ingest runs in this process on the pty of a fake flight controller (50 Hz), with
``--out udpin:`` on loopback, on an in-process bus. Per trial:

- *hostile interval*: a stranger sends one 44-byte SET_MESSAGE_INTERVAL (ATTITUDE every
  1 s) to the udpin port. From the moment the fake applies it: the time until ATTITUDE
  is at 20000 us again, and the longest gap between the ATTITUDE frames the fake wrote
  from 0.2 s before it to ``--limit-s`` after (20 ms at 50 Hz);
- *unseen slow-down*: the fake's ATTITUDE set to 10 Hz as a command on another link
  would; the time until it is at 20000 us again (the rate check's bound: 1 s);
- *downlink share*: a station sends a heartbeat a second, a stranger heartbeats at
  50 Hz, both to the udpin port, for ``--seconds``: the share of the IMU frames the
  fake wrote meanwhile that reached the station;
- *flood*: the station sends ATTITUDE off (-1) and every 0.5 us (0 to ArduPilot's
  (int32_t): the default rate) in turn, 1000 a second for ``--seconds``: the fewest
  ATTITUDE frames the fake wrote in any second of it, and how many of the commands
  reached the fake;
- *swallow*: the station sends ATTITUDE off followed by FD FF (the header of a
  255-byte frame) in one datagram, then FD FF every 20 ms for ``--seconds``: ATTITUDE's
  rate meanwhile (the flight controller's parser, left inside a frame, ate the request
  that should have followed).

``--services DIR`` imports mav-ingest from ``DIR/services`` (``git archive COMMIT
services | tar -x -C DIR``): the code before a change, with this tree's fake and bus.
"""

from __future__ import annotations

import argparse
import itertools
import os
import select
import socket
import statistics
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Sender:
    """A UDP node sending ``frame`` every ``period_s``; counts the IMU frames sent back."""

    def __init__(self, port: int, period_s: float, frame: bytes) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port, self.period_s, self.frame = port, period_s, frame
        self.imu = 0
        self.counting = False
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._tx, self._rx)]
        for t in self._threads:
            t.start()

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    def _tx(self) -> None:
        while not self._stop.is_set():
            self.send(self.frame)
            self._stop.wait(self.period_s)

    def _rx(self) -> None:
        while not self._stop.is_set():
            if select.select([self.sock], [], [], 0.05)[0]:
                data = self.sock.recv(65535)
                if self.counting and data[7:10] == bytes([105, 0, 0]):
                    self.imu += 1

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2)
        self.sock.close()


def until(predicate, timeout_s: float) -> float | None:
    """Seconds until ``predicate`` held, or None past ``timeout_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if predicate():
            return time.monotonic() - t0
        time.sleep(0.001)
    return None


def fewest_per_s(times_ns: list[int]) -> int:
    """The fewest of ``times_ns`` in any second that starts at one of them and ends
    before the last."""
    end = times_ns[-1]
    return min(
        sum(1 for u in times_ns if t <= u < t + 1_000_000_000)
        for t in times_ns
        if t + 1_000_000_000 <= end
    )


def flood(station: Sender, frames: list[bytes], rate_hz: float, seconds: float) -> int:
    """``frames`` in turn from the station's socket at ``rate_hz`` for ``seconds``;
    how many were sent."""
    n, t0 = 0, time.monotonic()
    next_s = t0
    while time.monotonic() - t0 < seconds:
        station.send(frames[n % len(frames)])
        n += 1
        next_s += 1 / rate_hz
        time.sleep(max(0.0, next_s - time.monotonic()))
    return n


def trial(args: argparse.Namespace) -> dict[str, float | None]:
    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from liveris.lab.fakes.flight_controller import FakeFlightController
    from services.mav_ingest.core import IngestConfig
    from services.mav_ingest.service import MavIngestService
    from tests.support import Bus, running

    mav = mavlink.MAVLink(None, srcSystem=250, srcComponent=191)
    heartbeat = mav.heartbeat_encode(6, 8, 0, 0, 4).pack(mav)
    hostile = mav.command_long_encode(1, 1, 511, 0, 30, 1e6, 0, 0, 0, 0, 0).pack(mav)
    assert len(hostile) == 44
    port = udp_port()
    bus = Bus()
    out: dict[str, float | None] = {}
    try:
        with FakeFlightController() as fc:
            config = IngestConfig(device=fc.device, out=(f"udpin:127.0.0.1:{port}",))
            svc = MavIngestService(config, bus.options)
            with running(svc):
                station = Sender(port, 1.0, heartbeat)
                stranger = None
                try:
                    if until(lambda: fc.intervals_us.get(30) == 20000, 5.0) is None:
                        raise RuntimeError("mav-ingest never asked for ATTITUDE")
                    time.sleep(0.5)  # let the streams settle: the windows' first

                    # downlink share, the stranger at 50 Hz
                    stranger = Sender(port, 0.02, heartbeat)
                    time.sleep(0.2)
                    station.counting, imu_0 = True, fc.sent["HIGHRES_IMU"]
                    time.sleep(args.seconds)
                    imu_1 = fc.sent["HIGHRES_IMU"]
                    time.sleep(0.1)  # the last frames on their way
                    station.counting = False
                    out["share"] = min(station.imu, imu_1 - imu_0) / (imu_1 - imu_0)

                    # hostile interval, from the stranger; the fake's changes as applied
                    changes: list[tuple[int, int, int]] = []
                    set_interval = fc.set_interval

                    def logged(msg_id: int, interval_us: int) -> None:
                        changes.append((time.monotonic_ns(), msg_id, interval_us))
                        set_interval(msg_id, interval_us)

                    fc.set_interval = logged  # type: ignore[method-assign]
                    fc.write_log = []
                    time.sleep(0.2)
                    stranger.send(hostile)
                    time.sleep(args.limit_s)
                    fc.set_interval = set_interval  # type: ignore[method-assign]
                    att = [t for msg_id, _, t in fc.write_log if msg_id == 30]
                    out["gap_ms"] = max(b - a for a, b in itertools.pairwise(att)) / 1e6
                    fc.write_log = None
                    t_hostile = next(t for t, m, i in changes if (m, i) == (30, 1_000_000))
                    back = [t for t, m, i in changes if (m, i) == (30, 20000) and t > t_hostile]
                    out["hostile_s"] = (back[0] - t_hostile) / 1e9 if back else None
                    if out["hostile_s"] is None:
                        fc.set_interval(30, 20000)  # put right for the next measurement
                        time.sleep(0.5)

                    # slowed where mav-ingest cannot see it
                    fc.set_interval(30, 100_000)
                    out["unseen_s"] = until(lambda: fc.intervals_us.get(30) == 20000, args.limit_s)
                    if out["unseen_s"] is None:
                        fc.set_interval(30, 20000)
                    time.sleep(1.0)

                    # the station floods slowing commands at 1 kHz
                    stranger.close()
                    stranger = None
                    hostile_pair = [
                        mav.command_long_encode(1, 1, 511, 0, 30, v, 0, 0, 0, 0, 0).pack(mav)
                        for v in (-1, 0.5)
                    ]
                    n_commands, fc.write_log = len(fc.commands), []
                    out["flood_sent"] = flood(station, hostile_pair, 1000.0, args.seconds)
                    att = [t for msg_id, _, t in fc.write_log if msg_id == 30]
                    out["flood_min_per_s"] = fewest_per_s(att)
                    out["flood_through"] = sum(
                        1
                        for c in fc.commands[n_commands:]
                        if c[:2] == (511, 30.0) and c[2] != 20000
                    )
                    fc.write_log = None
                    if until(lambda: fc.intervals_us.get(30) == 20000, args.limit_s) is None:
                        fc.set_interval(30, 20000)
                    time.sleep(1.0)

                    # a trailing FD FF, then FD FF every 20 ms
                    off = mav.command_long_encode(1, 1, 511, 0, 30, -1, 0, 0, 0, 0, 0).pack(mav)
                    att_0 = fc.sent["ATTITUDE"]
                    station.send(off + b"\xfd\xff")
                    flood(station, [b"\xfd\xff"], 50.0, args.seconds)
                    out["swallow_hz"] = (fc.sent["ATTITUDE"] - att_0) / args.seconds
                finally:
                    station.close()
                    if stranger is not None:
                        stranger.close()
    finally:
        bus.close()
    return out


def summary(values: list[float | None], limit_s: float, unit: str, scale: float = 1.0) -> str:
    missed = sum(v is None for v in values)
    got = [v * scale for v in values if v is not None]
    if not got:
        return f"never within {limit_s:g} s ({missed}/{len(values)})"
    text = f"median {statistics.median(got):.4g} {unit}, max {max(got):.4g} {unit}"
    return text + (f"; {missed}/{len(values)} never within {limit_s:g} s" if missed else "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--trials", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=5.0, help="of the share measurement")
    parser.add_argument("--limit-s", type=float, default=5.0, help="wait for a recovery")
    parser.add_argument("--services", type=Path, help="import services/ from DIR")
    args = parser.parse_args()
    if args.services:
        if not (args.services / "services" / "__init__.py").is_file():
            parser.error(f"--services {args.services}: no services/ package there")
        sys.path.insert(0, str(args.services.resolve()))
    import services

    print(f"services from {Path(services.__file__).parent}")
    results = [trial(args) for _ in range(args.trials)]
    col = {k: [r[k] for r in results] for k in results[0]}
    share = [100 * v for v in col["share"] if v is not None]
    print(
        f"station's share of the downlink, stranger at 50 Hz: {min(share):.1f}-{max(share):.1f} %"
    )
    print(
        f"hostile interval, back to 20000 us: {summary(col['hostile_s'], args.limit_s, 'ms', 1e3)}"
    )
    print(f"  longest ATTITUDE gap: {summary(col['gap_ms'], args.limit_s, 'ms')}")
    print(
        f"unseen slow-down, back to 20000 us: {summary(col['unseen_s'], args.limit_s, 'ms', 1e3)}"
    )
    print(
        f"1 kHz flood of -1 / 0.5 us for {args.seconds:g} s: fewest ATTITUDE frames in a "
        f"second {min(col['flood_min_per_s'])}-{max(col['flood_min_per_s'])}; commands "
        f"that reached the fake {min(col['flood_through'])}-{max(col['flood_through'])} "
        f"of {min(col['flood_sent'])}-{max(col['flood_sent'])}"
    )
    swallow = col["swallow_hz"]
    print(f"trailing FD FF, then FD FF at 50 Hz: ATTITUDE {min(swallow):.1f}-{max(swallow):.1f} Hz")


if __name__ == "__main__":
    main()
