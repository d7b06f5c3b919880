"""Scripted-expert demonstrations of the five base skills, written as a LeRobot v3 dataset.

Paper, Appendix "LangSwitch": demonstrations are clean, forward-progressing scripted
executions at 20 fps with both camera images, the 7-D state and the 7-D action, and the
instruction string. "Clean" here: the expert succeeds in its first attempt with no
planning failure or retry; other seeds are rejected (and remembered, so a rerun does not
try them again). Per skill, the kept episodes are the first N clean seeds upward from
``seed_start`` whatever the number of workers.

**Takeover episodes** (``takeover_policy``): a DAgger-style variant (Ross et al. 2011;
"expert takeover" as in HG-DAgger). The policy runs for a number of queries drawn from
the seed, then the scripted expert, which starts from whatever state the scene is in,
takes over; only the expert's frames are recorded, and only when it succeeds cleanly.
They label the states the policy itself reaches (a missed grasp, a cube knocked aside)
with how the expert recovers from them; a behaviour-cloned policy never sees those in
clean demonstrations.

**Fork snippets** (``fork_every``): per-query DAgger labels (Ross et al. 2011) in place of one
takeover per episode. The policy runs the whole episode; before every ``fork_every``-th of
its queries the simulator state is saved, a fresh scripted expert plans from that state and
runs ``fork_length`` steps, which are recorded as one short episode, and the state is
restored (``LangSwitchEnv.snapshot``) so that the policy goes on from where it was. One
rollout labels many of the policy's own states, where a takeover labels one. A snippet
whose expert reports a failure is dropped. A snippet cut off at ``fork_length`` did not end
there, so training draws only its frames whose chunk lies inside it (minivla data.py).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from corevla.envs.langswitch.instructions import SKILLS
from corevla.runtime import guarded_worker_init, prepare_simulator, raise_worker_error

if TYPE_CHECKING:
    from corevla.envs.langswitch.object_masks import FrameMasks

SEED_START = 100_000  # disjoint from the test band (0-400) and the bank seeds (0-500)
EPISODE_ID_STRIDE = 1_000_000
FORK_STRIDE = 1_000  # fork snippet ids: a rollout's episode id x 1000 + the query forked at
CAP = 600
REJECTED_FILE = "corevla_rejected.jsonl"


def episode_id(skill: str, seed: int) -> int:
    return SKILLS.index(skill) * EPISODE_ID_STRIDE + (seed - SEED_START) % EPISODE_ID_STRIDE


def takeover_query(seed: int, max_query: int, min_query: int = 1) -> int:
    """Policy queries before the expert takes over a takeover episode: min_query..max_query,
    drawn from the seed (with min_query = 1 the same draw as before min_query existed)."""
    if not 1 <= min_query <= max_query:
        raise ValueError(f"takeover queries must satisfy 1 <= min <= max, got {min_query}..{max_query}")
    return int(np.random.default_rng([seed, 7]).integers(min_query, max_query + 1))


def record_episode(
    env, planner, skill: str, seed: int, cap: int = CAP, policy=None, max_query: int = 0, masks: bool = False,
    min_query: int = 1, pyramid_face: str = "towards",
) -> tuple[dict | None, str, str, FrameMasks | None]:
    """Roll the expert out with rendering at every control step.

    With ``policy``, the policy first runs for ``takeover_query(seed, max_query, min_query)`` queries
    (not recorded), then the expert takes over from that state. ``masks``: also the named
    objects' per-frame masks (object_masks.py). ``pyramid_face``: where the expert puts a
    pyramid's second base (expert.PYRAMID_FACES). Returns (frames or None when rejected,
    instruction text, reason, masks or None).
    """
    from corevla.envs.langswitch.expert import ScriptedExpert, pyramid_face_hint
    from corevla.envs.langswitch.object_masks import FrameMasks
    from corevla.envs.langswitch.pairs import draw_instructions

    ins = draw_instructions(seed, skill)[0]
    env.reset(seed, ins)
    if policy is not None:
        from corevla.bench.controllers import PolicyController

        ctrl = PolicyController(policy)
        ctrl.start(env, ins, seed)
        for _ in range(takeover_query(seed, max_query, min_query) * ctrl.n_exec):
            if env.step(ctrl.act()):
                return None, ins.text, "the policy succeeded before the takeover", None
    expert = ScriptedExpert(env, ins, planner, attempts=1, face_hint=pyramid_face_hint(pyramid_face))
    fm = FrameMasks(ins) if masks else None
    frames, succeeded = _expert_frames(env, expert, cap, fm)
    if expert.failures:
        return None, ins.text, "expert failure: " + "; ".join(expert.failures), None
    if not succeeded:
        return None, ins.text, f"no success within {cap} steps", None
    return frames, ins.text, "", fm


def _expert_frames(env, expert, steps: int, fm: FrameMasks | None) -> tuple[dict, bool]:
    """Run ``expert`` for up to ``steps`` control steps, rendering both cameras at each
    (and adding ``fm``'s masks); it stops early at success or at an expert failure
    (``expert.failures``). Returns (the frames in the dataset's columns, succeeded)."""
    cols: dict[str, list] = {"base": [], "wrist": [], "state": [], "action": []}
    succeeded = False
    for _ in range(steps):
        obs = env.observe(with_frames=fm is not None)
        a = next(expert)
        if fm is not None:
            fm.add(obs, expert.prims.handling)
        for k, v in (("base", obs.images["base"]), ("wrist", obs.images["wrist"]), ("state", obs.state), ("action", a)):
            cols[k].append(v)
        if env.step(a):
            succeeded = True
            break
        if expert.failures:
            break
    frames = {
        "observation.images.base": np.stack(cols["base"]),
        "observation.images.wrist": np.stack(cols["wrist"]),
        "observation.state": np.stack(cols["state"]).astype(np.float32),
        "action": np.stack(cols["action"]).astype(np.float32),
    }
    return frames, succeeded


def record_fork_snippets(
    env, planner, skill: str, seed: int, policy, every: int, length: int, max_query: int, masks: bool = False,
    min_query: int = 1, sticky: bool = False, pyramid_face: str = "towards",
) -> tuple[list[tuple[int, dict, FrameMasks | None]], str, str]:
    """The policy runs up to ``max_query`` queries (or to success) from the seed's scene;
    before queries ``min_query - 1``, ``min_query - 1 + every``, ... a ``length``-step expert
    snippet is recorded from a snapshot and undone (module docstring). ``sticky``: every
    fork's expert sends a pyramid's second base to the face chosen at the reset scene
    (``ScriptedExpert.base_face``), so that the forks of one rollout agree; a ``pyramid_face``
    other than "towards" fixes that face for every fork anyway. Returns ([(query, frames, masks
    or None)], instruction text, reason when there are none)."""
    from corevla.bench.controllers import PolicyController
    from corevla.envs.langswitch.expert import ScriptedExpert, pyramid_face_hint
    from corevla.envs.langswitch.object_masks import FrameMasks
    from corevla.envs.langswitch.pairs import draw_instructions

    if every < 1 or length < 1:
        raise ValueError(f"fork_every and fork_length must be >= 1, got {every} and {length}")
    ins = draw_instructions(seed, skill)[0]
    env.reset(seed, ins)
    hint = pyramid_face_hint(pyramid_face)
    if hint is None and sticky and skill == "stack":
        hint = ScriptedExpert(env, ins, planner).base_face()
    ctrl = PolicyController(policy)
    ctrl.start(env, ins, seed)
    snippets, failures = [], []
    for q in range(max_query):
        if q >= min_query - 1 and (q - min_query + 1) % every == 0:
            snap = env.snapshot()
            expert = ScriptedExpert(env, ins, planner, attempts=1, face_hint=hint)
            fm = FrameMasks(ins) if masks else None
            frames, _ = _expert_frames(env, expert, length, fm)
            if expert.failures:
                failures.append(f"query {q}: " + "; ".join(expert.failures))
            else:
                snippets.append((q, frames, fm))
            env.restore(snap)
        if any(env.step(ctrl.act()) for _ in range(ctrl.n_exec)):
            break
    reason = "" if snippets else ("expert failures: " + " | ".join(failures[:3]) if failures else "no fork point reached")
    return snippets, ins.text, reason


# ---------------------------------------------------------------- workers
_W: dict = {}


@contextmanager
def recording_lock(staging: Path) -> Iterator[None]:
    """Hold an exclusive lock (``flock``) on ``staging/recorder.lock`` for the ``with`` block:
    a second recorder into the same dataset would repeat its seeds."""
    import fcntl

    with open(staging / "recorder.lock", "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise RuntimeError(f"{staging.parent} is being recorded by {holder}; wait for that run or stop it "
                               "(what it has recorded is kept, and a rerun of the same command resumes)") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()}")
        f.flush()
        yield  # closing the file releases the lock


def _init_worker(root: str, camera_size: int, takeover_policy: str | None = None, max_query: int = 0,
                 masks: bool = False, min_query: int = 1, fork: tuple[int, int, bool] | None = None,
                 pyramid_face: str = "towards") -> None:
    import torch

    torch.set_num_threads(1)
    from corevla.data import DatasetWriter, langswitch_features
    from corevla.envs.langswitch.env import LangSwitchEnv
    from corevla.envs.langswitch.planner import Planner

    env = LangSwitchEnv(camera_size=camera_size)
    policy = None
    if takeover_policy is not None:
        from corevla.policy.registry import load_policy

        policy = load_policy(takeover_policy)
    _W.update(
        env=env,
        planner=Planner(env),
        writer=DatasetWriter(root, langswitch_features(camera_size, camera_size), 20, "xarm6"),
        policy=policy,
        max_query=max_query,
        min_query=min_query,
        root=Path(root),
        masks=masks,
        fork=fork,
        pyramid_face=pyramid_face,
    )


def _work(job: tuple[str, int]) -> tuple[str, int, bool, str, int]:
    raise_worker_error()
    skill, seed = job
    pol = _W["policy"]
    if _W["fork"] is not None:
        return _work_forks(skill, seed)
    frames, text, reason, fm = record_episode(_W["env"], _W["planner"], skill, seed, policy=pol,
                                              max_query=_W["max_query"], masks=_W["masks"],
                                              min_query=_W["min_query"], pyramid_face=_W["pyramid_face"])
    if frames is None:
        return skill, seed, False, reason, 0
    if fm is not None:  # before the episode: an episode is never without its masks
        from corevla.envs.langswitch.object_masks import part_path

        fm.save(part_path(_W["root"], skill, seed))
    extra = dict(skill=skill, seed=seed, pyramid_face=_W["pyramid_face"])
    if pol is not None:
        extra.update(takeover_policy=pol.metadata.name, takeover_query=takeover_query(seed, _W["max_query"], _W["min_query"]))
    _W["writer"].add_episode(frames, text, episode_id=episode_id(skill, seed), extra=extra)
    return skill, seed, True, "", len(frames["action"])


def fork_episode_id(skill: str, seed: int, query: int) -> int:
    """Dataset episode index of the snippet forked before ``query`` of a seed's rollout."""
    return episode_id(skill, seed) * FORK_STRIDE + query


def _work_forks(skill: str, seed: int) -> tuple[str, int, bool, str, int]:
    every, length, sticky = _W["fork"]
    snippets, text, reason = record_fork_snippets(
        _W["env"], _W["planner"], skill, seed, _W["policy"], every, length, _W["max_query"],
        masks=_W["masks"], min_query=_W["min_query"], sticky=sticky, pyramid_face=_W["pyramid_face"])
    from corevla.envs.langswitch.object_masks import part_path

    n = 0
    for q, frames, fm in snippets:
        if fm is not None:
            fm.save(part_path(_W["root"], skill, seed, fork=q))
        extra = dict(skill=skill, seed=seed, takeover_policy=_W["policy"].metadata.name, fork_query=q,
                     fork_length=length, fork_sticky=sticky, pyramid_face=_W["pyramid_face"])
        _W["writer"].add_episode(frames, text, episode_id=fork_episode_id(skill, seed, q), extra=extra)
        n += len(frames["action"])
    return skill, seed, bool(snippets), reason, n


def record_dataset(
    out: Path,
    episodes_per_skill: int,
    skills: list[str] | None = None,
    workers: int = 1,
    seed_start: int = SEED_START,
    camera_size: int = 128,
    consolidate: bool = True,
    takeover_policy: str | None = None,
    takeover_max_query: int = 30,
    object_masks: bool = False,
    takeover_min_query: int = 1,
    fork_every: int = 0,
    fork_length: int = 32,
    fork_sticky: bool = False,
    pyramid_face: str = "towards",
) -> dict:
    """Record (or resume recording) demonstrations into ``out``; returns counts per skill.

    takeover_policy: record takeover episodes instead (see the module docstring): the
    policy (a name or checkpoint path) runs ``takeover_min_query``..``takeover_max_query``
    queries first (a later minimum aims the expert's labels at the task's later stages).
    object_masks: also record the named objects' per-frame masks of every new episode
    (``object_masks.FrameMasks``; joined into ``DIR/object_masks.npz`` by
    ``object_masks.write_object_masks``).
    fork_every: with ``takeover_policy``, record fork snippets of ``fork_length`` steps
    before every ``fork_every``-th query instead (module docstring); an episode counted is
    one policy rollout with at least one snippet; ``fork_sticky``: see
    :func:`record_fork_snippets`. pyramid_face: where the expert puts a pyramid's second base
    (expert.PYRAMID_FACES; recorded in every episode's metadata)."""
    if fork_every and takeover_policy is None:
        raise ValueError("fork snippets label a policy's states: give takeover_policy too")
    if fork_every < 0 or fork_length < 1:
        raise ValueError(f"fork_every must be >= 0 and fork_length >= 1, got {fork_every} and {fork_length}")
    if fork_every and takeover_max_query >= FORK_STRIDE:
        raise ValueError(f"fork snippets need takeover_max_query < {FORK_STRIDE} (episode ids), got {takeover_max_query}")
    if takeover_policy is not None:
        takeover_query(0, takeover_max_query, takeover_min_query)  # a bad range fails here, before any worker
    from corevla.envs.langswitch.expert import pyramid_face_hint

    pyramid_face_hint(pyramid_face)  # an unknown rule fails here too
    from corevla.data import DatasetWriter, langswitch_features
    from corevla.data import consolidate as consolidate_dataset

    skills = list(skills or SKILLS)
    for s in skills:
        if s not in SKILLS:
            raise ValueError(f"unknown skill {s!r}; valid skills: {', '.join(SKILLS)}")
    prepare_simulator()  # a missing driver or robot file fails here, before any worker starts
    out.mkdir(parents=True, exist_ok=True)
    writer = DatasetWriter(out, langswitch_features(camera_size, camera_size), 20, "xarm6")
    with recording_lock(writer.staging):
        rejected_path = out / REJECTED_FILE
        rejected = set()
        if rejected_path.exists():
            for line in rejected_path.read_text().splitlines():
                if line.strip():
                    r = json.loads(line)
                    rejected.add((r["skill"], r["seed"]))
        done = set(writer.finished_ids())
        if fork_every:  # a rollout is done when any of its snippets is
            done = {i // FORK_STRIDE for i in done}
        next_seed = {s: seed_start for s in skills}
        clean = {s: 0 for s in skills}

        def plan_round() -> list[tuple[str, int]]:
            """Next seeds to try, skills interleaved so a partial run covers all of them."""
            per_skill: dict[str, list[tuple[str, int]]] = {s: [] for s in skills}
            for s in skills:
                need = episodes_per_skill - clean[s]
                while need > 0 and next_seed[s] < seed_start + 50 * episodes_per_skill:
                    seed = next_seed[s]
                    next_seed[s] += 1
                    if episode_id(s, seed) in done:  # recorded by an earlier run
                        clean[s] += 1
                        need -= 1
                        bar.update(1)
                    elif (s, seed) not in rejected:
                        per_skill[s].append((s, seed))
                        need -= 1
            jobs = []
            for k in range(max(map(len, per_skill.values()), default=0)):
                jobs += [per_skill[s][k] for s in skills if k < len(per_skill[s])]
            return jobs

        bar = tqdm(total=episodes_per_skill * len(skills), desc="demos", unit="ep", dynamic_ncols=True)
        jobs = plan_round()
        ctx = mp.get_context("spawn")
        init = (str(out), camera_size, takeover_policy, takeover_max_query, object_masks, takeover_min_query,
                (fork_every, fork_length, fork_sticky) if fork_every else None, pyramid_face)
        pool = ctx.Pool(workers, initializer=guarded_worker_init, initargs=(_init_worker, *init)) if workers > 1 else None
        if pool is None:
            _init_worker(*init)
        n_frames = 0
        try:
            while jobs:
                results = pool.imap_unordered(_work, jobs) if pool else map(_work, jobs)
                for skill, seed, ok, reason, n in results:
                    if ok:
                        clean[skill] += 1
                        n_frames += n
                        bar.update(1)
                    else:
                        with open(rejected_path, "a") as f:
                            f.write(json.dumps(dict(skill=skill, seed=seed, reason=reason)) + "\n")
                            f.flush()
                            os.fsync(f.fileno())
                    bar.set_postfix(frames=n_frames)
                jobs = plan_round()
        finally:
            bar.close()
            if pool is not None:
                pool.close()
                pool.join()
            elif _W:
                _W.pop("env").close()
                _W.clear()
        short = {s: clean[s] for s in skills if clean[s] < episodes_per_skill}
        if short:
            raise RuntimeError(f"not enough clean episodes within the seed budget: {short}")
        if consolidate:
            consolidate_dataset(out)
        return clean
