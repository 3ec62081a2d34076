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


# A forger answered for the predictor before the real one started (its record first),
# then both answered at once: the recorder wrote both records and the conflict.
FORGED = {"host": "forger", "settings.lever_arm_frd_m": "[1, 0, 0]", "zenoh_id": "f0"}
REAL = {"host": "pi", "settings.lever_arm_frd_m": "[0, 0, 0.1]", "zenoh_id": "p1"}
SQUATTED = [
    ("liveris.settings.predictor", FORGED),
    ("liveris.settings.predictor", REAL),
    (
        "liveris.conflict.predictor",
        {"nodes": "2", "zenoh_ids": '["f0", "p1"]', "hosts": '["forger", "pi"]'},
    ),
]


def test_a_conflict_is_said_wherever_the_settings_are_read() -> None:
    """Two nodes at once for the predictor: the first record (the forger's lever arm of
    1 m) was read as the flight's, and said only as '2 records ... or two nodes
    answered', as after a restart."""
    prov = Provenance.of([("liveris", {"namespace": "lab"}), *SQUATTED])
    conflict = prov.conflict("predictor")
    assert conflict is not None and conflict.zenoh_ids == ("f0", "p1")
    assert conflict.hosts == ("forger", "pi") and conflict.nodes == 2
    config, note = predictor_config_of(prov, 0.013)
    assert config.lever_arm_frd_m == (1, 0, 0)  # the first, as the flight began: said
    assert note == (
        "conflict: 2 nodes answered for the predictor at once (zenoh id f0, host forger; "
        "zenoh id p1, host pi): any of them may be forged, nothing tells which flew "
        "(docs/security.md); of its 2 settings records the first is read (zenoh id f0, "
        "host forger)"
    )
    assert prov.notes() == [note]
    # its own settings refused (the forger filled their room): the conflict still said
    alone = Provenance.of([SQUATTED[0], SQUATTED[2]])
    assert alone.notes() == [
        "conflict: 2 nodes answered for the predictor at once (zenoh id f0, host forger; "
        "zenoh id p1, host pi): any of them may be forged, nothing tells which flew "
        "(docs/security.md); the first is read (zenoh id f0, host forger)"
    ]
    # a record not as the recorder writes it: the conflict stays, its nodes unnamed
    odd = Provenance.of([("liveris.conflict.optimizer", {"zenoh_ids": "[1, 2", "nodes": "x"})])
    assert odd.notes() == [
        "conflict: 2 nodes answered for the optimizer at once: any of them may be forged, "
        "nothing tells which flew (docs/security.md); no record of its settings"
    ]


def test_eval_warns_of_a_conflict(tmp_path: Path) -> None:
    path = tiny_flight(tmp_path / "f.mcap", seconds=1, records=SQUATTED)
    result, _ = evaluate_flight(path, "trim", 0.0, 0.0, 0.013)
    assert result["settings_note"].startswith("conflict: 2 nodes answered for the predictor")
