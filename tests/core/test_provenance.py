"""A recording's provenance: every metadata record kept, several records of one
service's settings among them (the recorder writes one per distinct settings, up to 8,
each with the zenoh id that answered), and which one eval reads said."""

from __future__ import annotations

from pathlib import Path

from liveris.analysis.evaluate import load
from liveris.analysis.provenance import (
    Provenance,
    predictor_config_of,
    ris_settings_of,
    run_facts,
)
from liveris.analysis.results import evaluate_flight
from tests.support.recordings import tiny_flight

# The optimizer began with scenario iii and restarted with ii (another zenoh id).
RESTARTED = [
    ("liveris.settings.optimizer", {"settings.ris.scenario": '"iii"', "zenoh_id": "a1"}),
    ("liveris.settings.predictor", {"settings.max_part_age_s": "0.5", "zenoh_id": "b2"}),
    ("liveris.settings.optimizer", {"settings.ris.scenario": '"ii"', "zenoh_id": "c3"}),
]


def test_every_settings_record_of_a_service_is_kept_and_the_first_is_read() -> None:
    prov = Provenance.of([("liveris", {"namespace": "lab"}), *RESTARTED])
    assert [r.zenoh_id for r in prov.settings("optimizer")] == ["a1", "c3"]
    used = prov.used("optimizer")
    assert used is not None and used.zenoh_id == "a1"
    ris, note = ris_settings_of(prov)
    assert ris.scenario == "iii"  # what the flight began with
    assert "2 records of the optimizer's settings" in note
    assert "a1, c3" in note and "the first is read" in note
    assert run_facts(prov) == {"namespace": "lab", "scenario": '"iii"'}
    config, predictor_note = predictor_config_of(prov, 0.013)
    assert config.max_part_age_s == 0.5 and predictor_note == ""  # one record: no note
    assert prov.notes() == [prov.note("optimizer")]
    # by name (a caller that kept one a name): the same reading, nothing to note
    assert ris_settings_of(dict(RESTARTED[:2])) == (ris, "")


def test_a_recording_keeps_both_records_and_eval_says_which_it_read(tmp_path: Path) -> None:
    path = tiny_flight(tmp_path / "f.mcap", seconds=1, records=RESTARTED)
    rec = load(path)
    assert [r.zenoh_id for r in rec.provenance.settings("optimizer")] == ["a1", "c3"]
    assert rec.metadata["liveris.settings.optimizer"]["zenoh_id"] == "a1"  # by name: first
    result, _ = evaluate_flight(path, "trim", 0.0, 0.0, 0.013)
    assert result["settings_note"] == rec.provenance.note("optimizer")
    assert result["tracking"]["scenario"] == "iii"
    assert "2 records of the optimizer's settings" in result["tracking"]["note"]
    alone, _ = evaluate_flight(tiny_flight(tmp_path / "g.mcap", seconds=1), "trim", 0, 0, 0.013)
    assert alone["settings_note"] is None
