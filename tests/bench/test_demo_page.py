"""The demo's one-page report, from hand-made episode records."""

from types import SimpleNamespace

from corevla.bench.demo import _html


def test_demo_page_shows_both_sides_and_dashes_where_bare_has_no_recovery(tmp_path):
    spec = SimpleNamespace(task="place-push", timing="shallow", seed=7, switch_tick=38,
                           old=SimpleNamespace(text="put the <b>yellow</b> cube into the right bin"),
                           new=SimpleNamespace(text="slide the yellow cube forward"))
    bare = {"success": False, "steps": 600}
    rec = {"trigger_step": 57, "trigger_score": 25.7, "anchor_step": 1, "anchor_kind": "start", "rollout_ticks": 7,
           "rollout_stop": "contact", "displaced": ["yellow"], "restore": ["yellow"], "planning_s": 0.671,
           "physical_steps": 140}
    core = {"success": True, "steps": 210, "n_recoveries": 1, "n_restored": 1, "planning_s": 0.67,
            "physical_s": 7.0, "recoveries": [rec]}
    page = _html(tmp_path, spec, bare, core, ["recovery0_imagined.png"], tmp_path / "scores.png").read_text()
    assert "<tr><td>success</td><td>no</td><td>yes</td></tr>" in page
    assert "<tr><td>recoveries</td><td>&ndash;</td><td>1</td></tr>" in page
    assert "None" not in page
    assert "switches to <b>slide the yellow cube forward</b> at control step 38" in page
    assert "&lt;b&gt;yellow&lt;/b&gt;" in page  # instruction text is escaped
    assert "trigger at control step 57 (s_t=25.7)" in page and "planning 0.67 s, 140 physical steps" in page
    assert '<img src="scores.png"' in page and 'src="recovery0_imagined.png"' in page
