"""``make demo``: one LangSwitch switch episode with the bundled policy, bare and with CoRe.

Both runs share the environment seed and the policy seed (10^6 + seed), so they are the
same episode until CoRe's first trigger. Written to ``OUT/``:

- ``side_by_side.mp4``: third-person view and the policy's two cameras, bare (left) and
  CoRe (right), with the active instruction and the phase (policy / recovering);
- ``recovery*_imagined.png`` / ``recovery*_probe_*.png``: the real anchor frame, then the
  synthesized observations the frozen policy was rolled out on (base row, wrist row);
- ``scores.png``: the suffix OOD score s_t against tau_k over the CoRe episode;
- ``bare.json``, ``core.json``: the two episode records; ``index.html`` links everything.

``corevla perturb demo`` (:func:`run_perturb_demo`) writes the same for one physically
perturbed episode (docs/perturbations.md).
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

DEMO_PAIR, DEMO_TIMING, DEMO_SEED = "place-push", "shallow", 2019  # docs/results.md, session 38: bare fails, CoRe recovers
PERTURB_DEMO = ("pick+displace", "mid", 0)  # results/perturb_s33_s47: bare and bare-k8 fail, CoRe recovers


def demo_policy(policy: str = "minivla", bank: str | Path | None = None) -> tuple[str, str, Path | None, str]:
    """(policy to load, its min_completion key, bank, note) for the demo and the end-to-end test:
    the bundled weights and bank when they ship, else the committed stand-in checkpoint
    (``weights.STAND_IN``, which misses issue 3's floors) with its bank, else nothing
    (bank None: show the scripted expert)."""
    from corevla.bench.controllers import default_bank
    from corevla.policy.minivla.weights import BUNDLED_BANK, STAND_IN, STAND_IN_KEY, WEIGHTS_FILE

    if policy != "minivla" or bank is not None:
        return policy, policy, Path(bank) if bank is not None else BUNDLED_BANK, ""
    if default_bank("minivla") is not None:  # the bundled weights and their bank ship
        return "minivla", "minivla", BUNDLED_BANK, ""
    bank_file = default_bank(str(STAND_IN))
    if (STAND_IN / WEIGHTS_FILE).is_file() and bank_file is not None:
        return (str(STAND_IN), STAND_IN_KEY, bank_file,
                f"The bundled weights do not ship yet (issue 3); this runs the stand-in {STAND_IN_KEY}, the best "
                "committed checkpoint (No-Switch 81 %: pick, place, pull and push 96-98 %, stack 18 %), with its "
                "detection bank.")
    return policy, policy, None, ""


def _frame(env, label: str, phase: str) -> np.ndarray:
    import cv2

    view = env.render_human()[..., :3]
    obs = env.observe()
    h = view.shape[0] // 2
    cams = [cv2.resize(obs.images[k], (h, h), interpolation=cv2.INTER_AREA) for k in ("base", "wrist")]
    frame = np.concatenate([view, np.concatenate(cams, 0)], 1).copy()
    color = (255, 200, 0) if phase != "policy" else (255, 255, 255)
    cv2.putText(frame, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(frame, phase, (6, 34), cv2.FONT_HERSHEY_SIMPLEX, 0.42, color, 1, cv2.LINE_AA)
    return frame


def _rollout(env, controller, spec, method: str, every: int, run=None):
    """``run`` (default: ``run_episode``) with a hook that keeps every ``every``-th frame."""
    from corevla.bench.episode import run_episode

    run = run or run_episode
    frames: list[np.ndarray] = []

    def hook(e, step):
        if step % every == 0:
            phase = "CoRe: recovering" if getattr(controller, "in_recovery", False) else "policy"
            frames.append(_frame(e, f"{method}  t={step:3d}  {e.instruction.text}", phase))

    rec = run(env, controller, spec, method=method, on_step=hook)
    frames.append(_frame(env, f"{method}  t={rec['steps']:3d}  success={rec['success']}", "end"))
    return rec, frames


def _side_by_side(a: list[np.ndarray], b: list[np.ndarray]) -> list[np.ndarray]:
    n = max(len(a), len(b))
    a = a + [a[-1]] * (n - len(a))
    b = b + [b[-1]] * (n - len(b))
    sep = np.full((a[0].shape[0], 6, 3), 40, np.uint8)
    return [np.concatenate([x, sep, y], 1) for x, y in zip(a, b)]


def _write_video(path: Path, frames: list[np.ndarray], every: int) -> None:
    import imageio.v2 as imageio

    block = 16  # H.264 macroblocks: pad here (black) rather than let imageio resize and warn
    h, w = frames[0].shape[:2]
    if h % block or w % block:
        frames = [np.pad(f, ((0, -h % block), (0, -w % block), (0, 0))) for f in frames]
    imageio.mimwrite(path, frames, fps=20 // every * 2, codec="libx264", quality=7, macro_block_size=block)


def _score_plot(core, spec, out: Path) -> Path | None:
    from corevla.detect.evaluate import EpisodeTrace, plot_scores

    detector = core.detector
    hist = detector.history
    if not hist:
        return None
    tr = EpisodeTrace(
        name=f"{spec.task} {spec.timing} seed {spec.seed} (CoRe)", kind=detector.kind,
        scores=np.array([r.score for r in hist]), thresholds=np.array([r.threshold for r in hist]),
        tasks=tuple(r.task for r in hist),
        switch_query=core.switch_query if core.switch_query is not None else core.perturb_query,
        events=tuple(r.event for r in hist if r.event is not None),
        event_label="switch" if core.switch_query is not None else "perturbation",
    )
    return plot_scores([tr], out / "scores.png")


def _write_outputs(out: Path, spec, core_ctl, bare: dict, core: dict, f_bare, f_core, every: int):
    """The side-by-side video, the score plot and both records; returns (plot, strips)."""
    for old in out.glob("*.mp4"):
        old.unlink()
    _write_video(out / "side_by_side.mp4", _side_by_side(f_bare, f_core), every)
    plot = _score_plot(core_ctl, spec, out)
    (out / "bare.json").write_text(json.dumps(bare, indent=2, default=str))
    (out / "core.json").write_text(json.dumps(core, indent=2, default=str))
    return plot, [f for r in core.get("recoveries", []) for f in r.get("frames", [])]


def _html(out: Path, spec, bare: dict, core: dict, strips: list[str], plot: Path | None, note: str = "",
          headline: str | None = None) -> Path:
    def cell(v):
        if v is None:  # a bare episode has no recovery fields
            return "&ndash;"
        return ("yes" if v else "no") if isinstance(v, bool) else html.escape(str(v))

    def row(k, label):
        return f"<tr><td>{label}</td><td>{cell(bare.get(k))}</td><td>{cell(core.get(k))}</td></tr>"

    recs = "".join(
        f"<li>trigger at control step {r['trigger_step']} (s_t={r['trigger_score']:.1f}); anchor step {r['anchor_step']} "
        f"({r['anchor_kind']}); imagined {r['rollout_ticks']} ticks, stop: {html.escape(r['rollout_stop'])}; "
        f"displaced {r['displaced']}, restored {r['restore']}; planning {r['planning_s']:.2f} s, "
        f"{r['physical_steps']} physical steps</li>"
        for r in core.get("recoveries", [])
    )
    imgs = "".join(f'<figure><img src="{s}" alt="{s}"><figcaption>{s}</figcaption></figure>' for s in strips)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>corevla demo</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto}} img,video{{max-width:100%}}
table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:3px 8px}}</style></head><body>
<h1>CoRe demo: {html.escape(spec.task)} ({html.escape(str(spec.timing))}), seed {spec.seed}</h1>
<p>{headline or f"Instruction <b>{html.escape(spec.old.text)}</b> switches to <b>{html.escape(spec.new.text)}</b> at "
     f"control step {spec.switch_tick}. Same frozen policy and seeds on both sides; left bare, right wrapped by CoRe."}</p>
{f"<p><i>{html.escape(note)}</i></p>" if note else ""}
<video src="side_by_side.mp4" controls loop muted autoplay></video>
<table><tr><th></th><th>bare</th><th>CoRe</th></tr>{row("success", "success")}{row("steps", "control steps")}
{row("n_recoveries", "recoveries")}{row("n_restored", "objects restored")}{row("planning_s", "planning s")}
{row("physical_s", "physical s")}</table>
<h2>Recoveries</h2><ul>{recs or "<li>none</li>"}</ul>
<h2>Detection score</h2>{'<img src="scores.png" alt="scores">' if plot else "<p>no queries</p>"}
<h2>Imagined continuations (first column: the real anchor frame)</h2>{imgs or "<p>none saved</p>"}
</body></html>"""
    path = out / "index.html"
    path.write_text(page)
    return path


def expert_demo(out: Path, pair: str, timing: str, seed: int, every: int = 3) -> Path:
    """The scripted expert through the same switch episode (it re-plans at the switch):
    what ``make demo`` shows while the bundled policy and its bank are not shipped."""
    from corevla.bench.controllers import ExpertController
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec

    out.mkdir(parents=True, exist_ok=True)
    spec = make_spec(seed, pair, timing, load_min_completion("expert"))
    env = LangSwitchEnv(camera_size=128, human_render=True)
    rec, frames = _rollout(env, ExpertController(), spec, "expert", every)
    env.close()
    _write_video(out / "side_by_side.mp4", frames, every)
    (out / "expert.json").write_text(json.dumps(rec, indent=2, default=str))
    page = (f'<!doctype html><html><head><meta charset="utf-8"><title>corevla demo</title></head><body>'
            f"<h1>LangSwitch {html.escape(pair)} ({html.escape(timing)}), seed {seed}: scripted expert</h1>"
            f"<p>{html.escape(spec.old.text)} &rarr; {html.escape(spec.new.text)} at step {spec.switch_tick}; "
            f"success: {rec['success']} in {rec['steps']} steps.</p>"
            f"<p>The bundled policy's weights and detection bank are not shipped yet (issue 3), so this demo shows "
            f"the scripted expert; with them it runs the policy bare and with CoRe side by side.</p>"
            f'<video src="side_by_side.mp4" controls loop muted autoplay style="max-width:100%"></video></body></html>')
    (out / "index.html").write_text(page)
    return out / "index.html"


def run_demo(out: Path, pair: str = DEMO_PAIR, timing: str = DEMO_TIMING, seed: int = DEMO_SEED,
             policy: str = "minivla", bank: str | Path | None = None, every: int = 3,
             policy_server: str | None = None) -> Path:
    from corevla.bench.controllers import PolicyController
    from corevla.bench.runner import worker_setup
    from corevla.core import CoReController
    from corevla.detect import load_bank
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import load_min_completion, make_spec
    from corevla.policy.registry import load_policy

    worker_setup()  # one torch thread, as an eval worker: both episodes are the eval's, bit for bit
    policy, key, bank_path, note = demo_policy(policy, bank)
    if bank_path is None:
        print("note: neither bundled minivla weights nor the stand-in checkpoint: showing the scripted expert")
        return expert_demo(out, pair, timing, seed, every)
    if note:
        print("note: " + note)
    if not bank_path.is_file():
        raise FileNotFoundError(f"no detection bank at {bank_path}: make one with `corevla calibrate --policy {policy}`")
    spec = make_spec(seed, pair, timing, load_min_completion(key))  # before any output: M_A may be unmeasured
    out.mkdir(parents=True, exist_ok=True)
    pol = load_policy(policy_server or policy)  # a ws:// address loads as a RemotePolicy
    env = LangSwitchEnv(camera_size=128, human_render=True)
    bare, f_bare = _rollout(env, PolicyController(pol), spec, "bare", every)
    core_ctl = CoReController(pol, load_bank(bank_path))
    core_ctl.frames_dir = out
    core, f_core = _rollout(env, core_ctl, spec, "core", every)
    env.close()
    plot, strips = _write_outputs(out, spec, core_ctl, bare, core, f_bare, f_core, every)
    return _html(out, spec, bare, core, strips, plot, note)


def run_perturb_demo(out: Path, task: str = PERTURB_DEMO[0], timing: str = PERTURB_DEMO[1],
                     seed: int = PERTURB_DEMO[2], policy: str = "minivla", bank: str | Path | None = None,
                     every: int = 3) -> Path:
    """One physically perturbed episode (docs/perturbations.md), the policy queried as CoRe
    queries it (bare-k8, left) and wrapped by CoRe (right): the same episode until CoRe's
    first trigger. Writes the side-by-side video, the imagined frames, the score plot, the
    two records and ``index.html`` to ``out``."""
    from functools import partial

    from corevla.bench.controllers import PolicyController
    from corevla.bench.perturbation import clean_rollout, run_perturbed_episode
    from corevla.bench.runner import worker_setup
    from corevla.core import CoReController
    from corevla.detect import load_bank
    from corevla.envs.langswitch import perturb as P
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.policy.registry import load_policy

    worker_setup()
    policy, key, bank_path, note = demo_policy(policy, bank)
    if bank_path is None or not Path(bank_path).is_file():
        raise FileNotFoundError(f"no detection bank for {policy}: make one with `corevla calibrate --policy {policy}`")
    spec = P.make_perturb_spec(seed, task, timing, P.load_phases(key))
    out.mkdir(parents=True, exist_ok=True)
    pol = load_policy(policy)
    core_ctl = CoReController(pol, load_bank(bank_path))
    env = LangSwitchEnv(camera_size=128, human_render=True)
    k8 = PolicyController(pol, samples=core_ctl.config.detection_samples)
    clean_q, clean_objects, _ = clean_rollout(env, k8, seed, spec.skill)
    bare, f_bare = _rollout(env, k8, spec, "bare-k8", every, run_perturbed_episode)
    core_ctl.frames_dir = out
    core, f_core = _rollout(env, core_ctl, spec, "core", every,
                            partial(run_perturbed_episode, clean_reference=(clean_q, clean_objects)))
    env.close()
    plot, strips = _write_outputs(out, spec, core_ctl, bare, core, f_bare, f_core, every)
    what = (f"the {P.FAMILIES[spec.family]} perturbation fires at policy step {bare['perturb_step']} "
            f"({html.escape(json.dumps(bare['perturb']))})")
    return _html(out, spec, bare, core, strips, plot, note, headline=f"Instruction <b>{html.escape(spec.old.text)}</b>; "
                 f"{what}. Left: the policy queried as CoRe queries it (K = 8, sample 0 executed); right: the same "
                 "policy wrapped by CoRe, which is told nothing of the perturbation.")
