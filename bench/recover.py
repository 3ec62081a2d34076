"""What ``liveris recover`` keeps of a damaged recording, and what the reader costs.

    python bench/recover.py [--minutes 10] [--seeds 11] [--short] [--json]

The recording is a realistic flight written with FlightWriter the way the recorder
writes one: 50 Hz uav/state, ris/pose_pred, ris/config, ris/applied, ris/latched and
vna/s21, 100 Hz mcs/pose, noisy floats, a flush (one chunk) every second. Each damage
is applied to a copy and recovered; ``recovered`` counts messages in the output,
``intact`` those equal to an original one (topic, log time, payload), ``corrupt`` the
largest number over seeds that are not. Damages: k bit
flips at random offsets, a 5 KB block zeroed at a random offset, a cut at a random
offset. The "before" column replays the old recover on the same bytes: mcap's
StreamReader until its first exception (no CRC check). Medians over seeds.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from liveris.kernel.mcap_io import FlightWriter, read_recording, recover
from schemas import McsPose, RisApplied, RisConfig, RisLatched, RisPose, UavState, VnaS21
from schemas.messages import bits_to_hex

MS = 1_000_000
G = 9.80665


def flight(path: Path, minutes: float, seed: int = 0) -> int:
    rng = random.Random(seed)

    def v(scale: float) -> tuple[float, float, float]:
        return (rng.gauss(0, scale), rng.gauss(0, scale), rng.gauss(0, scale))

    t0 = 1_700_000_000 * 10**9
    n = 0
    with open(path, "wb") as f:
        w = FlightWriter(f)
        for k in range(int(minutes * 60 * 50)):
            t = t0 + k * 20 * MS
            bits = "".join(rng.choice("01") for _ in range(120))
            hex_ = bits_to_hex(bits)
            msgs = [
                (
                    "uav/state",
                    UavState(
                        seq=k,
                        t_rx_ns=t,
                        position_ned_m=(1.2 + rng.gauss(0, 0.02), rng.gauss(0, 0.02), -2.265),
                        velocity_ned_m_s=v(0.05),
                        attitude_ned_rad=v(0.02),
                        accel_body_m_s2=(rng.gauss(0, 0.1), rng.gauss(0, 0.1), -G),
                        gyro_body_rad_s=v(0.01),
                        t_fc_imu_ns=t - 3 * MS,
                        t_sample_ns=t - 2 * MS,
                    ),
                ),
                (
                    "ris/pose_pred",
                    RisPose(
                        seq=k,
                        t_target_ns=t + 13 * MS,
                        position_nwu_m=v(1.0),
                        attitude_nwu_rad=v(0.02),
                        position_ned_m=v(1.0),
                        attitude_ned_rad=v(0.02),
                        method="forward",
                        t_pred_ns=13 * MS,
                        t_rx_ns=t,
                    ),
                ),
                (
                    "ris/config",
                    RisConfig(
                        seq=k,
                        bits=bits,
                        hex=hex_,
                        mode="active",
                        solver="paper",
                        h_eff_db=-60 + rng.gauss(0, 1),
                        c_rad=rng.uniform(0, 6.28),
                        t_target_ns=t + 13 * MS,
                    ),
                ),
                ("ris/latched", RisLatched(t_ns=t + 9 * MS, hex=hex_)),
                (
                    "ris/applied",
                    RisApplied(
                        seq=k,
                        hex=hex_,
                        t_sent_ns=t + 5 * MS,
                        t_applied_ns=t + 10 * MS,
                        rtt_ns=5 * MS,
                        source="config",
                        kind="optimal",
                        mode="active",
                    ),
                ),
                ("vna/s21", VnaS21(t_ns=t + 11 * MS, s21_db=-60 + rng.gauss(0, 1))),
            ]
            for half in (0, 10 * MS):
                msgs.append(
                    (
                        "mcs/pose",
                        McsPose(t_ns=t + half, position_nwu_m=v(1.0), attitude_nwu_rad=v(0.02)),
                    )
                )
            for topic, m in msgs:
                w.add(topic, m.encode(), t + rng.randrange(MS))
                n += 1
            if k % 50 == 49:  # the recorder's 1 s flush
                w.flush()
        w.finish()
    return n


def originals(path: Path) -> set[tuple[str, int, bytes]]:
    with open(path, "rb") as f:
        return {(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()}


def old_recover(path: Path) -> list[tuple[str, int, bytes]]:
    """What recover kept before: StreamReader's records up to its first exception."""
    channels: dict[int, str] = {}
    out = []
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and record.channel_id in channels:
                    out.append((channels[record.channel_id], record.log_time, record.data))
        except Exception:  # as the old recover: whatever failed first ended it
            pass
    return out


