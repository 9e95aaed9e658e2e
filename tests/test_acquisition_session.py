"""The session model: manifest (schema-valid, round trip), journal, lock, subject id,
status changes, and a full disk that stops one trial and leaves the others alone."""

from __future__ import annotations

import errno
import json
import re
from importlib import resources

import h5py
import jsonschema
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from synthetic import make_trial

from emacap.acquisition import (
    AudioSettings,
    PlannedTrial,
    Prompt,
    Protocol,
    Session,
    TrialKind,
    TrialRecord,
    recover_session,
    safe_id,
)
from emacap.acquisition.journal import Journal, read_journal
from emacap.acquisition.storage import sha256_file
from emacap.errors import FormatError, SessionError, UsageError
from emacap.model import SensorLayout

SCHEMA = json.loads(
    (resources.files("emacap") / "acquisition" / "session.schema.json").read_text("utf-8")
)
LAYOUT = SensorLayout.generic(2)
TRIAL = make_trial(1.2, host_jitter_s=0.0005, sync_flags=True)


def _manifest(d):
    m = json.loads((d / "session.json").read_text("utf-8"))
    jsonschema.validate(m, SCHEMA)
    return m


def _record(active, trial=TRIAL):
    for k in range(len(trial.frames) // 5):
        active.write_frames(trial.frames[5 * k : 5 * k + 5])
        active.write_audio(trial.blocks[2 * k])
        active.write_audio(trial.blocks[2 * k + 1])


def test_a_session_records_trials_into_a_schema_valid_manifest(tmp_path):
    proto = Protocol((Prompt("s1", "a dog"), Prompt("s2", "a cat", "fast")), ("normal", "fast"),
                     seed=4, calibration=(TrialKind.BITEPLATE, TrialKind.REST))  # fmt: skip
    d = tmp_path / "S01"
    with Session.create(d, subject="S01", layout=LAYOUT, operator="op", notes="first day",
                        device={"url": "sim://?seed=1"}, protocol=proto) as s:  # fmt: skip
        plan = proto.plan()
        for planned in plan[:3]:
            t = s.start_trial(planned)
            assert _manifest(d)["trials"][-1]["status"] == "recording"
            _record(t)
            t.stop()
        s.set_status(3, "bad", note="coughed")
        retake = s.start_trial(plan[2], retake_of=3)
        _record(retake)
        retake.stop(note="better")
        s.add_note("sensor TT re-glued")
    m = _manifest(d)
    assert [t["status"] for t in m["trials"]] == ["ok", "ok", "retake", "ok"]
    assert [t["kind"] for t in m["trials"]] == ["biteplate", "rest", "speech", "speech"]
    assert m["trials"][0]["files"][0]["path"] == "calibration/0001.h5"
    assert m["trials"][2]["files"][0]["path"] == "trials/0003.h5"
    assert m["trials"][2]["notes"] == ["coughed"] and m["trials"][3]["retake_of"] == 3
    assert m["notes"] == ["first day", "sensor TT re-glued"]
    assert m["protocol"] == proto.to_dict()
    for t in m["trials"]:
        assert t["sync"]["quality"]["method"] == "pulses" and t["qa"]["status"] in ("ok", "warn")
        assert t["counts"]["frames"] == len(TRIAL.frames)
        for f in t["files"]:
            assert sha256_file(d / f["path"]) == f["sha256"]
    events = [e["event"] for e in read_journal(d / "journal.jsonl")]
    assert events[0] == "session_created" and events[-1] == "session_closed"
    assert events.count("trial_started") == events.count("trial_stopped") == 4
    assert ("status" in events) and ("note" in events)
    with Session.open(d) as s:
        assert s.to_dict()["trials"] == m["trials"] and s.protocol == proto


statuses = st.sampled_from(["recording", "ok", "bad", "retake", "interrupted", "recovered"])
texts = st.text(st.characters(blacklist_categories=("Cs",)), max_size=20)


@st.composite
def trial_records(draw, tid):
    kind = draw(st.sampled_from(list(TrialKind)))
    status = draw(statuses)
    name = f"{tid:04d}"
    folder = "calibration" if kind.is_calibration else "trials"
    files = [] if status != "recovered" and draw(st.booleans()) else [
        {"path": f"{folder}/{name}.{ext}", "bytes": draw(st.integers(0, 2**40)),
         "sha256": draw(st.text("0123456789abcdef", min_size=64, max_size=64))}
        for ext in ("h5", "pos", "wav")
    ]  # fmt: skip
    return TrialRecord(
        tid, kind, PlannedTrial(kind, draw(texts), draw(texts), draw(st.none() | texts),
                                draw(st.integers(1, 5))),
        status, "2026-01-02T03:04:05.000006Z", draw(st.none() | st.just("2026-01-02T03:04:09Z")),
        draw(st.lists(texts, max_size=3)), draw(st.none() | st.integers(1, 99)),
        None, draw(st.none() | texts), None,
        {"frames": draw(st.integers(0, 10**7)), "dropped": {"queue": draw(st.integers(0, 9))}},
        files, draw(st.none() | texts),
    )  # fmt: skip


@given(
    subject=texts.filter(lambda t: re.search("[A-Za-z0-9]", t) is not None),
    operator=texts,
    rates=st.lists(texts.filter(bool), min_size=1, max_size=3, unique=True),
    seed=st.none() | st.integers(0, 2**31),
    n=st.integers(0, 5),
    data=st.data(),
)
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_manifest_round_trips_and_follows_the_schema(tmp_path_factory, subject, operator, rates,
                                                     seed, n, data):  # fmt: skip
    d = tmp_path_factory.mktemp("s") / "session"
    proto = Protocol((Prompt("1", "x"),), tuple(rates), seed=seed)
    s = Session.create(d, subject=subject, layout=LAYOUT, operator=operator, protocol=proto,
                       audio=AudioSettings(44100.0, 3, None, "hw:1"))  # fmt: skip
    s.trials = [data.draw(trial_records(i + 1)) for i in range(n)]
    s._save()
    want = s.to_dict()
    s.close()
    assert _manifest(d) == json.loads(json.dumps(want))
    with Session.open(d) as again:
        assert again.to_dict() == json.loads(json.dumps(want))
        assert again.audio == AudioSettings(44100.0, 3, None, "hw:1")
        assert again.subject == subject and again.protocol == proto


@given(st.text())
@settings(max_examples=300)
def test_safe_id_never_leaves_the_directory(text):
    try:
        sid = safe_id(text)
    except UsageError as e:
        assert str(e).startswith("subject:")
        return
    assert re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9_-]{0,62}[A-Za-z0-9])?", sid)


