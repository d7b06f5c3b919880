"""Episode manifests: determinism, shared seeds across methods, the invalid-seed rule."""

import json
import subprocess
import sys

import pytest

from corevla.bench.manifest import (
    POLICY_SEED_OFFSET,
    Cell,
    Manifest,
    ManifestEpisode,
    ManifestError,
    build_manifest,
)
from corevla.config import CoReConfig
from corevla.envs.langswitch.pairs import load_min_completion, make_spec

M_A = load_min_completion("expert")
CELLS = [Cell("pick", None), Cell("pick-push", "shallow"), Cell("stack-stack", "deep"), Cell("place-pull", "mid")]


def _static(methods=("bare",), cells=CELLS, episodes=4, **kw):
    return build_manifest("expert", list(methods), cells, episodes, m_a=M_A, validity="static", **kw)


def test_static_manifest_is_byte_identical_and_round_trips(tmp_path):
    a, b = _static(), _static()
    assert a.to_bytes() == b.to_bytes()
    p = a.write(tmp_path / "m.jsonl")
    back = Manifest.read(p)
    assert back.to_bytes() == a.to_bytes() and back.hash == a.hash
    assert len(back.episodes) == 4 * len(CELLS)
    header = json.loads(p.read_text().splitlines()[0])
    assert header["config_hash"] == CoReConfig().digest() and header["hash"] == a.hash


def test_every_line_determines_its_episode():
    for e in _static().episodes:
        spec = e.spec()
        ref = make_spec(e.seed, e.task, e.timing, M_A)
        assert spec == ref, e.id
        assert e.policy_seed == POLICY_SEED_OFFSET + e.seed
        assert e.config_hash == CoReConfig().digest()
        assert ManifestEpisode.from_json(json.loads(json.dumps(e.to_json()))) == e


def test_cap_and_switch_tick_follow_the_paper():
    m = _static(episodes=1)
    by_task = {e.task: e for e in m.episodes}
    assert by_task["pick"].switch_tick is None and by_task["pick"].timing is None
    assert by_task["pick-push"].switch_tick == max(8, int(0.30 * M_A["pick"]))
    assert by_task["stack-stack"].cap == 1200 and by_task["stack-stack"].switch_tick == int(0.75 * M_A["stack"])
    assert by_task["place-pull"].cap == 600


def _fake_pass(bad_seeds):
    """A stand-in validity pass (the real one runs the simulator, see test_validity_sim.py)."""
    calls = []

    def vp(cands):
        calls.append([c.seed for c in cands])
        return {c.key: ("post-switch goal already satisfied at switch time" if c.seed in bad_seeds else None) for c in cands}

    return vp, calls


def test_invalid_seeds_are_skipped_for_every_method_identically():
    vp, calls = _fake_pass({1, 3})
    m = build_manifest("expert", ["bare", "core"], CELLS[1:3], 3, m_a=M_A, validity="reference", validity_pass=vp)
    for c in CELLS[1:3]:
        rows = {meth: [e for e in m.episodes if e.task == c.task and e.method == meth] for meth in ("bare", "core")}
        assert [e.seed for e in rows["bare"]] == [0, 2, 4]
        strip = lambda e: {k: v for k, v in e.to_json().items() if k not in ("method", "id")}  # noqa: E731
        assert [strip(e) for e in rows["bare"]] == [strip(e) for e in rows["core"]]
    skipped = {(s["task"], s["seed"]) for s in m.header["skipped"]}
    assert skipped == {(c.task, s) for c in CELLS[1:3] for s in (1, 3)}
    # each round asks for exactly what a cell still lacks: 3 seeds, then 1 (seed 1 failed), then 1 (seed 3 failed)
    assert calls == [[0, 1, 2, 0, 1, 2], [3, 3], [4, 4]]


