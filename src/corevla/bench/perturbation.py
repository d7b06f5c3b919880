"""Perturbed LangSwitch episodes: injection, validity, the clean reference, the phases.

Paper, Appendix "Perturbation Injection and Timing" (LIBERO part) and "Perturbation
Execution" (real xArm6), carried to LangSwitch by :mod:`corevla.envs.langswitch.perturb`.
One seed of a cell runs, in one worker:

1. the clean rollout (no perturbation) of the policy as CoRe queries it (K samples, the
   first executed): the arm configuration and object poses at every policy step are the
   *clean reference* of Eq. 4's unchanged-instruction case;
2. the perturbed episode of every method on the same seed. The bare episode decides
   validity: a seed whose perturbation never fires (the task finished first, the cube was
   never lifted, no admissible displacement or twist) or whose open gripper still holds
   the cube is skipped for every method alike.

An Arm Collision drives the arm through its twist over ``COLLISION_STEPS`` control steps in
place of the policy, then drops the chunk in flight, so that the next action is queried at
the knocked state; those steps are not counted as policy steps.

Phases (``measure_phases``) come from clean rollouts of successful episodes only: the
pre-contact phase is the earliest step at which the target first moves, the carry phase
the shortest time from lift-off (1 cm above spawn) to release. The collision's phase is the
policy's M_A (``corevla mincomp``).
"""

from __future__ import annotations

import json
import time
from datetime import date
from pathlib import Path

import numpy as np

from corevla.bench.episode import finish_record
from corevla.bench.tables import Table, split_method
from corevla.config import CoReConfig
from corevla.envs.langswitch import perturb as P
from corevla.envs.langswitch.env import GRIPPER_OPEN
from corevla.envs.langswitch.pairs import make_spec

# the bare policy queried as CoRe queries it (K samples, the first executed): its episode is
# CoRe's up to CoRe's first trigger, so bare-k8 vs core isolates what the recovery adds
BARE_AS_CORE = "bare-k8"
_LEGEND_IN = 1.6  # inches right of the timing panels for their shared legend
INJECTION_STREAM = 0x9E27  # the injection's own generator: default_rng([seed, INJECTION_STREAM])


def _q7(env) -> np.ndarray:
    return np.concatenate([env.qpos()[:6], [env.gripper_opening()]])


class _Recorder:
    """Wraps a controller: the configuration before every control step, and the target's
    first move, lift-off and release steps."""

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name

    def start(self, env, ins, seed):
        self.env, self.ins, self.qs, self.objects = env, ins, [], {}
        self.track = dict(first_move=None, lift=None, release=None)
        self.p0 = env.scene_state().objects[ins.color].position.copy()
        self.inner.start(env, ins, seed)

    def switch(self, ins):
        self.inner.switch(ins)

    def act(self):
        self.qs.append(_q7(self.env))
        for n, o in self.env.scene_state().objects.items():
            self.objects.setdefault(n, []).append(np.concatenate([o.position, o.quaternion]))
        return self.inner.act()

    def observe_step(self, env, step):
        p, t = env.scene_state().objects[self.ins.color].position, self.track
        if t["first_move"] is None and np.linalg.norm(p - self.p0) > P.MOVE_TOL:
            t["first_move"] = step + 1
        if t["lift"] is None:
            if p[2] > self.p0[2] + P.LIFT_HEIGHT:
                t["lift"] = step + 1
        elif t["release"] is None and not P.holding(env, self.ins):
            t["release"] = step + 1


def clean_rollout(env, controller, seed: int, skill: str) -> tuple[np.ndarray, dict[str, np.ndarray], dict]:
    """The unperturbed episode: q7 (6 joints + gripper) before every policy step [T, 7],
    every object's pose then (name -> [T, 7]: position, wxyz quaternion), and its record
    with the target's first-move, lift-off and release steps."""
    from corevla.bench.episode import run_episode

    rec_ctl = _Recorder(controller)
    rec = run_episode(env, rec_ctl, make_spec(seed, skill, None, None), method="clean-reference",
                      on_step=rec_ctl.observe_step)
    objects = {n: np.asarray(v, dtype=np.float64) for n, v in rec_ctl.objects.items()}
    return np.asarray(rec_ctl.qs, dtype=np.float64), objects, dict(rec, **rec_ctl.track)


