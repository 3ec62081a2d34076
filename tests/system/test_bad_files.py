"""Every verb that reads a file, over a corpus of bad files made here: each run either
succeeds (a damaged recording that can still be read) or returns 2 with exactly one
line on stderr (at the file descriptor: what C extensions print counts too). None
raises. In-process through ``liveris.apps.cli.main``, as a user's command line runs it."""

from __future__ import annotations

import json
import random
import signal
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from liveris.apps.cli import main
from tests.support import SHARED
from tests.support.recordings import STATE, tiny_flight

REAL_BIN = SHARED / "data" / "ardupilot-test.BIN"


def mcap_corpus(d: Path) -> dict[str, bytes]:
    rng = random.Random(7)
    whole = tiny_flight(d / "whole.mcap", chunk_size=4096).read_bytes()
    killed = tiny_flight(d / "killed.mcap", chunk_size=4096, finish=False).read_bytes()
    flipped = bytearray(whole)
    for _ in range(5):
        flipped[rng.randrange(len(flipped))] ^= 1 << rng.randrange(8)
    zeroed = bytearray(whole)
    zeroed[len(whole) // 3 : len(whole) // 3 + 5120] = bytes(5120)
    first_chunk = whole.index(b"\x06", 8 + 9)  # after the header: metadata, then a chunk
    return {
        "empty": b"",
        "random": rng.randbytes(20_000),
        "magic-only": whole[:8],
        "half": whole[: len(whole) // 2],
        "header-only": whole[:first_chunk],
        "tail-cut": killed[: len(killed) - 100],
        "killed": killed,
        "bit-flipped": bytes(flipped),
        "zeroed-block": bytes(zeroed),
        "zero-filled": bytes(len(whole)),
        "magic-then-random": whole[:8] + rng.randbytes(5000),
    }


def csv_corpus() -> dict[str, bytes]:
    mcs = b"t_s,x_m,y_m,z_m,roll_rad,pitch_rad,yaw_rad\n"
    vicon = b"Objects\n100\n,,UAV\nFrame,Sub Frame,RX,RY,RZ,TX,TY,TZ\n,,deg,deg,deg,mm,mm,mm\n"
    return {
        "empty": b"",
        "blank-lines": b"\n\n  \n",
        "header-only": mcs,
        "not-utf8": b"t_s,s21_db\n0,\xff\xfe\n",
        "nul-bytes": b"t_s,s21_db\n0,\x00-60\n",
        "huge-field": b"t_s,s21_db\n0," + b"9" * 200_000 + b"\n",
        "vicon-cut": b"Objects\n100\n",
        "vicon-no-rate": b"Objects\n\n,,UAV\n",
        "vicon-rate-0": vicon.replace(b"100", b"0") + b"1,0,0,0,0,1,1,1\n",
        "vicon-short-row": vicon + b"1,0,0\n",
        "vicon-frame-1e30": vicon + b"1e30,0,0,0,0,1,1,1\n",
        "t-1e30": mcs + b"1e30,0,0,2,0,0,0\n",
        "t-inf": mcs + b"inf,0,0,2,0,0,0\n",
        "t-text": mcs + b"soon,0,0,2,0,0,0\n",
        "short-row": mcs + b"0.1,0,0\n",
        "t_ns-huge": b"t_ns,hex\n" + b"9" * 40 + b"," + b"0" * 30 + b"\n",
        "hex-lower": b"t_s,hex\n0.0," + b"a" * 30 + b"\n",
        "hex-3000": b"t_s,hex\n0.0," + b"A" * 3000 + b"\n",
        "hex-backwards": b"t_s,hex\n1.0," + b"0" * 30 + b"\n0.5," + b"F" * 30 + b"\n",
        "hex-bad-kind": b"t_s,hex,kind\n0.0," + b"F" * 30 + b",brilliant\n",
        "vna-zero": b"t_s,freq_hz,re,im\n0,5.385e9,0,0\n",
        "vna-nan": b"t_s,s21_db\n0,nan\n",
    }


def s2p_corpus() -> dict[str, bytes]:
    return {
        "empty": b"",
        "comment-only": b"! t_s = 1\n",
        "bare-option": b"#\n5.2 1 0 1 0 1 0 1 0\n",
        "too-few": b"# GHz S DB R 50\n5.2 -20 0\n",
        "text": b"# GHz S MA R 50\n5.385 a b c d e f g h\n",
        "zero-magnitude": b"# GHz S MA R 50\n5.385 0 0 0 0 0 0 0 0\n",
        "t-1e30": b"! t_s = 1e30\n# GHz S DB R 50\n5.385 0 0 -60 0 0 0 0 0\n",
        "not-utf8": b"\xff\xfe\n",
    }


def dataflash_corpus() -> dict[str, bytes]:
    rng = random.Random(11)
    out = {
        "empty": b"",
        "random": rng.randbytes(50_000),
        "head-then-random": b"\xa3\x95" + rng.randbytes(50_000),
        "text": b"this is not a log\n" * 100,
    }
    if REAL_BIN.is_file():
        real = REAL_BIN.read_bytes()
        out["real-cut"] = real[: len(real) // 3]
        out["real-header-only"] = real[:200]
        flipped = bytearray(real)
        for _ in range(50):
            flipped[rng.randrange(len(flipped))] ^= 0xFF
        out["real-flipped"] = bytes(flipped)
    return out


def toml_corpus() -> dict[str, bytes]:
    # each bad for every verb: unreadable, or a [zenoh] table every service reads first
    return {
        "not-toml": b"[predictor\n",
        "not-utf8": b'[zenoh]\nnamespace = "\xff"\n',
        "deep": b"a = " + b"[" * 50_000 + b"]" * 50_000 + b"\n",
        "zenoh-not-a-table": b"zenoh = 5\n",
        "zenoh-unknown": b"[zenoh]\nmodes = 1\n",
        "zenoh-huge-int": b"[zenoh]\nconnect = " + b"9" * 5000 + b"\n",
        "nul": b"[zenoh]\x00\n",
    }


def config_value_corpus() -> list[tuple[str, bytes]]:
    """(verb, TOML) with values no service can run on: each is one line, before a bus."""
    driver = [b"baud = 0", b"fallback_after_s = 1e308", b"max_lead_s = 1e308", b"baud = -5"]
    optimizer = [b"max_pose_lag_jump_s = 1e308", b"phase_s = -1"]
    out = [(verb, b"[ris_driver]\n" + v) for verb in ("ris-driver", "chain") for v in driver]
    out += [(v, b"[optimizer]\n" + x) for v in ("optimizer", "predict-optimize") for x in optimizer]
    out += [
        ("predictor", b"[predictor]\nt_pred_s = 1e308"),
        ("recorder", b"[recorder]\nflush_s = 0"),
    ]
    ingest = [b"rate_hz = 1e-320", b"source_system = -1", b"source_component = 300", b"baud = 0"]
    out += [("mav-ingest", b"[mav_ingest]\n" + v) for v in ingest]
    out += [("ris-driver", b"[ris_driver]\nmax_rate_hz = 1e-320")]
    return out


# Five levels of nine aliases each: 59 049 strings once str() expands them.
BOMB = b"a: &a [x, x, x, x, x, x, x, x, x]\n" + b"".join(
    f"{n}: &{n} [{', '.join(['*' + p] * 9)}]\n".encode()
    for n, p in zip("bcde", "abcd", strict=True)
)


def compose_corpus() -> dict[str, bytes]:
    ok = b"services:\n  predictor:\n    command: [liveris, predictor]\n"
    return {
        "empty": b"",
        "not-yaml": b"services: [\n",
        "not-utf8": b"services:\n  \xff\xfe: {}\n",
        "a-list": b"- services\n",
        "services-scalar": b"services: 5\n",
        "service-scalar": b"services:\n  predictor: 5\n",
        "duplicate-service": b"services:\n  a: 1\n  a: 2\n",
        "command-int": b"services:\n  predictor:\n    command: 5\n",
        "command-nested": b"services:\n  predictor:\n    command: [[1], {a: 2}]\n",
        "profiles-int": ok + b"    profiles: 3\n",
        "volumes-int": ok + b"    volumes: [5]\n",
        "devices-colons": ok + b"    devices: ['::::']\n",
        "deep": b"services: " + b"[" * 20_000 + b"]" * 20_000 + b"\n",
        "unknown-tag": b"services: !foo 1\n",
        "not-liveris": b"services:\n  evil:\n    command: [/bin/sh, -c, 'echo no']\n",
        "bad-option": b"services:\n  p:\n    command: [liveris, predictor, --no-such]\n",
        "router-config-without-file": b"services:\n  r:\n    image: eclipse/zenoh:1\n"
        b"    command: [--config]\n",
        # a few hundred bytes of anchors that str() would expand for ever
        "alias-bomb-volumes": BOMB + ok + b"    volumes: [*e]\n",
        "alias-bomb-image": BOMB + b"services:\n  p:\n    image: *e\n",
        "alias-bomb-source": BOMB + ok + b"    volumes: [{type: bind, source: *e, target: /x}]\n",
        "alias-bomb-devices": BOMB + ok + b"    devices: [*e]\n",
        "unset-required-var": ok.replace(
            b"predictor]", b"predictor, --namespace, ${NOPE_X:?set it}]"
        ),
        "unterminated-var": ok.replace(b"predictor]", b"predictor, --namespace, ${NOPE]"),
        "bad-config-value": b"services:\n  r:\n"
        b"    command: [liveris, recorder, --config, VALUES]\n",
    }


def state_corpus() -> dict[str, bytes]:
    good = STATE
    return {
        "empty": b"",
        "not-json": b"state",
        "not-utf8": b"\xff\xfe{}",
        "deep": b"[" * 100_000 + b"]" * 100_000,
        "array": b"[1, 2, 3]",
        "huge": json.dumps({**good, "pad": "x" * 5_000_000}).encode(),
        "nan": json.dumps({**good, "velocity_ned_m_s": [float("nan"), 0, 0]}).encode(),
        "overflowing": json.dumps({**good, "velocity_ned_m_s": [1e308, 0, 0]}).encode(),
        "t-huge": json.dumps({**good, "t_rx_ns": 10**30}).encode(),
        "t-float": json.dumps({**good, "t_rx_ns": 1e30}).encode(),
    }


def _write(d: Path, corpus: dict[str, bytes], suffix: str) -> Iterator[tuple[str, Path]]:
    d.mkdir(parents=True, exist_ok=True)
    for name, content in corpus.items():
        p = d / f"{name}{suffix}"
        p.write_bytes(content)
        yield name, p


REPLAY_QUIET = [
    "--speed",
    "max",
    "--wait-subscribers",
    "0",
    "--flush-timeout",
    "0",
    "--no-multicast-scouting",
]
EVAL_TRIM = ["--window", "trim", "--skip-start-s", "0.5", "--skip-end-s", "0.5"]
SERVICES = ["predictor", "optimizer", "ris-driver", "mav-ingest", "recorder", "chain"]


def runs(tmp: Path) -> Iterator[tuple[str, list[str]]]:
    """(what, argv) for every file-reading verb over its part of the corpus."""
    out = tmp / "out"
    k = 0

    def fresh(suffix: str = ".mcap") -> str:
        nonlocal k
        k += 1
        return str(out / f"{k}{suffix}")

    for name, f in _write(tmp / "mcap", mcap_corpus(tmp), ".mcap"):
        yield f"eval {name}", ["eval", str(f), "--no-figures"]
        yield f"eval --json {name}", ["eval", str(f), "--json", *EVAL_TRIM]
        yield f"eval two {name}", ["eval", str(f), str(f), "--out", fresh(""), "--no-figures"]
        yield f"replay {name}", ["replay", str(f), *REPLAY_QUIET]
        yield f"recover {name}", ["recover", str(f), "-o", fresh()]
    for name, f in _write(tmp / "csv", csv_corpus(), ".csv"):
        for flag in ("--mcs", "--vna", "--ris-log"):
            yield f"import {flag} {name}", ["import", flag, str(f), "-o", fresh()]
    for name, f in _write(tmp / "s2p", s2p_corpus(), ".s2p"):
        yield f"import --vna {name}.s2p", ["import", "--vna", str(f), "-o", fresh()]
    for name, f in _write(tmp / "bin", dataflash_corpus(), ".BIN"):
        yield f"import --bin {name}", ["import", "--bin", str(f), "-o", fresh()]
    for name, f in _write(tmp / "toml", toml_corpus(), ".toml"):
        for verb in [*SERVICES, "predict-optimize", "sim-uav", "sim-vna"]:
            yield f"{verb} --config {name}", [verb, "--config", str(f), "--no-multicast-scouting"]
    for name, f in _write(tmp / "state", state_corpus(), ".json"):
        yield f"propagate --state {name}", ["propagate", "--state", str(f)]
    for k, (verb, text) in enumerate(config_value_corpus()):
        f = tmp / "values" / f"{k}.toml"
        f.parent.mkdir(exist_ok=True)
        f.write_bytes(text)
        yield f"{verb} --config {text!r}", [verb, "--config", str(f), "--no-multicast-scouting"]
    values = tmp / "recorder-values.toml"
    values.write_text('[recorder]\nflush_s = "soon"\n')
    corpus = {k: v.replace(b"VALUES", str(values).encode()) for k, v in compose_corpus().items()}
    for name, f in _write(tmp / "compose", corpus, ".yaml"):
        yield f"up -f {name}", ["up", "-f", str(f), "--dry-run"]
    # outputs: never over a file, and a missing folder is made
    taken = tmp / "taken.mcap"
    taken.write_bytes(b"a recording")
    good = tiny_flight(tmp / "good.mcap", chunk_size=4096, finish=False)
    yield "recover -o taken", ["recover", str(good), "-o", str(taken)]
    vna = tmp / "vna.csv"
    vna.write_text("t_s,s21_db\n0,-60\n0.02,-61\n")
    yield "import -o taken", ["import", "--vna", str(vna), "-o", str(taken)]
    yield "import -o new folder", ["import", "--vna", str(vna), "-o", fresh("/deep/x.mcap")]


@pytest.fixture
def deadline() -> Iterator[Callable[[], None]]:
    """A verb that started a service on a bad file would never return: fail instead."""

    def expire(*_: object) -> None:
        raise TimeoutError("a run did not return within 60 s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(600)
    yield lambda: signal.alarm(60)
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def test_every_file_reading_verb_on_every_bad_file(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], deadline: Callable[[], None]
) -> None:
    bad: list[str] = []
    seen = {0: 0, 2: 0}
    for what, argv in runs(tmp_path):
        deadline()
        try:
            code = main(argv)
        except BaseException as exc:  # SystemExit from argparse included
            bad.append(f"{what}: raised {type(exc).__name__}: {exc}"[:300])
            capfd.readouterr()
            continue
        err = capfd.readouterr().err
        lines = err.strip().splitlines()
        if code == 2 and len(lines) == 1 and lines[0].startswith(f"liveris {argv[0]}: error:"):
            seen[2] += 1
        elif code == 0 and "Traceback" not in err:
            seen[0] += 1
        else:
            bad.append(f"{what}: exit {code}, stderr {err[-300:]!r}")
    assert not bad, "\n".join(bad)
    assert seen[0] > 10 and seen[2] > 100, seen  # damaged-but-readable ones succeeded
    assert (tmp_path / "taken.mcap").read_bytes() == b"a recording"


def test_eval_reads_a_cut_recording_directly_with_one_warning(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    killed = tiny_flight(tmp_path / "k.mcap", chunk_size=4096, finish=False).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(killed[: len(killed) * 2 // 3])  # killed while writing a chunk
    assert main(["eval", str(cut), "--json", *EVAL_TRIM]) == 0
    out, err = capfd.readouterr()
    doc = json.loads(out)
    assert err.strip().splitlines() == [
        f"liveris eval: warning: read past damage in {cut}: {doc['damage']}"
    ]
    assert "cut: the file ends inside" in doc["damage"]
    # what is left is the same still hover, 1 cm off the truth
    assert doc["prediction"]["last_ekf"]["pos_err_avg_cm"] == pytest.approx(1.0, abs=1e-6)