def new_recover(src: Path, tmp: Path) -> list[tuple[str, int, bytes]]:
    dst = tmp / "fixed.mcap"
    dst.unlink(missing_ok=True)
    try:
        recover(src, dst)
    except ValueError:  # nothing to recover
        return []
    msgs, _ = read_recording(dst)
    return [(m.topic, m.log_time_ns, m.payload) for m in msgs]


def damage(data: bytes, kind: str, rng: random.Random) -> bytes:
    b = bytearray(data)
    if kind.startswith("flip"):
        for _ in range(int(kind[4:])):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif kind == "zero5k":
        i = rng.randrange(len(b) - 5120)
        b[i : i + 5120] = bytes(5120)
    elif kind == "cut":
        del b[rng.randrange(8, len(b)) :]
    return bytes(b)


def read_speed(path: Path, repeats: int) -> dict[str, float]:
    """Seconds to read every message: the lenient reader against mcap's own."""
    lenient, mcap = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        read_recording(path)
        lenient.append(time.perf_counter() - t)
        t = time.perf_counter()
        with open(path, "rb") as f:
            sum(1 for _ in make_reader(f).iter_messages(log_time_order=True))
        mcap.append(time.perf_counter() - t)
    return {"lenient_s": statistics.median(lenient), "mcap_reader_s": statistics.median(mcap)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--seeds", type=int, default=11)
    parser.add_argument("--short", action="store_true", help="one minute, three seeds")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    minutes, seeds = (1.0, 3) if args.short else (args.minutes, args.seeds)
    tmp = Path(tempfile.mkdtemp(prefix="liveris-recover-"))
    src = tmp / "flight.mcap"
    total = flight(src, minutes)
    data = src.read_bytes()
    truth = originals(src)
    rows = []
    for kind in ("flip1", "flip5", "flip20", "zero5k", "cut"):
        new_kept, new_intact, old_kept, old_intact = [], [], [], []
        for seed in range(seeds):
            broken = tmp / "broken.mcap"
            broken.write_bytes(damage(data, kind, random.Random(seed)))
            new = new_recover(broken, tmp)
            new_kept.append(len(new))
            new_intact.append(sum(m in truth for m in new))
            old = old_recover(broken)
            old_kept.append(len(old))
            old_intact.append(sum(m in truth for m in old))
        rows.append(
            {
                "damage": kind,
                "recovered": statistics.median(new_kept),
                "intact": statistics.median(new_intact),
                "before_intact": statistics.median(old_intact),
                "min_intact": min(new_intact),
                # messages recover wrote that are not byte for byte an original one
                "corrupt_max": max(k - i for k, i in zip(new_kept, new_intact, strict=True)),
                "before_corrupt_max": max(k - i for k, i in zip(old_kept, old_intact, strict=True)),
            }
        )
    doc = {
        "messages": total,
        "minutes": minutes,
        "bytes": len(data),
        "seeds": seeds,
        "rows": rows,
        **read_speed(src, 3),
    }
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{total} messages, {len(data) / 1e6:.1f} MB, {minutes:g} min; medians of {seeds} seeds")
    print(
        f"{'damage':8s} {'recovered':>10s} {'intact':>10s} {'min':>8s} {'corrupt':>8s}"
        f" {'before':>10s} {'corrupt':>8s}"
    )
    for r in rows:
        print(
            f"{r['damage']:8s} {r['recovered']:10.0f} {r['intact']:10.0f} {r['min_intact']:8d} "
            f"{r['corrupt_max']:8d} {r['before_intact']:10.0f} {r['before_corrupt_max']:8d}"
        )
    print(
        f"read every message: lenient {doc['lenient_s']:.2f} s, "
        f"mcap's reader {doc['mcap_reader_s']:.2f} s (intact file)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