def run_perturbed_episode(env, controller, spec: P.PerturbSpec, method: str = "bare",
                          clean_reference: tuple[np.ndarray, dict] | None = None, on_step=None) -> dict:
    """One perturbed episode; the cap counts policy control steps, recovery motions excluded.
    ``on_step(env, step)`` runs after every control step (as in ``run_episode``)."""
    t0 = time.perf_counter()
    ins = spec.old
    rec = dict(
        bench="langswitch-perturb", policy=controller.name, method=method, task=spec.task,
        family=P.FAMILIES[spec.family], perturbation=spec.family, timing=spec.timing, seed=spec.seed,
        instruction=ins.text, new_instruction=None, perturb_tick=spec.tick, perturb_step=None, perturb=None,
        valid=True, invalid_reason=None, success=False, steps=0,
    )  # fmt: skip
    try:
        env.reset(spec.seed, ins)
    except Exception as e:
        rec.update(valid=False, invalid_reason=f"scene construction failed: {e}", wall_s=time.perf_counter() - t0)
        return rec
    controller.start(env, ins, spec.seed)
    if clean_reference is not None and hasattr(controller, "set_clean_reference"):  # a method of one's own may not
        controller.set_clean_reference(*clean_reference)
    rng = np.random.default_rng([int(spec.seed), INJECTION_STREAM])
    fired, lift, hold, knock = False, None, 0, []
    step, policy_steps, last_a = -1, 0, None

    def invalid(reason):
        rec.update(valid=False, invalid_reason=reason)

    while policy_steps < spec.cap:
        step += 1
        recovering = getattr(controller, "in_recovery", False)
        if not fired and not recovering:
            info = None
            if spec.family in ("displace", "rearrange"):
                if policy_steps >= spec.tick or P.tcp_near_target(env, ins):
                    info = (P.displace if spec.family == "displace" else P.rearrange)(env, ins, rng)
                    if info is None:
                        invalid(f"no admissible displacement in {P.DISPLACE_ATTEMPTS} directions")
                        break
                    if "deferred" in info:
                        info = None
            elif spec.family == "collision":
                if policy_steps >= spec.tick:
                    info = P.collide(env, rng)
                    if info is None:
                        invalid(f"no admissible twist in {P.COLLISION_ATTEMPTS} draws")
                        break
                    q0, dq = np.asarray(info["q_from"]), np.asarray(info["twist"])
                    grip = float(last_a[6]) if last_a is not None else GRIPPER_OPEN
                    knock = [np.concatenate([q0 + dq * (i + 1) / P.COLLISION_STEPS, [grip]])
                             for i in range(P.COLLISION_STEPS)]
            else:
                if lift is None and P.lifted(env, ins):
                    lift = policy_steps
                if lift is not None and policy_steps >= lift + spec.tick:
                    if not P.holding(env, ins):
                        invalid("target not in the gripper at the drop tick")
                        break
                    info, hold = dict(object=ins.color, lift_step=lift), P.DROP_HOLD
            if info is not None:
                fired = True
                rec.update(perturb_step=policy_steps, perturb=info)
                if hasattr(controller, "perturbed"):
                    controller.perturbed()
        from_knock = bool(knock)
        if from_knock:  # the arm is driven through the twist; the policy is not queried meanwhile
            a = knock.pop(0)
            if not knock:  # the chunk in flight was planned for the path the arm was knocked off
                controller.interrupt()
        else:
            a = controller.act()
        if hold > 0:  # the fingers are held open whoever commands the arm
            a = np.array(a, dtype=np.float64)
            a[6] = GRIPPER_OPEN
            hold -= 1
        ok = env.step(a)
        last_a = a
        if spec.family == "drop" and fired and rec["perturb"].get("held_after") is None and hold == 0:
            rec["perturb"]["held_after"] = P.holding(env, ins)
            if rec["perturb"]["held_after"]:
                invalid("the open gripper still holds the target")
                break
        if from_knock and not knock:
            rec["perturb"]["tcp_after"] = [round(float(v), 4) for v in env.tcp_pose().p]
        # the cap counts policy control steps: neither recovery motions nor the knock
        if not from_knock and not getattr(controller, "in_recovery", False):
            policy_steps += 1
        rec["steps"] = step + 1
        if on_step is not None:
            on_step(env, step)
        if ok:
            if not fired:
                invalid("perturbation never fired: the task finished first")
            else:
                rec["success"] = True
            break
    else:
        if not fired:
            invalid("perturbation never fired: " + ("the target was never lifted" if spec.family == "drop"
                                                    else "the episode ended first"))
    return finish_record(rec, controller, t0)