def test_seed_band_exhaustion_is_recorded():
    vp, _ = _fake_pass(set(range(0, 400, 2)))
    m = build_manifest("expert", ["bare"], [Cell("pick", None)], 5, m_a=None, validity="reference", validity_pass=vp,
                       seed_start=0, seed_stop=6)  # fmt: skip
    assert [e.seed for e in m.episodes] == [1, 3, 5]
    assert m.header["shortfall"] == {"pick/-": 2}


def test_methods_do_not_change_the_bare_lines():
    bare = _static(methods=("bare",))
    both = _static(methods=("bare", "core"))
    bare_lines = {e.id: e.line_hash for e in bare.episodes}
    assert {e.id: e.line_hash for e in both.episodes if e.method == "bare"} == bare_lines
    assert bare.hash != both.hash


def test_edited_manifest_is_refused(tmp_path):
    p = _static(episodes=1).write(tmp_path / "m.jsonl")
    lines = p.read_text().splitlines()
    lines[1] = lines[1].replace('"seed":0', '"seed":7')
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(ManifestError):
        Manifest.read(p)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(validity="sometimes"), "validity mode"),
        (dict(validity="reference"), "needs a validity pass"),
        (dict(episodes=0), ">= 1"),
    ],
)
def test_bad_build_arguments_say_what_is_wrong(kwargs, match):
    args = dict(validity="static", episodes=2) | kwargs
    with pytest.raises(ManifestError, match=match):
        build_manifest("expert", ["bare"], CELLS, args.pop("episodes"), m_a=M_A, **args)


def test_bad_cells_say_what_is_valid():
    with pytest.raises(ValueError, match="valid"):
        Cell("fold", None)
    with pytest.raises(ValueError, match="timing"):
        Cell("pick-push", None)


def test_cli_manifest_static_is_deterministic(tmp_path):
    """Same command, two fresh folders, two processes -> the same manifest bytes."""
    outs = []
    for name in ("a", "b"):
        cmd = [sys.executable, "-m", "corevla.cli", "eval", "--policy", "expert", "--pairs", "pick-push,stack-pick",
               "--timings", "shallow,deep", "--no-switch", "--episodes", "3", "--method", "bare,core",
               "--validity", "static", "--manifest-only", "--out", str(tmp_path / name)]  # fmt: skip
        subprocess.run(cmd, check=True, capture_output=True, timeout=120)
        outs.append((tmp_path / name / "manifest.jsonl").read_bytes())
    assert outs[0] == outs[1]
    m = Manifest.read(tmp_path / "a" / "manifest.jsonl")
    assert len(m.episodes) == (5 + 2 * 2) * 3 * 2


def test_bank_enters_the_recovery_lines_only(tmp_path):
    from corevla.bench.runner import _check_bank

    import shutil

    from corevla.policy.minivla.weights import STAND_IN

    bank = tmp_path / "bank.npz"
    shutil.copyfile(STAND_IN / "bank.npz", bank)
    plain = _static(methods=("bare", "core"))
    with_bank = _static(methods=("bare", "core"), bank=bank)
    for a, b in zip(plain.episodes, with_bank.episodes):
        if a.method == "bare":
            assert a.line_hash == b.line_hash and b.bank_hash is None
        else:
            assert a.bank_hash is None and b.bank_hash is not None and a.line_hash != b.line_hash
    assert with_bank.header["bank"] == str(bank)
    _check_bank(with_bank.episodes, bank)
    with pytest.raises(ManifestError, match="--bank"):
        _check_bank(with_bank.episodes, None)
    other = tmp_path / "other.npz"
    other.write_bytes(b"another bank")
    with pytest.raises(ManifestError, match="hash"):
        _check_bank(with_bank.episodes, other)
    with pytest.raises(ManifestError, match="without a detection bank"):
        _check_bank(plain.episodes, bank)
    fake = tmp_path / "fake.npz"  # bytes whose hash the lines want, but no bank: refused before any worker
    fake.write_bytes(b"not really a bank, but bytes to hash")
    with pytest.raises(ManifestError, match="fake.npz is not a readable .npz calibration bank"):
        _check_bank(_static(methods=("bare", "core"), bank=fake).episodes, fake)
