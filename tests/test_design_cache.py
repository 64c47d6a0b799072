"""The robust hold's designs on disk: read back equal to the computed ones, keyed by every input, and a
bad or unwritable cache costs a design, never a wrong one or an error."""
from __future__ import annotations

import json

import pytest

from vehicle_agent import design_cache, manoeuvres, robust_hold

DT = 1.0 / 200


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "designs"
    monkeypatch.setenv(design_cache.ENV, str(d))
    return d


@pytest.fixture(scope="module")
def circle():
    cfg = manoeuvres.load_params_file()
    p = manoeuvres.SIM
    return manoeuvres.plan("circle", cfg, p), p, robust_hold.robust_params(cfg)


@pytest.fixture
def count_designs(monkeypatch):
    calls = []
    real = robust_hold.design_plan

    def counted(*a, **k):
        calls.append(a)
        return real(*a, **k)

    monkeypatch.setattr(robust_hold, "design_plan", counted)
    return calls


def test_a_design_read_back_is_the_computed_one_and_costs_no_design(cache, circle, count_designs):
    plan, p, rp = circle
    fresh = robust_hold.design_plan(plan, p, rp, DT)
    first = design_cache.design_plan(plan, p, rp, DT)  # a miss: designs and writes the file
    assert len(count_designs) == 2
    files = list(cache.glob("*.json"))
    assert len(files) == 1 and files[0].stem == design_cache.key(plan, p, rp, DT)
    second = design_cache.design_plan(plan, p, rp, DT)
    assert len(count_designs) == 2  # read from the file
    assert second == first == fresh  # float for float
    hold = [d for d in second if d is not None]
    assert len(hold) == 1 and len(hold[0].ladder) >= 3 and hold[0].grip  # the whole design came back
    assert isinstance(hold[0].K, tuple) and isinstance(hold[0].ladder[0][2], tuple)


def test_every_input_is_in_the_key(circle):
    plan, p, rp = circle
    k = design_cache.key(plan, p, rp, DT)
    assert design_cache.key(plan, p.with_(mu=p.mu * 1.01), rp, DT) != k
    assert design_cache.key(plan, p, robust_hold.RobustParams(s_beta_deg=rp.s_beta_deg * 2), DT) != k
    assert design_cache.key(plan, p, rp, 1.0 / 100) != k
    other = manoeuvres.plan("circle", manoeuvres.load_params_file(), p, hold_s=3.0)
    assert design_cache.key(other, p, rp, DT) != k
    assert design_cache.key(plan, p, rp, DT) == k  # and nothing else: the same inputs, the same name


@pytest.mark.parametrize("garbage", ["", "{not json", json.dumps({"format": 999, "designs": []}),
                                     json.dumps({"format": design_cache.FORMAT, "designs": [{"u": 1.0}]})])
def test_a_malformed_file_is_designed_again_and_rewritten(cache, circle, count_designs, garbage):
    plan, p, rp = circle
    good = design_cache.design_plan(plan, p, rp, DT)
    path = cache / f"{design_cache.key(plan, p, rp, DT)}.json"
    path.write_text(garbage)
    again = design_cache.design_plan(plan, p, rp, DT)
    assert again == good and len(count_designs) == 2
    assert design_cache._decode(path.read_text()) == good  # noqa: SLF001 -- the file was repaired


def test_off_and_an_unwritable_directory_still_design(tmp_path, monkeypatch, circle, count_designs):
    plan, p, rp = circle
    monkeypatch.setenv(design_cache.ENV, "off")
    assert design_cache.cache_dir() is None
    a = design_cache.design_plan(plan, p, rp, DT)
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv(design_cache.ENV, str(blocker / "designs"))  # its parent is a file: cannot be made
    b = design_cache.design_plan(plan, p, rp, DT)
    assert a == b and len(count_designs) == 2 and not list(tmp_path.rglob("*.json"))


def test_only_the_newest_files_are_kept(tmp_path):
    import os

    for i in range(6):
        f = tmp_path / f"{i:064x}.json"
        f.write_text("{}")
        os.utime(f, (1000 + i, 1000 + i))
    (tmp_path / "notes.txt").write_text("not a design")
    design_cache._prune(tmp_path, keep=4)  # noqa: SLF001
    assert sorted(f.name for f in tmp_path.iterdir()) == [f"{i:064x}.json" for i in range(2, 6)] + ["notes.txt"]