def measure_phases(policy: str, episodes: int, seed_start: int, skills: list[str]) -> dict:
    """Pre-contact and carry phase lengths per skill over clean rollouts (successes only),
    merged into ``perturb_phases.json`` under the policy's name (the entry already naming
    the same checkpoint folder, if any: ``pairs.table_key``)."""
    from tqdm import tqdm

    from corevla.bench.controllers import make_controller
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.pairs import table_key

    env, ctl = LangSwitchEnv(), make_controller(policy)
    phases, rates = {}, {}
    with tqdm(total=episodes * len(skills), desc=f"phases {policy}", unit="ep") as bar:
        for skill in skills:
            ok = []
            for seed in range(seed_start, seed_start + episodes):
                _, _, r = clean_rollout(env, ctl, seed, skill)
                if r["success"]:
                    ok.append(r)
                bar.update(1)
            rates[skill] = len(ok) / episodes
            pre = [r["first_move"] for r in ok if r["first_move"] is not None]
            carry = [r["release"] - r["lift"] for r in ok if r["lift"] is not None and r["release"] is not None]
            phases[skill] = {k: int(min(v)) for k, v in (("pre_contact", pre), ("carry", carry)) if v}
    env.close()
    table = json.loads(P.PHASES_FILE.read_text()) if P.PHASES_FILE.exists() else {}
    policy = table_key(table, policy) or policy
    entry = table.get(policy, {})
    table[policy] = dict(phases={**entry.get("phases", {}), **phases},
                         success_rate={**entry.get("success_rate", {}), **rates}, episodes=episodes,
                         seeds=[seed_start, seed_start + episodes - 1], date=str(date.today()))
    P.PHASES_FILE.write_text(json.dumps(table, indent=2, sort_keys=True) + "\n")
    return table[policy]


# ------------------------------------------------------------------ the run and its table
def episode_id(policy: str, method: str, task: str, timing: str, seed: int) -> str:
    return f"langswitch-perturb/{policy}/{method}/{task}/{timing}/{seed}"


def run_seed(worker, task: dict) -> dict:
    """Worker side of one (cell, seed): the clean reference, then each method of the task
    (bare first when it is among them; its invalid episode ends the seed)."""
    from corevla.bench.runner import json_safe
    from corevla.runtime import cpu_capability

    policy, methods = task["policy"], task["methods"]
    spec = P.make_perturb_spec(task["seed"], task["task"], task["timing"], task["phases"])
    env = worker._env(task.get("camera_size", 128))
    # the clean reference is what CoRe's policy does unperturbed: K samples, sample 0 executed.
    # It depends on (skill, seed) only, not on the family or timing: run it once per worker.
    clean_ctl = worker._latent_controller(policy, CoReConfig().detection_samples)
    key = (policy, spec.skill, spec.seed, env.camera_size)
    if key not in worker.clean_references:
        q, objs, r = clean_rollout(env, clean_ctl, spec.seed, spec.skill)
        worker.clean_references[key] = (q, objs, dict(success=r["success"], steps=r["steps"]))
    clean_q, clean_objects, clean_rec = worker.clean_references[key]
    out = []
    for m in methods:
        if m == BARE_AS_CORE:
            ctl = clean_ctl
        else:
            ctl = worker._controller(policy, m, task.get("bank") if m != "bare" else None)
        clean = None if m in ("bare", BARE_AS_CORE) else (clean_q, clean_objects)
        rec = run_perturbed_episode(env, ctl, spec, m, clean_reference=clean)
        if rec["policy"] != policy:
            rec["policy_name"], rec["policy"] = rec["policy"], policy
        rec.update(episode_id=episode_id(policy, m, spec.task, spec.timing, spec.seed),
                   clean_success=clean_rec["success"], clean_steps=clean_rec["steps"], cpu_capability=cpu_capability())
        out.append(json_safe(rec))
        if m == "bare" and not rec["valid"]:
            break  # invalid for every method alike
    return {"records": out}


