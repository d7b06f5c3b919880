"""``--method FILE.py:FACTORY``: a recovery method of one's own runs on the manifest's
episodes beside the built-in ones (``examples/own_method.py``, re-query at the switch)."""

import json
from pathlib import Path

import pytest

from corevla.cli import main

pytestmark = pytest.mark.sim
ROOT = Path(__file__).resolve().parents[2]
OWN = str(ROOT / "examples" / "own_method.py") + ":make"


def test_an_own_method_runs_beside_bare_on_the_same_episode(tmp_path, capsys):
    from corevla.policy.minivla.weights import STAND_IN

    out = tmp_path / "run"
    assert main(["eval", "--policy", str(STAND_IN), "--method", f"bare,{OWN}", "--pairs", "place-push",
                 "--timings", "shallow", "--episodes", "1", "--seed-start", "2019", "--validity", "static",
                 "--no-progress", "--out", str(out)]) == 0
    recs = {r["method"]: r for r in map(json.loads, (out / "episodes.jsonl").read_text().splitlines())}
    assert set(recs) == {"bare", OWN}
    bare, own = recs["bare"], recs[OWN]
    assert bare["seed"] == own["seed"] == 2019 and bare["switch_tick"] == own["switch_tick"]
    # the chunk in flight at the switch is dropped: what was left of the 8-step chunk
    assert own["dropped_actions"] == (-own["switch_tick"]) % 8 > 0
    assert own["steps"] > own["switch_tick"] and "dropped_actions" not in bare
    assert OWN in capsys.readouterr().out  # the summary has a row for it


def test_an_own_method_that_cannot_be_loaded_is_refused_before_any_output(tmp_path):
    from corevla.policy.minivla.weights import STAND_IN

    with pytest.raises(SystemExit, match=r"corevla eval: method factory 'nope.py:make' cannot be loaded: "
                                         r"method factory file .*nope.py does not exist"):
        main(["eval", "--policy", str(STAND_IN), "--method", "bare,nope.py:make", "--pairs", "place-push",
              "--episodes", "1", "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out").exists()


def test_a_factory_result_lacking_controller_members_is_named(tmp_path):
    from corevla.bench.controllers import make_controller
    from corevla.policy.minivla.weights import STAND_IN

    (tmp_path / "half.py").write_text("class Half:\n    name = 'half'\n    def act(self):\n        pass\n\n"
                                      "def make(policy, bank=None):\n    return Half()\n")
    with pytest.raises(TypeError, match=r"returned a Half, which lacks interrupt, start, switch of "
                                        r"corevla.bench.controllers.Controller"):
        make_controller(str(STAND_IN), f"{tmp_path / 'half.py'}:make")
