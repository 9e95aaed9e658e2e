"""Prompt lists (text and CSV) and the protocol's trial order."""

from __future__ import annotations

import collections
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from emacap.acquisition.protocol import (
    PlannedTrial,
    Prompt,
    Protocol,
    TrialKind,
    load_prompts,
    parse_prompts,
    prompts_csv,
)
from emacap.errors import FormatError, UsageError

# Text as a person types it into a cell: no surrounding blanks, any letters,
# commas, quotes and line breaks inside (CSV quotes them).
cell = st.text(
    st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), min_size=1
).map(str.strip).filter(bool)
prompt_lists = st.lists(
    st.tuples(cell, cell, st.none() | st.sampled_from(["normal", "fast", "slow"])),
    max_size=12,
    unique_by=lambda t: t[0],
).map(lambda rows: [Prompt(i, t, r) for i, t, r in rows])


@given(prompt_lists)
@settings(max_examples=150, deadline=None)
def test_csv_prompt_list_round_trips(prompts):
    assert parse_prompts(prompts_csv(prompts), csv_format=True) == prompts


line = st.text(
    st.characters(blacklist_categories=("Cs", "Zl", "Zp", "Cc")), min_size=0, max_size=30
)


@given(st.lists(line, max_size=20))
@settings(max_examples=100, deadline=None)
def test_text_prompt_list_is_one_prompt_per_nonblank_line(lines):
    got = parse_prompts("\n".join(lines), csv_format=False)
    want = [(f"{n:04d}", s.strip()) for n, s in enumerate(lines, 1) if s.strip()]
    assert [(p.id, p.text) for p in got] == want
    assert all(p.rate is None for p in got)


def test_csv_file_with_header_bom_and_rates(tmp_path):
    p = tmp_path / "prompts.csv"
    p.write_text('\ufeffid,text,rate\ns1,"Hello, world",fast\ns2,A dog\n\ns3,"say ""hi""",\n', "utf-8")
    assert load_prompts(p) == [
        Prompt("s1", "Hello, world", "fast"), Prompt("s2", "A dog"), Prompt("s3", 'say "hi"')
    ]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a,one\na,two\n", "line 2: prompt id 'a' already used on line 1"),
        ("a,one\nb\n", "line 2: needs id,text[,rate]"),
        ("a,one,fast,extra\n", "line 1: 4 columns"),
    ],
)
def test_bad_csv_rows_name_file_and_line(tmp_path, text, message):
    p = tmp_path / "p.csv"
    p.write_text(text, "utf-8")
    with pytest.raises(FormatError, match=re.escape(message)) as e:
        load_prompts(p)
    assert str(p) in str(e.value)


def test_empty_or_unreadable_prompt_list(tmp_path):
    (tmp_path / "e.txt").write_text("\n  \n", "utf-8")
    with pytest.raises(FormatError, match="no prompts"):
        load_prompts(tmp_path / "e.txt")
    (tmp_path / "b.txt").write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(FormatError, match="not UTF-8"):
        load_prompts(tmp_path / "b.txt")


@given(
    prompt_lists.filter(bool),
    st.lists(st.sampled_from(["normal", "fast", "slow"]), min_size=1, max_size=3, unique=True),
    st.integers(1, 3),
    st.none() | st.integers(0, 2**32),
    st.lists(st.sampled_from([TrialKind.BITEPLATE, TrialKind.PALATE, TrialKind.REST]), max_size=3),
)
@settings(max_examples=100, deadline=None)
def test_plan_holds_each_prompt_at_each_rate_and_repeat(prompts, rates, repeats, seed, cal):
    proto = Protocol(tuple(prompts), tuple(rates), repeats, seed, tuple(cal))
    plan = proto.plan()
    assert [t.kind for t in plan[: len(cal)]] == cal
    speech = plan[len(cal) :]
    assert all(t.kind is TrialKind.SPEECH for t in speech)
    want = collections.Counter(
        (p.id, rate, rep)
        for p in prompts
        for rate in ([p.rate] if p.rate else rates)
        for rep in range(1, repeats + 1)
    )
    assert collections.Counter((t.prompt_id, t.rate, t.repeat) for t in speech) == want
    assert proto.plan() == plan  # the seed makes the order reproducible
    assert Protocol.from_dict(proto.to_dict()) == proto
    assert [PlannedTrial.from_dict(t.to_dict()) for t in plan] == plan


def test_seed_shuffles_and_no_seed_keeps_order():
    prompts = tuple(Prompt(f"{i}", f"prompt {i}") for i in range(30))
    ordered = Protocol(prompts, ("normal", "fast")).plan()
    assert [(t.prompt_id, t.rate) for t in ordered[:4]] == [
        ("0", "normal"), ("0", "fast"), ("1", "normal"), ("1", "fast")
    ]
    a, b = Protocol(prompts, seed=1).plan(), Protocol(prompts, seed=2).plan()
    assert a != b and sorted(t.prompt_id for t in a) == sorted(t.prompt_id for t in b)


@pytest.mark.parametrize(
    ("kw", "param"),
    [({"rates": ()}, "rates"), ({"repeats": 0}, "repeats"),
     ({"calibration": (TrialKind.SPEECH,)}, "calibration")],
)  # fmt: skip
def test_bad_protocol_names_the_parameter(kw, param):
    with pytest.raises(UsageError, match=f"^{param}"):
        Protocol((Prompt("a", "b"),), **kw)