def check_methods(methods: list[str]) -> None:
    """Refuse an unknown method before any seed runs: ``bare``, ``bare-k8``, or a CoRe variant
    or method of one's own that :func:`corevla.bench.controllers.parse_method` accepts (its
    ValueError names the valid ones)."""
    from corevla.bench.controllers import parse_method

    for m in methods:
        if m != BARE_AS_CORE:
            try:
                parse_method(m)
            except ValueError as e:
                raise ValueError(f"{e}; or {BARE_AS_CORE} (the policy queried as CoRe queries it)") from None


def run_perturbation(policy: str, methods: list[str], tasks: list[str], timings: list[str], episodes: int, out,
                     workers: int = 1, bank=None, seed_start: int = 0, seed_stop: int = 400,
                     policy_server: str | None = None) -> list[dict]:
    """Scan seeds upward per cell until ``episodes`` are valid (bare decides), every method
    on each; resumable: records already in ``out/results.jsonl`` are kept and not rerun, so
    a method added later runs on the seeds already scanned. With ``policy_server``
    (``ws://host:port`` of ``corevla serve``) every method queries that server, and
    ``policy`` only names the records and keys the phase table."""
    from tqdm import tqdm

    from corevla.bench.controllers import check_policy
    from corevla.bench.runner import make_pool, readable_bank
    from corevla.bench.store import ResultStore

    if not methods or methods[0] != "bare":
        raise ValueError(f"methods must start with bare, whose episode decides validity (got {methods})")
    check_methods(methods)
    for t in tasks:
        P.parse_task(t)
    check_policy(policy, policy_server)
    if bank is not None:
        readable_bank(bank)
    phases = P.load_phases(policy)
    for t in tasks:  # fail now, not in a worker, when a phase is missing
        P.make_perturb_spec(seed_start, t, timings[0], phases)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = ResultStore(out / "results.jsonl")
    store.repair_tail()
    have = {r["episode_id"]: r for r in store.records()}
    cells = [(t, tm) for t in tasks for tm in timings]

    def bare_of(t, tm, s):
        return have.get(episode_id(policy, "bare", t, tm, s))

    def done(t, tm, s):  # every method stored, or bare invalid
        b = bare_of(t, tm, s)
        return b is not None and (not b["valid"] or all(episode_id(policy, m, t, tm, s) in have for m in methods))

    nxt = {c: seed_start for c in cells}
    pool = make_pool("local", workers, policy_server=policy_server)
    rounds = 0
    try:
        while True:
            batch = []
            for c in cells:
                valid = sum(1 for s in range(seed_start, nxt[c]) if (b := bare_of(*c, s)) is not None and b["valid"])
                need = episodes - valid
                while need > 0 and nxt[c] < seed_stop:
                    s = nxt[c]
                    nxt[c] += 1
                    if not done(*c, s):
                        todo = [m for m in methods if episode_id(policy, m, *c, s) not in have]
                        batch.append(dict(kind="perturbed", tid=f"{c[0]}/{c[1]}/{s}", policy=policy, methods=todo,
                                          task=c[0], timing=c[1], seed=s, phases=phases,
                                          bank=str(bank) if bank else None))
                        need -= 1
                    elif bare_of(*c, s)["valid"]:
                        need -= 1
            if not batch:
                break
            rounds += 1
            errors = []
            bar = tqdm(total=len(batch), desc=f"perturbed seeds, round {rounds}", unit="seed")

            def on_result(task, payload):
                for rec in payload["records"]:
                    have[rec["episode_id"]] = store.append(rec)
                bar.update(1)

            def on_error(task, tb):
                errors.append(f"{task['tid']}: {str(tb)[-600:]}")

            pool.map(batch, on_result, on_error)
            bar.close()
            if errors:
                raise RuntimeError(f"{len(errors)} seeds raised (nothing stored for them):\n" + "\n".join(errors[:5]))
    finally:
        pool.close()
    recs = list(have.values())
    write_outputs(out, recs, methods, tasks, timings)
    return recs


