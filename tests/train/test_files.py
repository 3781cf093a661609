"""Bad files never cost data (train.files and its readers): every committed artefact,
copied and corrupted, is refused with an error naming the copy and the problem, and no
file changes; an unreadable cache outside the committed folder is moved aside (its bytes
kept) and rebuilt into a fresh file; the committed bound cache is read-only unless
`rebuild`. No bound is solved here (`bound_front` is replaced by the committed fronts)."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import train.files
from train.benchmark import candidates, families, floor, testset
from train.files import FileFormatError, move_aside, read_json
from train.harness import HarnessConfig, make_suite, profiles
from train.learners import fir_emc

ORIGINALS = train.files.ARTEFACTS
NAMES = ("v1.json", "v1_bound.json", "v1_tuned_emc.json", "v1_tuned_ff_emc.json")


def _snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


@pytest.fixture(autouse=True)
def originals_unchanged():
    """The committed artefacts, byte for byte and by mtime, before and after each test."""
    before = _snapshot(ORIGINALS)
    yield
    assert _snapshot(ORIGINALS) == before


@pytest.fixture
def committed(tmp_path, monkeypatch):
    """A copy of the committed folder, standing in for it (train.files.ARTEFACTS and the
    frozen test sets' folder point at the copy)."""
    folder = tmp_path / "repo" / "train" / "benchmark_sets"
    folder.mkdir(parents=True)
    for name in NAMES:
        shutil.copy2(ORIGINALS / name, folder / name)
    monkeypatch.setattr(train.files, "ARTEFACTS", folder)
    monkeypatch.setattr(testset, "SETS", folder)
    return folder


@pytest.fixture(scope="module")
def quick_suite():
    return make_suite(HarnessConfig(**profiles.suite_sizes(profiles.QUICK)))


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _edit(path: Path, change) -> None:
    payload = json.loads(path.read_text())
    path.write_text(json.dumps(change(payload), indent=1) + "\n")


def _first(mapping: dict):
    return next(iter(mapping.values()))


def _drop_bound_field(p):
    del _first(_first(p["conditions"]))["kkt"]
    return p


def _drop_tuned_field(p):
    del _first(p["efforts"])["g_q"]
    return p


def _drop_ff_field(p):
    del _first(_first(p["previews"]))["relative_taps"]
    return p


def _retag(p):
    return {**p, "format": "something-else"}


READERS = {
    "v1.json": lambda path: testset.load("v1"),
    "v1_bound.json": lambda path: floor._read(path, False, print),
    "v1_tuned_emc.json": families.load_tuned,
    "v1_tuned_ff_emc.json": fir_emc.load_artefact,
}
TAGS = {"v1.json": "flexjax-benchmark-members", "v1_bound.json": "flexjax-bound-cache/1",
        "v1_tuned_emc.json": "flexjax-tuned-emc", "v1_tuned_ff_emc.json": "flexjax-tuned-ff-emc"}  # fmt: skip
WHAT = {"v1.json": "the frozen test set", "v1_bound.json": "the bound cache",
        "v1_tuned_emc.json": "the tuned EMC gains",
        "v1_tuned_ff_emc.json": "the tuned FIR feedforward + EMC artefact"}  # fmt: skip
MISSING = {
    "v1.json": (lambda p: {k: v for k, v in p.items() if k != "sets"}, "has no field 'sets'"),
    "v1_bound.json": (_drop_bound_field, "has no field 'kkt'"),
    "v1_tuned_emc.json": (_drop_tuned_field, "has no field 'g_q'"),
    "v1_tuned_ff_emc.json": (_drop_ff_field, "has no field 'relative_taps'"),
}
CORRUPTIONS = {
    "truncated": (_truncate, "truncated: the JSON ends unfinished after line"),
    "wrong top-level type": (
        lambda path: path.write_text("[1, 2]\n"),
        "the top level is an array, not an object",
    ),  # fmt: skip
    "wrong format tag": (lambda path: _edit(path, _retag), "format tag 'something-else', expected"),
    "missing field": (None, None),
}


@pytest.mark.parametrize("corruption", CORRUPTIONS)
@pytest.mark.parametrize("name", NAMES)
def test_a_corrupt_committed_file_is_refused_by_name_and_left_as_it_is(committed, name, corruption):
    path = committed / name
    corrupt, problem = CORRUPTIONS[corruption]
    if corrupt is None:
        change, problem = MISSING[name]
        _edit(path, change)
    else:
        corrupt(path)
    before = _snapshot(committed)
    with pytest.raises(FileFormatError) as caught:
        READERS[name](path)
    message = str(caught.value)
    assert message.startswith(f"{WHAT[name]} {path} is unreadable: ")
    assert problem in message and "\n" not in message
    assert f"git checkout -- train/benchmark_sets/{name} restores it" in message
    if corruption == "wrong format tag":
        assert repr(TAGS[name]) in message
    assert caught.value.path == path
    assert _snapshot(committed) == before  # nothing moved aside, nothing rewritten


def test_the_tuning_hashes_check_names_a_corrupt_artefact(committed):
    path = committed / "v1_tuned_ff_emc.json"
    _truncate(path)
    with pytest.raises(FileFormatError, match=rf"artefact {path} is unreadable: truncated"):
        candidates.check_artefact_unseen(None, path)  # refused before the suite is read


def test_the_committed_files_read_as_before(committed):
    assert testset.load() == json.loads((ORIGINALS / "v1.json").read_text())
    bound = json.loads((ORIGINALS / "v1_bound.json").read_text())
    assert floor._read(floor.cache_path("v1"), False, print) == bound["conditions"]
    tuned = json.loads((ORIGINALS / "v1_tuned_emc.json").read_text())
    assert families.load_tuned(ORIGINALS / "v1_tuned_emc.json") == tuned["efforts"]
    ff = json.loads((ORIGINALS / "v1_tuned_ff_emc.json").read_text())
    assert fir_emc.load_artefact(ORIGINALS / "v1_tuned_ff_emc.json") == ff["previews"]
    assert families.load_tuned(committed / "absent.json") == {}  # absent: nothing stored
    assert fir_emc.load_artefact(committed / "absent.json") == {}


def test_an_edited_member_of_the_frozen_set_is_refused_naming_the_file(committed, quick_suite):
    path = committed / "v1.json"

    def edit(p):
        p["sets"]["random_smooth"][1]["trajectory_hash"] = "0123456789abcdef"
        return p

    _edit(path, edit)
    before = _snapshot(committed)
    with pytest.raises(ValueError) as caught:
        testset.check(quick_suite)
    assert str(caught.value).startswith(
        f"member 1 of set 'random_smooth' drifted from the frozen test set v1 ({path}): "
    )
    assert str(caught.value).endswith("(trajectory 0123456789abcdef)")
    assert _snapshot(committed) == before


@pytest.mark.parametrize(
    "text, problem",
    [
        (b"", "empty file"),
        (b"  \n", "blank file"),
        (b'{"a": 1,, "b": 2}', "invalid JSON at line 1 column 9: Expecting property name enclosed in double quotes"),
        (b'{"a": 1}}', "invalid JSON at line 1 column 9: Extra data"),
        (b'{"a": [1,\n2, "x', "truncated: the JSON ends unfinished after line 2 column 5"),
        (b'{"a": "\xff"}', "not UTF-8 text (byte 0xff at offset 7)"),
        (b'"text"', "the top level is a string, not an object"),
        (b'{"format": "x"}', "format tag 'x', expected 'y'"),
        (b'{"b": 1}', "no format tag (expected 'y')"),
        (b'{"format": "y"}', "the top level has no field 'a'"),
    ],
)  # fmt: skip
def test_read_json_names_the_file_and_the_problem(tmp_path, text, problem):
    path = tmp_path / "some.json"
    path.write_bytes(text)
    with pytest.raises(FileFormatError) as caught:
        read_json(path, "the thing", tag="y", fields=("a",))
    assert str(caught.value) == f"the thing {path} is unreadable: {problem}"  # not committed
    assert path.read_bytes() == text
    with pytest.raises(FileNotFoundError, match="the thing .*absent.json does not exist"):
        read_json(tmp_path / "absent.json", "the thing")


def test_move_aside_keeps_the_bytes_under_a_new_name(tmp_path):
    path = tmp_path / "cache.json"
    aside = []
    for text in (b"bad one", b"bad two"):
        path.write_bytes(text)
        aside.append(move_aside(path))
        assert not path.exists() and aside[-1].read_bytes() == text
    assert aside[0] != aside[1] and all(a.name.startswith("cache.json.bad-") for a in aside)


# --------------------------------------------------------------------------- bound cache


@pytest.fixture
def circle(quick_suite, monkeypatch):
    """The paper circle set of the quick suite: its uncontrolled loss, its committed
    entries and the calls to `bound_front`, which returns the committed front."""
    conditions = json.loads((ORIGINALS / "v1_bound.json").read_text())["conditions"]
    stored = conditions[floor.conditions_key(quick_suite)]
    s = quick_suite.set("paper_circle")
    entries = [stored[floor._content(member_id)] for member_id in s.member_ids()]
    m = quick_suite.nominal.actuator_matrix.shape[-2]
    calls = []

    def bound_front(member, drive, initial, efforts, weights):
        (entry,) = [e for e in entries if np.allclose(e["efforts"], efforts, rtol=1e-9, atol=0)]
        calls.append(entry)
        return floor._from_json(entry, m)

    monkeypatch.setattr(floor, "bound_front", bound_front)
    none = np.asarray([e["loss_vib_none"] for e in entries])
    return quick_suite, none, entries, calls


def test_a_cache_elsewhere_is_moved_aside_and_rebuilt(circle, tmp_path):
    suite, none, entries, calls = circle
    cache = tmp_path / "out" / "bound.json"
    cache.parent.mkdir()
    good = (ORIGINALS / "v1_bound.json").read_bytes()
    cache.write_bytes(good[: len(good) // 2])
    bad = cache.read_bytes()
    end = bad.rstrip().decode()
    line, column = end.count("\n") + 1, len(end.rsplit("\n", 1)[-1])
    messages = []
    floor.set_bounds(suite, "paper_circle", none, cache, log=messages.append)
    (aside,) = [p for p in cache.parent.iterdir() if p.name.startswith("bound.json.bad-")]
    assert aside.read_bytes() == bad  # the bad bytes kept
    assert len(calls) == len(entries)  # rebuilt
    assert messages[0] == (
        f"the bound cache {cache} is unreadable: truncated: the JSON ends unfinished after "
        f"line {line} column {column}; moved aside to {aside}, rebuilt into a fresh bound.json"
    )
    fresh = floor._read(cache, False, print)  # a fresh, readable file
    assert list(fresh[floor.conditions_key(suite)].values()) == entries
    _, fronts = floor.set_bounds(suite, "paper_circle", none, cache)  # read back, not solved
    assert len(calls) == len(entries) and all(f.cached for f in fronts)


def test_the_committed_cache_is_read_only_unless_rebuild(circle, committed):
    suite, none, entries, calls = circle
    cache = committed / "v1_bound.json"
    assert train.files.is_committed(cache)
    _truncate(cache)
    before = _snapshot(committed)
    with pytest.raises(FileFormatError, match=r"the bound cache .*v1_bound\.json is unreadable: "
                       r"truncated.*python -m train.floor --rebuild rebuilds it"):  # fmt: skip
        floor.set_bounds(suite, "paper_circle", none, cache)
    assert not calls and _snapshot(committed) == before
    # A member missing from a readable committed cache: solved, said, not written.
    shutil.copy2(ORIGINALS / "v1_bound.json", cache)
    payload = json.loads(cache.read_text())
    member_id = suite.set("paper_circle").member_ids()[0]
    del payload["conditions"][floor.conditions_key(suite)][floor._content(member_id)]
    cache.write_text(json.dumps(payload))
    before, messages = _snapshot(committed), []
    _, fronts = floor.set_bounds(suite, "paper_circle", none, cache, log=messages.append)
    assert len(calls) == 1 and len(fronts) == 1 and _snapshot(committed) == before
    assert messages[-1] == (f"  bound: {member_id} is not in the committed cache {cache}: "
                            "solved, not written (python -m train.floor --rebuild writes it)")  # fmt: skip
    # --rebuild: the member is written; an unreadable file is moved aside and rebuilt.
    floor.set_bounds(suite, "paper_circle", none, cache, rebuild=True)
    assert len(calls) == 2 and floor._content(member_id) in json.loads(cache.read_text())[
        "conditions"][floor.conditions_key(suite)]  # fmt: skip
    _truncate(cache)
    bad = cache.read_bytes()
    floor.set_bounds(suite, "paper_circle", none, cache, rebuild=True)
    (aside,) = [p for p in committed.iterdir() if ".bad-" in p.name]
    assert aside.read_bytes() == bad and len(calls) == 3
    assert floor._read(cache, False, print)[floor.conditions_key(suite)]
