"""Run manifest episodes on local worker processes or on Ray, into the results store.

* ``local`` (default): ``workers`` spawned processes; each sets torch threads = 1, builds
  its simulator env and its controllers once and then runs one episode at a time. The
  parent process hands out episodes, is the store's only writer, and restarts a worker
  that dies (its episode is handed out again; an episode that kills two workers is
  reported and left for a later rerun).
* ``ray``: the same worker as a Ray actor (one CPU each). Without ``address`` a
  single-node Ray cluster is started on this machine; ``address`` joins an existing one
  (``auto``, ``ray://head:10001``), whose nodes need corevla installed.

Both run the same code per episode (:class:`EpisodeWorker`), so results do not depend on
the backend or the number of workers. The policy runs in-process in every worker, or in
one shared policy server (``policy_server="ws://host:port"``, see ``corevla serve``).
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import json
import multiprocessing as mp
import os
import queue
import signal
import sys
import time
import traceback
from collections import Counter, deque
from collections.abc import Callable, Iterable
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from corevla.bench.manifest import (
    POLICY_SEED_OFFSET,
    Candidate,
    Manifest,
    ManifestEpisode,
    ManifestError,
    ValidityPass,
    file_digest,
)
from corevla.bench.store import ResultStore, StoreError  # noqa: F401  (re-exported)
from corevla.config import CoReConfig
from corevla.runtime import PORTABLE_ISA, SERIAL_BLAS, cpu_capability, pin_cpu_isa

BACKENDS = ("local", "ray")
MAX_CRASHES_PER_TASK = 2
RAY_VERSION = "2.60.0"  # the version this runner was tested with


def say(msg: str) -> None:
    """A message to stderr that does not break the progress bar."""
    tqdm.write(msg, file=sys.stderr)


class RunError(RuntimeError):
    """Some episodes raised or kept killing workers; they are not in the store."""


# ============================================================== worker side
class _PrefixController:
    """A reference controller run up to the switch tick only (the validity pass).

    Before the switch it is the wrapped controller; the switch is not passed on, and the
    one control step that :func:`run_episode` takes after it repeats the last action, so
    the prefix costs no post-switch planning.
    """

    def __init__(self, inner):
        self.inner, self.name = inner, inner.name
        self.switched, self.last = False, None

    def start(self, env, instruction, seed):
        self.switched, self.last = False, None
        self.inner.start(env, instruction, seed)

    def switch(self, instruction):
        self.switched = True

    def act(self):
        if not self.switched or self.last is None:
            self.last = self.inner.act()
        return self.last


def make_method_controller(policy: str, method: str, policy_server: str | None = None, bank: str | None = None):
    """The controller of ``method`` around ``policy`` (``bare``: the policy alone). With
    ``policy_server`` (``ws://host:port`` of ``corevla serve``) every method queries that
    server instead of loading ``policy``, which then only names the records; the scripted
    expert always runs here."""
    from corevla.bench import controllers

    if policy_server and policy != "expert":
        from corevla.policy.remote import RemotePolicy

        return controllers.make_controller(RemotePolicy(policy_server), method=method, bank=bank)
    return controllers.make_controller(policy, method=method, bank=bank)


class EpisodeWorker:
    """Runs manifest episodes and validity probes; builds env and controllers once."""

    def __init__(self, policy_server: str | None = None):
        self.policy_server = policy_server
        self.env = None
        self.controllers: dict[tuple[str, str], object] = {}
        # perturbed seeds' clean rollouts, by (policy, skill, seed, camera size) (bench.perturbation)
        self.clean_references: dict[tuple, tuple] = {}

    def _env(self, camera_size: int):
        if self.env is None or self.env.camera_size != camera_size:
            from corevla.envs.langswitch.env import LangSwitchEnv

            if self.env is not None:
                self.env.close()
            self.env = LangSwitchEnv(camera_size=camera_size)
        return self.env

    def _controller(self, policy: str, method: str, bank: str | None = None):
        key = (policy, method, bank)
        if key not in self.controllers:
            ctl = make_method_controller(policy, method, self.policy_server, bank)
            offset = getattr(ctl, "POLICY_SEED_OFFSET", POLICY_SEED_OFFSET)
            if offset != POLICY_SEED_OFFSET:
                raise ValueError(f"controller seeds its policy with {offset} + seed, the manifest with {POLICY_SEED_OFFSET} + seed")
            self.controllers[key] = ctl
        return self.controllers[key]

    def _latent_controller(self, policy: str, samples: int):
        """The bare policy with K samples per query (it executes sample 0) recording the
        suffix latents, for offline detection studies (``corevla eval --record-latents``)."""
        key = (policy, f"bare+latents{samples}", None)
        if key not in self.controllers:
            from corevla.bench.controllers import PolicyController
            from corevla.policy.registry import load_policy

            if self.policy_server:
                from corevla.policy.remote import RemotePolicy

                pol = RemotePolicy(self.policy_server)
            else:
                pol = load_policy(policy)
            self.controllers[key] = PolicyController(pol, samples=samples, record_latents=True)
        return self.controllers[key]

    def run(self, task: dict) -> dict:
        from corevla.bench.episode import run_episode

        if task["kind"] == "episode":
            ep = ManifestEpisode.from_json(task["line"])
            spec = ep.spec()
            bank = task.get("bank") if ep.method != "bare" else None
            latents_dir = task.get("latents") if ep.method == "bare" and ep.policy != "expert" else None
            if latents_dir:
                ctl = self._latent_controller(ep.policy, int(task.get("samples", 8)))
            else:
                ctl = self._controller(ep.policy, ep.method, bank)
            frames = None
            if task.get("frames") and hasattr(ctl, "frames_dir"):
                frames = Path(task["frames"]) / episode_key(ep.id)
                ctl.frames_dir = frames
            rec = run_episode(self._env(ep.camera_size), ctl, spec, method=ep.method)
            if frames is not None:
                ctl.frames_dir = None
                if frames.is_dir():
                    rec["frames_dir"] = f"frames/{frames.name}"
            if latents_dir:
                rec["latents_file"] = save_latents(Path(latents_dir), ep, ctl, spec)
                rec["samples"] = ctl.samples
            if rec["policy"] != ep.policy:  # e.g. a checkpoint folder whose policy calls itself "pi0"
                rec["policy_name"], rec["policy"] = rec["policy"], ep.policy
            rec.update(episode_id=ep.id, policy_seed=ep.policy_seed, config_hash=ep.config_hash, camera_size=ep.camera_size,
                       cpu_capability=cpu_capability())
            return json_safe(rec)
        if task["kind"] == "probe":
            c = Candidate(**task["candidate"])
            spec = _probe_spec(c)
            ctl = _PrefixController(self._controller(c.reference, "bare"))
            rec = run_episode(self._env(c.camera_size), ctl, spec, method="validity-pass")
            return dict(
                episode_id=c.key, reference=c.reference, task=c.task, timing=c.timing, seed=c.seed,
                switch_tick=c.switch_tick, valid=rec["valid"], invalid_reason=rec["invalid_reason"], steps=rec["steps"],
            )  # fmt: skip
        if task["kind"] == "perturbed":
            from corevla.bench.perturbation import run_seed

            return run_seed(self, task)
        raise ValueError(f"unknown task kind {task['kind']!r}")

    def close(self):
        if self.env is not None:
            self.env.close()
            self.env = None


def episode_key(episode_id: str) -> str:
    """A file-name-safe key of an episode id (latents and frames of that episode)."""
    return hashlib.blake2b(episode_id.encode(), digest_size=10).hexdigest()


def save_latents(folder: Path, ep: "ManifestEpisode", ctl, spec) -> str:
    """Write one episode's per-query suffix latents [T, K, D], the task of each query's
    instruction and the first query under the switched instruction to FOLDER/<id>.npz
    (atomically: a killed worker leaves no half file). Returns the file name."""
    folder.mkdir(parents=True, exist_ok=True)
    name = episode_key(ep.id) + ".npz"
    new = spec.new.text if spec.new is not None else None
    switch_query = next((i for i, p in enumerate(ctl.prompts) if new is not None and p == new), -1)
    tmp = folder / f".{name}.{os.getpid()}.tmp.npz"
    np.savez(tmp, latents=np.stack(ctl.latents).astype(np.float32) if ctl.latents else np.zeros((0, 1, 1), np.float32),
             tasks=np.array(ctl.tasks), switch_query=np.int64(switch_query), episode_id=np.array(ep.id))
    os.replace(tmp, folder / name)
    return name


def _jsonable(o):
    import dataclasses

    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return dataclasses.asdict(o)
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    raise TypeError(f"an episode record field holds a {type(o).__name__}, which has no JSON form")


def json_safe(rec: dict) -> dict:
    """The record as plain JSON types (numpy scalars/arrays, dataclasses converted), checked in
    the worker so that a bad field fails that episode, not the run's store writer."""
    return json.loads(json.dumps(rec, default=_jsonable))


def _probe_spec(c: Candidate):
    """The candidate's episode cut after the switch tick (No-Switch: reset only)."""
    from corevla.envs.langswitch.pairs import EpisodeSpec, draw_instructions

    old, new = draw_instructions(c.seed, c.task)
    cap = 0 if c.switch_tick is None else c.switch_tick + 1
    return EpisodeSpec(c.seed, c.task, c.timing, old, new, c.switch_tick, cap)


def worker_setup() -> None:
    """One torch thread and AVX2 kernels (:func:`corevla.runtime.pin_cpu_isa`), as in every
    eval worker: a policy's floating-point results, and so an episode, depend on both (run
    this before an EpisodeWorker in-process, before any torch operation)."""
    os.environ["OMP_NUM_THREADS"] = "1"
    pin_cpu_isa()
    import torch

    torch.set_num_threads(1)


def _die_with_parent(parent_pid: int) -> None:
    """Linux: get SIGKILL when the parent dies (a killed run leaves no orphan workers)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:
        os._exit(1)


def _local_worker_main(wid: int, inbox, outbox, policy_server: str | None, parent_pid: int) -> None:
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the parent, which stops the workers
    worker_setup()
    worker = EpisodeWorker(policy_server)
    while True:
        try:
            task = inbox.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent_pid:
                return
            continue
        if task is None:
            break
        try:
            outbox.put(("done", wid, task["tid"], worker.run(task)))
        except Exception:  # reported to the parent, which records and counts it
            outbox.put(("error", wid, task["tid"], traceback.format_exc()))
    worker.close()


# ============================================================== pools (parent side)
OnResult = Callable[[dict, dict], None]
OnError = Callable[[dict, str], None]


class LocalPool:
    """``n`` spawned worker processes, started on first use, one task in flight each."""

    def __init__(self, n: int, policy_server: str | None = None):
        if n < 1:
            raise ValueError(f"--workers must be >= 1 (got {n})")
        self.n, self.policy_server = n, policy_server
        self.ctx = mp.get_context("spawn")
        self.outbox = None
        self.procs: dict[int, tuple] = {}
        self.restarts = 0

    def _spawn(self, wid: int) -> None:
        inbox = self.ctx.Queue()
        p = self.ctx.Process(
            target=_local_worker_main,
            args=(wid, inbox, self.outbox, self.policy_server, os.getpid()),
            name=f"corevla-worker-{wid}",
            daemon=True,
        )
        p.start()
        self.procs[wid] = (p, inbox)

    def _start(self) -> None:
        if self.outbox is None:
            self.outbox = self.ctx.Queue()
            for wid in range(self.n):
                self._spawn(wid)

    def pids(self) -> list[int]:
        return [p.pid for p, _ in self.procs.values()]

    def map(self, tasks: Iterable[dict], on_result: OnResult, on_error: OnError) -> None:
        pending = deque(tasks)
        if not pending:
            return
        self._start()
        by_tid = {t["tid"]: t for t in pending}
        inflight: dict[int, str] = {}
        finished: set[str] = set()
        crashes: Counter = Counter()
        deaths_without_progress = 0
        while pending or inflight:
            for wid, (p, inbox) in self.procs.items():
                if wid not in inflight and pending:
                    t = pending.popleft()
                    inflight[wid] = t["tid"]
                    inbox.put(t)
            try:
                msg = self.outbox.get(timeout=0.2)
            except queue.Empty:
                msg = None
            while msg is not None:
                deaths_without_progress = 0
                kind, wid, tid, payload = msg
                if inflight.get(wid) == tid:
                    del inflight[wid]
                if tid not in finished:
                    finished.add(tid)
                    (on_result if kind == "done" else on_error)(by_tid[tid], payload)
                try:
                    msg = self.outbox.get_nowait()
                except queue.Empty:
                    msg = None
            for wid, (p, _) in list(self.procs.items()):
                if p.is_alive():
                    continue
                tid = inflight.pop(wid, None)
                self.restarts += 1
                deaths_without_progress += 1
                if deaths_without_progress > 2 * self.n + 2:
                    raise RunError(f"workers keep dying without finishing anything (last exit code {p.exitcode}); "
                                   "see the messages above")  # fmt: skip
                say(f"worker {wid} (pid {p.pid}) died with exit code {p.exitcode}; restarting it")
                if tid is not None and tid not in finished:
                    crashes[tid] += 1
                    if crashes[tid] >= MAX_CRASHES_PER_TASK:
                        finished.add(tid)
                        on_error(by_tid[tid], f"killed {crashes[tid]} workers (last exit code {p.exitcode})")
                    else:
                        pending.appendleft(by_tid[tid])
                self._spawn(wid)

    def close(self) -> None:
        for p, inbox in self.procs.values():
            if p.is_alive():
                inbox.put(None)
        for p, _ in self.procs.values():
            p.join(timeout=10)
            if p.is_alive():
                p.kill()
                p.join()
        self.procs.clear()


class RayEpisodeActor:
    """:class:`EpisodeWorker` as a Ray actor."""

    def __init__(self, policy_server: str | None = None):
        worker_setup()
        self.worker = EpisodeWorker(policy_server)

    def pid(self) -> int:
        return os.getpid()

    def run(self, task: dict):
        try:
            return ("done", self.worker.run(task))
        except Exception:
            return ("error", traceback.format_exc())


class RayPool:
    """``n`` Ray actors (1 CPU each) on a local single-node cluster or at ``address``."""

    def __init__(self, n: int, address: str | None = None, policy_server: str | None = None):
        if n < 1:
            raise ValueError(f"--workers must be >= 1 (got {n})")
        self.n, self.address, self.policy_server = n, address, policy_server
        self.ray = None
        self.actors: list = []
        self.started_ray = False
        self.restarts = 0

    def _start(self) -> None:
        if self.ray is not None:
            return
        try:
            import ray
        except ImportError:
            raise RuntimeError(f"--backend ray needs Ray: `.venv/bin/pip install ray=={RAY_VERSION}`") from None
        self.ray = ray
        if not ray.is_initialized():
            passed = ("VK_ICD_FILENAMES", "MS_ASSET_DIR", "COREVLA_CACHE", "COREVLA_NATIVE_ISA") + tuple(
                n for n, _ in PORTABLE_ISA + SERIAL_BLAS)
            env_vars = {k: os.environ[k] for k in passed if k in os.environ}
            env_vars.update(OMP_NUM_THREADS="1", MS_SKIP_ASSET_DOWNLOAD_PROMPT="1")
            kw = dict(include_dashboard=False, logging_level="warning", log_to_driver=False,
                      runtime_env={"env_vars": env_vars})  # fmt: skip
            if self.address:
                ray.init(address=self.address, **kw)
            else:
                ray.init(num_cpus=self.n, object_store_memory=256 * 1024 * 1024, **kw)
            self.started_ray = True
        self._actor_cls = ray.remote(num_cpus=1, max_restarts=0)(RayEpisodeActor)
        self.actors = [self._actor_cls.remote(self.policy_server) for _ in range(self.n)]

    def pids(self) -> list[int]:
        self._start()
        return self.ray.get([a.pid.remote() for a in self.actors])

    def map(self, tasks: Iterable[dict], on_result: OnResult, on_error: OnError) -> None:
        pending = deque(tasks)
        if not pending:
            return
        self._start()
        ray = self.ray
        by_tid = {t["tid"]: t for t in pending}
        inflight: dict = {}  # ref -> (actor index, tid)
        busy: set[int] = set()
        crashes: Counter = Counter()
        while pending or inflight:
            for i, a in enumerate(self.actors):
                if i not in busy and pending:
                    t = pending.popleft()
                    inflight[a.run.remote(t)] = (i, t["tid"])
                    busy.add(i)
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.5)
            for ref in ready:
                i, tid = inflight.pop(ref)
                busy.discard(i)
                try:
                    kind, payload = ray.get(ref)
                except ray.exceptions.RayActorError as e:
                    self.restarts += 1
                    say(f"ray worker {i} died ({type(e).__name__}); restarting it")
                    self.actors[i] = self._actor_cls.remote(self.policy_server)
                    crashes[tid] += 1
                    if crashes[tid] >= MAX_CRASHES_PER_TASK:
                        on_error(by_tid[tid], f"killed {crashes[tid]} ray workers")
                    else:
                        pending.appendleft(by_tid[tid])
                    continue
                (on_result if kind == "done" else on_error)(by_tid[tid], payload)

    def close(self) -> None:
        if self.ray is None:
            return
        for a in self.actors:
            self.ray.kill(a)
        self.actors = []
        if self.started_ray:
            self.ray.shutdown()
        self.ray = None


def make_pool(backend: str = "local", workers: int = 1, address: str | None = None, policy_server: str | None = None):
    if backend == "local":
        if address:
            raise ValueError("--address is for --backend ray")
        return LocalPool(workers, policy_server)
    if backend == "ray":
        return RayPool(workers, address, policy_server)
    raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")


# ============================================================== the run
@contextmanager
def run_lock(out: Path):
    """One run per output folder (the store has a single writer)."""
    out.mkdir(parents=True, exist_ok=True)
    f = open(out / ".lock", "w")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise RunError(f"another corevla run is writing {out}; wait for it or use another --out") from None
    try:
        f.write(str(os.getpid()))
        f.flush()
        yield
    finally:
        fcntl.flock(f, fcntl.LOCK_UN)
        f.close()


def open_store(path: Path, manifest: Manifest | None, quarantine: bool) -> tuple[ResultStore, dict[str, dict]]:
    """The store with its torn tail cut off and bad records reported (or quarantined)."""
    store = ResultStore(path, manifest)
    good, problems = store.scan()
    for p in problems:
        say(f"warning: {path.name} {p}" + (" (cut off; that episode runs again)" if p.kind == "torn" else ""))
    store.repair_tail()
    if quarantine:
        n = store.quarantine(problems)
        if n:
            say(f"moved {n} bad record(s) to {store.rejected_path}")
    else:
        store.raise_for(problems)
    return store, good


def validity_pass(out: Path, pool, quarantine: bool = False, progress: bool = True) -> ValidityPass:
    """A :data:`ValidityPass` whose verdicts are cached in ``out/validity.jsonl`` (resumable)."""

    def run(cands: list[Candidate]) -> dict[str, str | None]:
        store, done = open_store(out / "validity.jsonl", None, quarantine)
        todo = [c for c in dict.fromkeys(cands) if c.key not in done]
        bar = tqdm(total=len(todo), desc="validity pass", unit="seed", dynamic_ncols=True, disable=not progress or not todo)
        errors: list[str] = []

        def on_result(task, rec):
            done[rec["episode_id"]] = store.append(rec)
            bar.update(1)

        def on_error(task, tb):
            errors.append(f"{task['tid']}: {tb}")
            say(f"validity pass error on {task['tid']}:\n{tb}")

        pool.map([{"kind": "probe", "tid": c.key, "candidate": asdict(c)} for c in todo], on_result, on_error)
        bar.close()
        if errors:
            raise RunError(f"the validity pass failed on {len(errors)} seed(s); fix and rerun (finished probes are kept):\n" + errors[0])
        return {c.key: (None if done[c.key]["valid"] else done[c.key]["invalid_reason"]) for c in cands}

    return run


def install_manifest(manifest: Manifest, out: Path) -> None:
    """Write ``out/manifest.jsonl``; replacing a different one only if no stored record becomes foreign."""
    path = out / "manifest.jsonl"
    data = manifest.to_bytes()
    if path.exists():
        if path.read_bytes() == data:
            return
        old = Manifest.read(path)
        store = ResultStore(out / "episodes.jsonl", manifest)
        good, problems = store.scan()
        hard = [p for p in problems if p.kind in ("unknown", "foreign")]
        if hard:
            raise ManifestError(
                f"{out} holds results of another manifest ({old.hash}); {len(hard)} of its records do not belong to the "
                f"new one ({manifest.hash}), e.g. {hard[0]}. Use another --out, or pass that folder's manifest with "
                f"--manifest {path}."
            )
        say(f"manifest {old.hash} -> {manifest.hash}: {len(good)} stored record(s) still belong to it")
    manifest.write(path)


def _check_bank(episodes: list[ManifestEpisode], bank: str | Path | None) -> None:
    wanted = {e.bank_hash for e in episodes if e.method != "bare"}
    if not wanted:
        return
    if wanted == {None}:
        if bank is not None:
            raise ManifestError("the manifest's recovery methods were built without a detection bank; "
                                "rebuild it with --bank so the bank is part of every episode line")  # fmt: skip
        return
    if bank is None:
        raise ManifestError(f"the manifest's recovery methods ran with detection bank {sorted(h for h in wanted if h)}; "
                            "pass it with --bank PATH")  # fmt: skip
    have = file_digest(bank)
    if wanted != {have}:
        raise ManifestError(f"detection bank {bank} has hash {have}, the manifest lines want {sorted(map(str, wanted))}")
    readable_bank(bank, ManifestError)


def readable_bank(bank: str | Path, error=ValueError) -> None:
    """Load the bank once here, before any worker does, so that a file that is no bank
    stops the run with one message (raised as ``error``) instead of failing every episode."""
    from corevla.detect.bank import Bank

    try:
        Bank.load(bank)
    except (ValueError, OSError, KeyError) as e:
        raise error(str(e)) from None


@dataclass
class RunSummary:
    records: list[dict]  # in manifest order
    ran: int
    resumed: int
    errors: list[str]
    wall_s: float
    restarts: int


def run_manifest(
    manifest: Manifest,
    out: Path,
    pool,
    *,
    quarantine: bool = False,
    progress: bool = True,
    max_errors: int = 5,
    on_record: Callable[[dict], None] | None = None,
    bank: str | Path | None = None,
    record_latents: int = 0,
    save_frames: bool = False,
    only_methods: list[str] | None = None,
) -> RunSummary:
    """Run every episode of ``manifest`` not yet in ``out/episodes.jsonl``.

    ``record_latents`` = K > 0: bare episodes of a learned policy query K samples (they
    execute sample 0) and write their suffix latents to ``out/latents/`` (see
    :func:`save_latents`), for ``benchmarks/bench_detection.py``. ``save_frames``: the
    recovery methods keep each recovery's anchor, imagined and probe frames as PNG strips
    in ``out/frames/<episode key>/`` (the record's ``frames_dir``). ``only_methods``: run
    only the lines of these methods now (e.g. all bare rows first); a later run of the
    same manifest and folder completes the others.

    ``bank``: the detection bank of the recovery methods (default: the manifest header's),
    checked against the ``bank_hash`` of their lines.
    """
    t0 = time.perf_counter()
    digest = CoReConfig().digest()
    stale = sorted({e.config_hash for e in manifest.episodes} - {digest})
    if stale:
        raise ManifestError(
            f"the manifest was built with CoRe config {stale} but the code's CoReConfig is {digest}; "
            "rebuild the manifest (or restore the config) so results match their manifest lines"
        )
    install_manifest(manifest, out)
    store, done = open_store(out / "episodes.jsonl", manifest, quarantine)
    todo = [e for e in manifest.episodes if e.id not in done]
    if only_methods:
        unknown = sorted(set(only_methods) - set(manifest.header.get("methods", [])))
        if unknown:
            raise ManifestError(f"--only-method {unknown} not in the manifest's methods {manifest.header.get('methods')}")
        todo = [e for e in todo if e.method in only_methods]
    bank = bank if bank is not None else manifest.header.get("bank")
    _check_bank(todo, bank)
    resumed = len(done)
    n_valid = sum(1 for r in done.values() if r["valid"])
    n_ok = sum(1 for r in done.values() if r["valid"] and r["success"])
    stats = dict(valid=n_valid, ok=n_ok, invalid=len(done) - n_valid)
    desc = f"eval {manifest.header.get('policy', '?')}/{','.join(manifest.header.get('methods', []))}"
    bar = tqdm(total=resumed + len(todo), initial=resumed, desc=desc, unit="ep", dynamic_ncols=True, disable=not progress)
    errors: list[str] = []

    def postfix():
        rate = f"{100 * stats['ok'] / stats['valid']:.1f}%" if stats["valid"] else "–"
        bar.set_postfix_str(f"success {rate} of {stats['valid']} valid, {stats['invalid']} invalid", refresh=False)

    postfix()
    bar.refresh()

    def on_result(task, rec):
        rec = store.append(rec)
        done[rec["episode_id"]] = rec
        if rec["valid"]:
            stats["valid"] += 1
            stats["ok"] += int(bool(rec["success"]))
        else:
            stats["invalid"] += 1
            say(f"note: {rec['episode_id']} invalid at run time ({rec['invalid_reason']}); kept out of the tables")
        postfix()
        bar.update(1)
        if on_record is not None:
            on_record(rec)

    def on_error(task, tb):
        errors.append(f"{task['tid']}: {tb}")
        with open(out / "errors.log", "a") as f:
            f.write(f"=== {time.strftime('%Y-%m-%dT%H:%M:%S')} {task['tid']}\n{tb}\n")
        say(f"error in {task['tid']} (not stored; see {out / 'errors.log'}):\n{tb.strip().splitlines()[-1]}")
        if len(errors) >= max_errors:
            raise RunError(f"{len(errors)} episodes raised; stopping (details in {out / 'errors.log'}). Rerun resumes.")

    try:
        bank_arg = str(Path(bank).resolve()) if bank is not None else None
        extra = {"latents": str((out / "latents").resolve()), "samples": int(record_latents)} if record_latents else {}
        if save_frames:
            extra["frames"] = str((out / "frames").resolve())
        pool.map([{"kind": "episode", "tid": e.id, "line": e.to_json(), "bank": bank_arg, **extra} for e in todo],
                 on_result, on_error)
    finally:
        bar.close()
    records = [done[e.id] for e in manifest.episodes if e.id in done]
    return RunSummary(records, len(todo), resumed, errors, time.perf_counter() - t0, getattr(pool, "restarts", 0))


__all__ = [
    "BACKENDS",
    "EpisodeWorker",
    "LocalPool",
    "RayPool",
    "RunError",
    "RunSummary",
    "StoreError",
    "install_manifest",
    "make_pool",
    "open_store",
    "run_lock",
    "run_manifest",
    "validity_pass",
]