def paired_records(recs: list[dict], methods: list[str], task: str, timing: str) -> dict[str, list[dict]]:
    """Per method, its records on the seeds where every method's episode is valid."""
    by = {(r["method"], r["seed"]): r for r in recs if r["task"] == task and r["timing"] == timing}
    seeds = sorted({s for (m, s), r in by.items() if m == "bare" and r["valid"]})
    seeds = [s for s in seeds if all((m, s) in by and by[(m, s)]["valid"] for m in methods)]
    return {m: [by[(m, s)] for s in seeds] for m in methods}


def paired_success(recs: list[dict], methods: list[str], task: str, timing: str) -> dict[str, list[bool]]:
    """Per method, the outcomes on the seeds where every method's episode is valid."""
    return {m: [bool(r["success"]) for r in v] for m, v in paired_records(recs, methods, task, timing).items()}


def plot_timing(recs: list[dict], methods: list[str], tasks: list[str], timings: list[str], path) -> str:
    """Success per injection timing, one panel per family, one line per method (the
    paper's "Effect of injection timing" figure), over the paired seeds of every task."""
    from corevla.bench.plots import _PNG_META, _plt

    plt = _plt()
    fams = [f for f in P.FAMILIES if any(P.parse_task(t)[1] == f for t in tasks)]
    fig, axes = plt.subplots(1, len(fams), figsize=(4.2 * len(fams) + _LEGEND_IN, 3.4), squeeze=False)
    for ax, fam in zip(axes[0], fams):
        mine = [t for t in tasks if P.parse_task(t)[1] == fam]
        cells = {(t, tm): paired_success(recs, methods, t, tm) for t in mine for tm in timings}
        for m in methods:
            ys = []
            for tm in timings:
                ok = [x for t in mine for x in cells[(t, tm)][m]]
                ys.append(100.0 * sum(ok) / len(ok) if ok else np.nan)
            ax.plot(timings, ys, marker="o", label=m)
        ax.set_title(f"{P.FAMILIES[fam]} ({', '.join(P.parse_task(t)[0] for t in mine)})")
        ax.set_ylim(0, 100)
        ax.set_ylabel("success (%)")
        ax.grid(alpha=0.3)
    right = 1 - _LEGEND_IN / fig.get_figwidth()  # the legend right of the panels, where it hides no line
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="center left", bbox_to_anchor=(right, 0.5), fontsize=8,
               frameon=False)
    fig.tight_layout(rect=(0, 0, right, 1))
    fig.savefig(path, dpi=110, metadata=_PNG_META)
    plt.close(fig)
    return str(path)


def moved_by_perturbation(rec: dict) -> int | None:
    """How many cubes the perturbation itself moved off their place (None: not a move)."""
    p = rec.get("perturb") or {}
    if rec.get("perturbation") == "rearrange":
        return int(p.get("n_moved", 0))
    return 1 if rec.get("perturbation") == "displace" else None


