"""Every benchmark runs in its short mode (CI's smoke test). No timing is asserted
here: the figures come from the full runs, quoted in BENCHMARKS.md."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support import ROOT

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="ptys")


def run(*args: str, tmp: Path) -> str:
    env = {**os.environ, "BENCH_OUT": str(tmp)}
    out = subprocess.run(
        [sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=240, env=env
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_optimizer_bench(tmp_path: Path) -> None:
    doc = json.loads(run("bench/optimizer.py", "--short", "--json", tmp=tmp_path))
    assert {r["M"] for r in doc["rows"]} == {120, 1024}


@pytest.mark.parametrize("layout", [[], ["--chain"]], ids=["five", "chain"])
def test_pipeline_bench(tmp_path: Path, layout: list[str]) -> None:
    doc = json.loads(
        run("bench/pipeline.py", "latency", "--short", "--json", *layout, tmp=tmp_path)
    )
    assert doc["commands"] > 100 and doc["state_gaps"] == 0
    assert set(doc["hop_p50_ms"]) >= {"ingest", "rx->write", "write->latch"}


def test_replay_bench(tmp_path: Path) -> None:
    doc = json.loads(run("bench/replay.py", "--short", "--lossless", tmp=tmp_path))
    # lossless: every state comes out as a config, whatever the speed
    assert doc["states"] == 3000 and doc["configs"] == 3000 and doc["missing"] == 0


def test_zenoh_hop_bench(tmp_path: Path) -> None:
    for transport in ("router", "tcp"):
        doc = json.loads(
            run("bench/zenoh_hop.py", "--short", "--json", "--transport", transport, tmp=tmp_path)
        )
        assert doc["pings"] == 200 and doc["lost"] == 0


@pytest.mark.parametrize("service", ["predictor", "optimizer"])
def test_flood_bench(tmp_path: Path, service: str) -> None:
    doc = json.loads(run("bench/flood.py", service, "--short", "--lossless", tmp=tmp_path))
    assert doc["messages"] == 1000 and doc["outputs"] == 1000  # lossless: every one


def test_cold_start_bench(tmp_path: Path) -> None:
    doc = json.loads(run("bench/cold_start.py", "--short", tmp=tmp_path))
    rows = doc["median_us_by_update_after_gap"]
    assert len(rows) == 3 and all(len(r) == 5 for r in rows.values())


def test_t_pred_bench(tmp_path: Path) -> None:
    out = run("bench/t_pred.py", "--short", "--out", str(tmp_path / "flight"), tmp=tmp_path)
    doc = json.loads(out[out.rindex("\n{\n") + 1 :])  # the summary follows the flight's log
    assert doc["patterns"] > 100
    assert {"auto (as flown)", "auto + eval's EKF lag"} <= set(doc["position_error_at_latch_cm"])


def test_t_pred_pairs_each_ok_with_its_latch_when_either_end_is_missing() -> None:
    from bench.pipeline import latch_of_each_applied
    from schemas import RisApplied, RisLatched

    ms = 1_000_000
    # The board latched A, B, C at 10, 30, 50 ms; each #OK was read 2 ms after its latch.
    latched = [RisLatched(t_ns=t * ms, hex=h) for t, h in ((10, "A"), (30, "B"), (50, "C"))]

    def ok(seq: int, t_ms: int, hex_: str) -> RisApplied:
        return RisApplied(
            seq=seq,
            hex=hex_,
            t_sent_ns=(t_ms - 3) * ms,
            t_applied_ns=t_ms * ms,
            rtt_ns=3 * ms,
            source="config",
        )

    # the last #OK not recorded (the driver stopped first), then the first one not
    for applied in ([ok(1, 12, "A"), ok(2, 32, "B")], [ok(2, 32, "B"), ok(3, 52, "C")]):
        pairs = latch_of_each_applied(applied, latched)
        assert [(a.seq, lat.hex) for a, lat in pairs] == [(a.seq, a.hex) for a in applied]


def test_up_restart_bench(tmp_path: Path) -> None:
    doc = json.loads(run("bench/up_restart.py", "--short", "--json", tmp=tmp_path))
    assert doc["kills"] == 3 and len(doc["rows"]) == 3


def test_recover_bench(tmp_path: Path) -> None:
    doc = json.loads(run("bench/recover.py", "--short", "--json", tmp=tmp_path))
    assert [r["damage"] for r in doc["rows"]] == ["flip1", "flip5", "flip20", "zero5k", "cut"]
    # whatever recover keeps is a message of the original, byte for byte
    assert all(r["corrupt_max"] == 0 for r in doc["rows"])


def test_alignment_bench(tmp_path: Path) -> None:
    out = run(
        "bench/alignment.py", "--seeds", "1", "--lags-ms", "20", "--hover-s", "8", tmp=tmp_path
    )
    assert "median |error|: rates" in out


def test_trajectory_bench(tmp_path: Path) -> None:
    out = run("bench/trajectory.py", "--short", "--seeds", "1", tmp=tmp_path)
    assert out.splitlines()[1].startswith("line") and out.splitlines()[2].startswith("circle")


def test_tracking_sweep_bench(tmp_path: Path) -> None:
    doc = json.loads(run("bench/tracking_sweep.py", "--short", "--json", tmp=tmp_path))
    assert {r["t_pred"] for r in doc["rows"]} == {"0", "13", "auto", "auto+lag"}


def test_forwarding_bench(tmp_path: Path) -> None:
    doc = json.loads(run("bench/forwarding.py", "--short", "--json", tmp=tmp_path))
    s = doc["summary"]
    assert all(v["samples"] > 50 for v in s.values()), s
    assert s["1 output"]["forward_p50_ms"] is not None and s["0 outputs"]["forward_p50_ms"] is None


def test_census_bench(tmp_path: Path) -> None:
    doc = json.loads(run("bench/census.py", "--short", "--json", tmp=tmp_path))
    assert doc["runs"] == 3 and doc["status_complete"] == 3, doc