def test_subject_id_with_path_traversal_is_sanitized(tmp_path):
    parent = tmp_path / "sessions"
    with Session.create_in(parent, subject="../../etc", layout=LAYOUT) as s:
        assert s.directory.parent == parent and s.directory.name.startswith("etc-")
        assert s.subject == "../../etc" and s.subject_id == "etc"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sessions"]
    with pytest.raises(UsageError, match="^subject:"):
        Session.create_in(parent, subject="../..", layout=LAYOUT)


def test_one_directory_takes_one_session(tmp_path):
    d = tmp_path / "s"
    with Session.create(d, subject="S01", layout=LAYOUT):
        with pytest.raises(SessionError, match="in use by another recorder"):
            Session.open(d)
    with pytest.raises(SessionError, match="already holds a session"):
        Session.create(d, subject="S01", layout=LAYOUT)
    with pytest.raises(SessionError, match="no session.json"):
        Session.open(tmp_path / "empty")
    (d / "session.json").write_text('{"format": "something else"}', "utf-8")
    with pytest.raises(FormatError, match="not an emacap-session manifest"):
        Session.open(d)


def test_a_full_disk_stops_that_trial_and_leaves_the_others(tmp_path, monkeypatch):
    d = tmp_path / "s"
    s = Session.create(d, subject="S01", layout=LAYOUT)
    t1 = s.start_trial("one")
    _record(t1)
    t1.stop()
    before = {f["path"]: f["sha256"] for f in s.trial(1).files}
    t2 = s.start_trial("two", flush_interval_s=0.05)
    real = h5py.Dataset.resize
    calls = {"n": 0}

    def fills_up(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] > 40:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *a, **kw)

    monkeypatch.setattr(h5py.Dataset, "resize", fills_up)
    with pytest.raises(SessionError, match="No space left on device; the trial is stopped"):
        while True:
            _record(t2)
    monkeypatch.setattr(h5py.Dataset, "resize", real)
    m = _manifest(d)
    assert m["trials"][1]["status"] == "interrupted"
    assert "No space left on device" in m["trials"][1]["error"]
    assert s.active is None
    assert {f["path"]: f["sha256"] for f in m["trials"][0]["files"]} == before
    assert all(sha256_file(d / p) == h for p, h in before.items())
    t3 = s.start_trial("three")  # the session goes on
    _record(t3)
    assert t3.stop().status == "ok"
    s.close()
    assert "trial_failed" in [e["event"] for e in read_journal(d / "journal.jsonl")]
    (got,) = recover_session(d)  # what trial 2 flushed before the disk filled
    assert got.trial == 2 and got.frames > 0 and got.error is None
    assert _manifest(d)["trials"][1]["status"] == "recovered"


def test_status_changes_are_checked(tmp_path):
    with Session.create(tmp_path / "s", subject="S01", layout=LAYOUT) as s:
        t = s.start_trial("one")
        with pytest.raises(SessionError, match="trial 1 is still recording"):
            s.start_trial("two")
        with pytest.raises(SessionError, match="still recording"):
            s.set_status(1, "bad")
        _record(t)
        with pytest.raises(UsageError, match="^status:"):
            t.stop("great")
        t.stop()
        with pytest.raises(UsageError, match="^status:"):
            s.set_status(1, "recovered")
        with pytest.raises(UsageError, match="^trial_id: no trial 9"):
            s.set_status(9, "bad")
        s.start_trial("left open")
    # closing the session stops the open trial as interrupted, finalized
    m = _manifest(tmp_path / "s")
    assert m["trials"][1]["status"] == "interrupted" and m["trials"][1]["files"]
    assert recover_session(tmp_path / "s") == []  # finalized already: nothing to recover


def test_journal_is_fsynced_per_event_and_skips_a_torn_last_line(tmp_path, monkeypatch):
    import os

    synced = []
    real = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(fd), real(fd)))
    j = Journal(tmp_path / "journal.jsonl")
    j.append("a", x=1.5, y=np.float32(2.0), z=float("nan"))
    j.append("b", text="ü\n")
    assert len(synced) == 2
    j.close()
    with open(tmp_path / "journal.jsonl", "ab") as f:
        f.write(b'{"t": "2026", "event": "c"')  # cut by a crash
    events = read_journal(tmp_path / "journal.jsonl")
    assert [(e["event"], e.get("x"), e.get("z"), e.get("text")) for e in events] == [
        ("a", 1.5, None, None), ("b", None, None, "ü\n")
    ]
    (tmp_path / "bad.jsonl").write_bytes(b'{"event": "a"}\nnot json\n{"event": "b"}\n')
    with pytest.raises(FormatError, match="bad.jsonl: byte 15: not a journal event"):
        read_journal(tmp_path / "bad.jsonl")
