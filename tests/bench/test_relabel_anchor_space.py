"""tools/relabel_anchor_space.py: session 49's renaming of the perturbation stores' methods
when the joint-space anchor became the default."""

import json

import pytest

from corevla.bench.perturbation import episode_id
from corevla.bench.store import ResultStore, seal


def _rec(method, seed=0):
    return seal(dict(bench="langswitch-perturb", policy="p", method=method, task="pick+collision", timing="mid",
                     seed=seed, success=method != "bare", episode_id=episode_id("p", method, "pick+collision", "mid", seed)))


def test_tcp_rows_gain_the_suffix_joint_rows_lose_theirs_and_the_records_stay_sealed(tmp_path, load_tool):
    t = load_tool("relabel_anchor_space")
    assert [t.new_name(m) for m in ("bare", "bare-k8", "core", "core+oracle", "core-no-subset", "core+joint")] == [
        "bare", "bare-k8", "core+tcp", "core+oracle+tcp", "core-no-subset+tcp", "core"]
    old = [_rec("bare"), _rec("core"), _rec("core+joint"), _rec("core+oracle", seed=1)]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in old))
    counts = t.relabel(tmp_path)
    assert counts == {"core -> core+tcp": 1, "core+joint -> core": 1, "core+oracle -> core+oracle+tcp": 1}
    new = ResultStore(tmp_path / "results.jsonl").records()  # every check hash is valid again
    assert [(r["method"], r.get("relabelled_from")) for r in new] == [
        ("bare", None), ("core+tcp", "core"), ("core", "core+joint"), ("core+oracle+tcp", "core+oracle")]
    assert new[0] == old[0]  # untouched
    assert new[1]["episode_id"] == episode_id("p", "core+tcp", "pick+collision", "mid", 0)
    assert new[2]["success"] == old[2]["success"]  # the outcome is the record's, not the name's
    before = (tmp_path / "results.jsonl").read_bytes()
    with pytest.raises(SystemExit, match="already relabelled"):
        t.relabel(tmp_path)
    assert (tmp_path / "results.jsonl").read_bytes() == before