def plot_restored(recs: list[dict], methods: list[str], tasks: list[str], timings: list[str], path) -> str:
    """Objects restored per episode, per family and recovery method, over the paired
    seeds, beside how many cubes the perturbation moved (minimal restoration, Eq. 7)."""
    from corevla.bench.plots import _PNG_META, _plt

    plt = _plt()
    fams = [f for f in P.FAMILIES if any(P.parse_task(t)[1] == f for t in tasks)]
    rec_methods = [m for m in methods if m not in ("bare", BARE_AS_CORE)]
    # the grey "moved" bar only where a family moves cubes (not Arm Collision, Grasp Failure)
    moves = any(moved_by_perturbation(r) is not None for r in recs if P.parse_task(r["task"])[1] in fams)
    bars = [None, *rec_methods] if moves else rec_methods
    width = 0.8 / len(bars)
    fig, ax = plt.subplots(figsize=(2.4 + 1.6 * len(fams), 3.8))
    for j, m in enumerate(bars):
        ys = []
        for fam in fams:
            eps = [e for t in tasks if P.parse_task(t)[1] == fam for tm in timings
                   for e in paired_records(recs, methods, t, tm)[m or methods[0]]]
            if m is None:
                moved = [moved_by_perturbation(e) for e in eps]
                ys.append(np.mean(moved) if eps and None not in moved else np.nan)
            else:
                ys.append(np.mean([e.get("n_restored", 0) for e in eps]) if eps else np.nan)
        ax.bar(np.arange(len(fams)) + (j - (len(bars) - 1) / 2) * width, ys, width,
               label="moved by the perturbation" if m is None else f"{m}: restored", color="0.75" if m is None else None)
    ax.set_xticks(np.arange(len(fams)), [P.FAMILIES[f] for f in fams])
    ax.set_ylabel("cubes per episode")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110, metadata=_PNG_META)
    plt.close(fig)
    return str(path)


def success_table(recs: list[dict], methods: list[str], tasks: list[str], timings: list[str]) -> Table:
    """Success (%) per task and timing, per method, over the seeds every method ran validly."""
    rows = []
    for t in tasks:
        by_timing = {tm: paired_success(recs, methods, t, tm) for tm in timings}  # one pairing per cell
        for m in methods:
            vals, cells = [], []
            for tm in timings:
                ok = by_timing[tm][m]
                vals.append(100.0 * sum(ok) / len(ok) if ok else float("nan"))
                cells.append(f"{vals[-1]:.0f} ({len(ok)})" if ok else "-")
            mean = np.nanmean(vals) if any(np.isfinite(vals)) else float("nan")
            rows.append([t, m, *cells, f"{mean:.1f}"])
    return Table("Post-perturbation success (%)", ["task", "method", *timings, "mean"], rows,
                 ["Paired seeds: a seed enters a cell when every method's episode on it is valid; (n) per cell."])


def recovery_table(recs: list[dict], methods: list[str], tasks: list[str], timings: list[str]) -> Table:
    """Per method over the paired episodes: success per family and overall, and for the
    recovery methods what the recoveries did (anchor before the perturbation, objects
    restored, triggers before the perturbation, planning time, post-handoff steps)."""
    fams = [f for f in P.FAMILIES if any(P.parse_task(t)[1] == f for t in tasks)]
    header = ["method", *(P.FAMILIES[f] for f in fams), "all", "episodes", "recoveries / ep",
              "anchored before the perturbation", "restored / ep", "triggers before the perturbation",
              "planning median s", "post-handoff steps"]
    rows = []
    for m in methods:
        eps, fam_ok = [], {f: [] for f in fams}
        for t in tasks:
            fam = P.parse_task(t)[1]
            for tm in timings:
                mine = paired_records(recs, methods, t, tm)[m]
                fam_ok[fam] += [bool(e["success"]) for e in mine]
                eps += mine
        rec = [x for e in eps for x in e.get("recoveries") or []]
        before = [x for e in eps for x in e.get("recoveries") or [] if x["anchor_step"] < (e["perturb_step"] or 0)]
        early = [x for e in eps for x in e.get("recoveries") or [] if x["trigger_step"] <= (e["perturb_step"] or 0)]
        ok = [e["success"] for e in eps]
        cells = [f"{100.0 * np.mean(v):.1f}" if v else "-" for v in fam_ok.values()]
        if m in ("bare", BARE_AS_CORE):
            extra = ["-"] * 6
        else:
            plan = [x["planning_s"] for x in rec]
            # the ablation's measure: control steps after the first trigger, recovery motion
            # excluded, over the successful episodes with a recovery
            post = [e["post_handoff_steps"] for e in eps
                    if e["success"] and e.get("recoveries") and e.get("post_handoff_steps") is not None]
            extra = [f"{len(rec) / max(len(eps), 1):.2f}", f"{len(before)} of {len(rec)}",
                     f"{sum(e.get('n_restored', 0) for e in eps) / max(len(eps), 1):.2f}", str(len(early)),
                     f"{np.median(plan):.2f}" if plan else "-", f"{np.mean(post):.1f}" if post else "-"]
        rows.append([m, *cells, f"{100.0 * np.mean(ok) if ok else float('nan'):.1f}", str(len(eps)), *extra])
    return Table("Per method, over the paired episodes", header, rows)


def _tables(recs: list[dict], methods: list[str], tasks: list[str], timings: list[str]) -> dict[str, Table]:
    return {"success": success_table(recs, methods, tasks, timings),
            "recoveries": recovery_table(recs, methods, tasks, timings)}


def _joined(tables: dict[str, Table]) -> str:
    return "\n".join(t.markdown() for t in tables.values())


def table_markdown(recs: list[dict], methods: list[str], tasks: list[str], timings: list[str]) -> str:
    """``table.md``: the success table, then the per-method summary."""
    return _joined(_tables(recs, methods, tasks, timings))


def store_contents(recs: list[dict]) -> tuple[list[str], list[str], list[str]]:
    """The methods, tasks and timings of a store. Methods: bare, bare-k8, then the recovery
    variants in the paper's order (core, core-no-subset, anchor-rollback, episode-reset),
    each before its suffixed forms (``core+tcp``...), ties in order of appearance."""
    from corevla.core import VARIANTS

    def rank(m: str) -> tuple[int, int]:
        if m in ("bare", BARE_AS_CORE):
            return (m != "bare", 0)
        base, flags = split_method(m)
        return (2 + (VARIANTS.index(base) if base in VARIANTS else len(VARIANTS)), len(flags))

    methods = sorted(dict.fromkeys(r["method"] for r in recs), key=rank)
    tasks = list(dict.fromkeys(r["task"] for r in recs))
    timings = [tm for tm in P.TIMINGS if any(r["timing"] == tm for r in recs)]
    return methods, tasks, timings


def write_outputs(out, recs: list[dict], methods: list[str], tasks: list[str], timings: list[str]) -> Path:
    """A run folder's tables (``table.md``; ``success`` and ``recoveries`` as .md and .csv),
    figures (``success_by_timing.png``, ``restored.png`` with a recovery method) and
    ``index.html``, the page that shows them. Returns the page."""
    from corevla.bench.report import perturbation_page

    out = Path(out)
    tables = _tables(recs, methods, tasks, timings)
    for stem, t in tables.items():
        (out / f"{stem}.md").write_text(t.markdown())
        (out / f"{stem}.csv").write_text(t.csv())
    (out / "table.md").write_text(_joined(tables))
    figures = {"success_by_timing": "Success per injection timing, per family (paired seeds)"}
    plot_timing(recs, methods, tasks, timings, out / "success_by_timing.png")
    if any(m not in ("bare", BARE_AS_CORE) for m in methods):
        plot_restored(recs, methods, tasks, timings, out / "restored.png")
        figures["restored"] = "Objects restored per episode, beside the cubes the perturbation moved"
    n_valid = sum(1 for r in recs if r["valid"])
    title = f"LangSwitch perturbations: {', '.join(tasks)}"
    page = out / "index.html"
    page.write_text(perturbation_page(title, tables, figures, len(recs), n_valid))
    return page
