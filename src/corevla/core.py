"""The CoRe control loop (paper Algorithm A1) around a frozen policy.

At each policy query: K stochastic passes of pi(o_t, l') give the chunk and the suffix
latent h_t; the frame is appended to the trace and scored (Eq. 2); a trigger starts
RECOVER, otherwise the chunk is executed open loop for N control steps. RECOVER finds the
anchor (Eq. 3-5), imagines the continuation on synthesized observations until contact
(Eq. 6; rejoin state c*), probes which displaced objects must be restored (Eq. 7),
then realigns physically and hands control back (consume the pending instruction,
refresh observations, restore the policy's sampling RNG to its value at recovery entry,
truncate the trace to the anchor, hand back the unexecuted remainder of the rejoin chunk).

Variants for the paper's mechanism ablation (``variant``):
- ``core``: as above.
- ``core-no-subset``: the counterfactual rejoin state, but every displaced object restored.
- ``anchor-rollback``: realign to the anchor itself (objects and arm as at the anchor).
- ``episode-reset``: realign to the episode's initial state.
``oracle=True`` (``--method VARIANT+oracle``) adds a detection oracle for analysis: the first
query under the switched instruction (or after a physical perturbation) triggers, whatever
s_t (reason "oracle").

The loop reads the robot and scene only through an ``Embodiment`` (``embodiment.py``):
LangSwitch's by default, another robot's through ``CoReController(embodiment=...)``.

Physical perturbations (the instruction unchanged): a trigger recovers only when the episode
has a clean reference rollout (:meth:`CoReController.set_clean_reference`, as the paper's
LIBERO protocol has); the anchor then uses Eq. 4's second case: by default as written, in
joint space (the configuration's deviation from the clean rollout, delta ``anchor_delta_q``
rad), or with ``anchor_space="tcp"`` in task space as the paper does on LIBERO (TCP
deviation, delta ``anchor_delta_tcp`` m; ``--method core+tcp``). Without a reference, as in
LangSwitch's No-Switch episodes, a trigger with no instruction change is counted as a false
trigger.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from corevla.anchor import Anchor, find_anchor
from corevla.config import CoReConfig
from corevla.detect import Bank, Detector
from corevla.embodiment import Embodiment, missing_members
from corevla.imagine import Rollout, imagine
from corevla.probe import SubsetChoice, displaced_set, forced_set, select_subset
from corevla.realign import RealignResult, realign
from corevla.synth.errors import SynthesisError
from corevla.trace import Trace, TraceFrame
from corevla.types import ObjectPose

VARIANTS = ("core", "core-no-subset", "anchor-rollback", "episode-reset")
POLICY_SEED_OFFSET = 1_000_000
CONTROL_DT = 0.05  # s, LangSwitch control at 20 Hz


@dataclass
class RecoveryRecord:
    """What one recovery decided and did (kept in the episode record)."""

    trigger_step: int
    trigger_score: float | None  # None: an oracle trigger on a query no bank scored
    anchor_index: int
    anchor_step: int
    anchor_kind: str
    h_star: int
    rollout_ticks: int = 0
    rollout_stop: str = ""
    rejoin_offset: int = 0  # control steps from the anchor to the rejoin state
    displaced: list[str] = field(default_factory=list)
    forced: list[str] = field(default_factory=list)
    restore: list[str] = field(default_factory=list)
    probes: list[dict] = field(default_factory=list)
    subset_reason: str = ""
    planning_s: float = 0.0
    imagined_chunk_s: list[float] = field(default_factory=list)
    physical_steps: int = 0
    result: dict = field(default_factory=dict)
    frames: list[str] = field(default_factory=list)  # PNGs written with --save-frames
    trigger_query: int = -1  # detector query index t of the trigger
    trigger_reason: str = ""  # "consec", "plateau" or "oracle" (core+oracle)
    trigger_threshold: float | None = 0.0  # tau_k(t) at the trigger (None as for the score)
    score_trace: list[float | None] = field(default_factory=list)  # s_t of every query since the switch, up to the trigger


def _finite(x: float) -> float | None:
    """A score for the episode record: None for NaN (strict JSON has no NaN)."""
    return None if np.isnan(x) else float(x)


def write_strip(path, anchor_images: dict, imagined: list[dict], max_cols: int = 16) -> str:
    """One PNG: per camera a row with the real anchor frame, then the imagined ticks
    (every k-th, at most ``max_cols``). Returns the file name."""
    import cv2

    ticks = imagined[:: max(1, -(-len(imagined) // max_cols))] if imagined else []
    rows = []
    for cam in sorted(anchor_images):
        cells = [anchor_images[cam]] + [t[cam] for t in ticks]
        rows.append(np.concatenate([np.pad(c, ((2, 2), (2, 2), (0, 0))) for c in cells], axis=1))
    cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))
    return path.name


class CoReController:
    """Algorithm A1 as an evaluation controller (see ``bench/controllers.py``)."""

    def __init__(self, policy, bank: Bank, config: CoReConfig | None = None, variant: str = "core",
                 action_std: np.ndarray | None = None, threshold: str = "quantile", oracle: bool = False,
                 embodiment: Callable[[object], Embodiment] | None = None):
        """``embodiment``: makes the :class:`Embodiment` of the env each episode starts on
        (default: ``LangSwitchEmbodiment``)."""
        if variant not in VARIANTS:
            raise ValueError(f"unknown CoRe variant {variant!r}; valid: {', '.join(VARIANTS)}")
        self.policy, self.config, self.variant = policy, config or CoReConfig(), variant
        if self.config.anchor_space not in ("tcp", "joint"):
            raise ValueError(f"anchor_space must be 'tcp' or 'joint', got {self.config.anchor_space!r}")
        # detection oracle (ablation, not the paper's method): the first query under the
        # switched instruction triggers; the detector still scores every query and may fire later
        self.oracle = oracle
        bank.check_compatible(policy_name=policy.metadata.name, latent_dim=policy.metadata.latent_dim)
        # a skill without a bank (never completed, so nothing to calibrate on) goes unscored
        self.detector = Detector(bank, self.config, threshold=threshold, unbanked="skip")
        std = action_std if action_std is not None else bank.extra.get("action_std")
        if std is None:
            raise ValueError("CoRe needs per-dimension in-distribution action std (Eq. 3): pass action_std "
                             "or use a bank made by `corevla calibrate`, which stores it")
        self.sigma = np.asarray(std, dtype=np.float64)
        self.name = policy.metadata.name.split("@")[0]
        self.n_exec = policy.metadata.executed_steps
        self._make_embodiment = embodiment
        self._env = None
        self.frames_dir = None  # Path: keep anchor, imagined and probe frames as PNGs there

    # ------------------------------------------------------------ episode
    def start(self, env, instruction, seed: int) -> None:
        if self._env is not env:
            self._env, self.emb = env, self._embodiment_of(env)
        self.seed = seed
        self.prompt = instruction.text
        self.switched_from: str | None = None  # l of the episode's switch; later recoveries chain on it
        self.switch_query: int | None = None  # detector query index of the first query under l'
        self.perturb_query: int | None = None  # the first query after a physical perturbation (oracle only)
        self.clean: np.ndarray | None = None  # [T, 7] clean rollout, q before every policy step
        self.clean_objects: dict[str, np.ndarray] = {}  # name -> [T, 7] object poses of that rollout
        self.policy_step = 0  # policy control steps executed (recovery motions excluded)
        self.gen = torch.Generator().manual_seed(POLICY_SEED_OFFSET + seed)
        self.trace, self.queue, self.recovery = Trace(), [], None
        self.detector.reset()
        if getattr(self, "synth", None) is not None:
            self.synth.close()  # stop the previous episode's capture thread
        self.synth = None
        self.labels = None
        self.step = 0
        self.initial_scene = self.emb.scene_state()
        self.initial_q = np.concatenate([self.initial_scene.qpos[:6], [self.emb.gripper_opening()]])
        self.restore_counts: dict[str, int] = {}
        self.recoveries: list[RecoveryRecord] = []
        self.false_triggers = 0
        self.false_trigger_events: list[dict] = []  # where each false trigger fired, for inspection
        self.first_trigger_step: int | None = None
        self.recovery_steps = 0

    def _embodiment_of(self, env) -> Embodiment:
        if self._make_embodiment is None:
            from corevla.envs.langswitch.embodiment import LangSwitchEmbodiment

            return LangSwitchEmbodiment(env)
        emb = self._make_embodiment(env)
        missing = missing_members(emb)
        if missing:
            raise TypeError(f"the embodiment factory returned a {type(emb).__name__}, which lacks "
                            f"{', '.join(missing)} of corevla.embodiment.Embodiment")
        return emb

    def switch(self, instruction) -> None:
        """An online instruction switch: l' is queried from now on, l is kept for the anchor."""
        self.switched_from, self.prompt = self.prompt, instruction.text
        self.switch_query = self.detector.t

    def set_clean_reference(self, q: np.ndarray, objects: dict[str, np.ndarray] | None = None) -> None:
        """The clean rollout of this episode: q7 before every policy step [T, 7] and, if
        given, each object's pose then ([T, 7]: position, wxyz quaternion). A trigger with
        the instruction unchanged then recovers, anchored by Eq. 4's second case."""
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 7 or len(q) == 0 or not np.all(np.isfinite(q)):
            raise ValueError(f"a clean reference is [T >= 1, 7] finite configurations, got shape {q.shape}")
        objs = {n: np.asarray(v, dtype=np.float64) for n, v in (objects or {}).items()}
        bad = {n: v.shape for n, v in objs.items() if v.shape != (len(q), 7)}
        if bad:
            raise ValueError(f"clean object poses must be [T={len(q)}, 7] (position + wxyz quaternion) each, got {bad}")
        self.clean, self.clean_objects = q, objs

    def perturbed(self) -> None:
        """A physical perturbation happened (used only by the detection oracle)."""
        self.perturb_query = self.detector.t

    def interrupt(self) -> None:
        """Drop the chunk in flight (a collision knocked the arm off its path): the next
        ``act`` queries the policy, and so the detector, at the current state."""
        if self.recovery is None:
            self.queue = []

    @property
    def in_recovery(self) -> bool:
        return self.recovery is not None

    def act(self) -> np.ndarray:
        self.step += 1
        if self.recovery is not None:
            try:
                a = next(self.recovery)
                self.recovery_steps += 1
                self._current.physical_steps += 1
                return a
            except StopIteration as stop:
                self._handoff(stop.value)
        if not self.queue:
            self._query()
            if self.recovery is not None:
                self.step -= 1
                return self.act()
        self.policy_step += 1
        return self.queue.pop(0)

    def episode_info(self) -> dict:
        recs = self.recoveries
        return dict(
            n_triggers=len(recs) + self.false_triggers,
            n_recoveries=len(recs),
            false_triggers=self.false_triggers,
            false_trigger_events=self.false_trigger_events,
            unscored_queries=self.detector.unscored,
            n_restored=sum(len(r.result.get("restored", [])) for r in recs),
            recovery_steps=self.recovery_steps,
            first_trigger_step=self.first_trigger_step,
            planning_s=round(sum(r.planning_s for r in recs), 3),
            physical_s=round(self.recovery_steps * CONTROL_DT, 3),
            interventions=[i for r in recs for i in r.result.get("interventions", [])],
            recoveries=[r.__dict__ for r in recs],
        )

    # ------------------------------------------------------------ query
    def _query(self) -> None:
        emb = self.emb
        obs = emb.observe()
        out = self.policy.infer(obs, self.prompt, self.config.detection_samples, noise=self.gen)
        scene = emb.scene_state()
        if self.synth is None:
            self.synth = emb.make_synthesizer(obs)
            self.labels = {cam: emb.seg_labels(obs.seg_ids) for cam in obs.frames}
        self.synth.capture(obs.frames, self.labels, {n: o for n, o in scene.objects.items()})
        held = emb.prims.holding()
        force = self.oracle and self.detector.t in (self.switch_query, self.perturb_query)
        event = self.detector.update(out.latent, emb.task_of(self.prompt), force=force)
        scored = self.detector.history[-1]
        self.trace.append(TraceFrame(self.step, obs, out.actions[0], scene, emb.tcp(), self.prompt, held,
                                     score=scored.score, threshold=scored.threshold, policy_step=self.policy_step))
        if event is not None:
            if self.switched_from is None and self.clean is None:
                # no instruction change and no clean reference rollout, which the
                # unchanged-instruction anchor (Eq. 4, second case) needs: LangSwitch's
                # No-Switch episodes; the trigger is counted as a false trigger.
                self.false_triggers += 1
                self.false_trigger_events.append(dict(
                    step=self.step, query=int(event.query_index), task=event.task, reason=event.reason,
                    score=round(float(event.score), 3), threshold=round(float(event.threshold), 3),
                    run=[round(float(x), 3) for x in event.run]))
            else:
                if self.first_trigger_step is None:  # post-handoff steps count from here
                    self.first_trigger_step = self.step
                self._recover(event)
                return
        self.queue = [np.asarray(a) for a in out.actions[0, : self.n_exec]]

    # ------------------------------------------------------------ recover
    def _recover(self, event) -> None:
        t0 = time.perf_counter()
        cfg, emb = self.config, self.emb
        self._rng_at_entry = self.gen.get_state()
        half = emb.half_extents()
        if self.switched_from is None:  # physical perturbation: Eq. 4, second case (TCP or joint space)
            joint = cfg.anchor_space == "joint"
            anchor = find_anchor(self.trace, self.policy, self.prompt, self.prompt, self.sigma, half,
                                 cfg.anchor_delta_q if joint else cfg.anchor_delta_tcp,
                                 noise_seed=POLICY_SEED_OFFSET + self.seed, clean_path=self._clean_path,
                                 tcp_of=None if joint else emb.tcp_of,
                                 clean_displaced=self._clean_displaced if self.clean_objects else None,
                                 tcp_at=emb.tcp_of)
        else:
            anchor = find_anchor(self.trace, self.policy, self.switched_from, self.prompt, self.sigma, half,
                                 cfg.anchor_delta, noise_seed=POLICY_SEED_OFFSET + self.seed, tcp_at=emb.tcp_of)
        af = self.trace[anchor.index]
        rec = RecoveryRecord(self.step, _finite(event.score), anchor.index, af.step, anchor.kind, anchor.h_star,
                             trigger_query=int(event.query_index), trigger_reason=event.reason,
                             trigger_threshold=_finite(event.threshold), score_trace=self._score_trace())
        live = emb.object_poses()
        parked = emb.prims.put_down_pose()
        if parked is not None:  # realignment puts a held object down first: judge it where it will lie
            live[parked.name] = parked
        remainder = np.zeros((0, 7))
        if self.variant == "episode-reset":
            rejoin, q_star = dict(self.initial_scene.objects), self.initial_q
            subset = rec.displaced = displaced_set(live, rejoin, cfg)
        elif self.variant == "anchor-rollback":
            rejoin, q_star = dict(anchor.scene.objects), anchor.q
            subset = rec.displaced = displaced_set(live, rejoin, cfg)
        else:
            rejoin = dict(anchor.scene.objects)  # objects are static in imagination
            try:
                rollout = self._imagine(anchor, rejoin)
            except SynthesisError as e:
                # no counterfactual without synthesized observations (never a GT frame):
                # realign to the anchor itself and restore every displaced object
                rec.rollout_stop = f"synthesis failed: {e}"
                rec.displaced = displaced_set(live, rejoin, cfg)
                rec.restore, rec.subset_reason = list(rec.displaced), "all-displaced: continuation synthesis failed"
                rec.planning_s = time.perf_counter() - t0
                self._start_realign(rec, anchor, rejoin, anchor.q, rec.displaced, remainder)
                return
            q_star, remainder = rollout.rejoin_q, rollout.remainder
            rec.rollout_ticks, rec.rollout_stop, rec.rejoin_offset = rollout.ticks, rollout.stop, rollout.rejoin_index
            rec.imagined_chunk_s.append((rollout.synth_s + rollout.policy_s) / max(rollout.ticks, 1))
            self._save(rec, "imagined", af, rollout)
            displaced = displaced_set(live, rejoin, cfg)
            rec.displaced = displaced
            if self.variant == "core-no-subset":
                subset = displaced
            else:
                forced = forced_set(displaced, emb.referenced(self.prompt), live, rejoin,
                                    [], emb.goal_sites(self.prompt), cfg)
                choice = self._select(anchor, rejoin, live, displaced, forced, rollout, rec)
                subset = choice.restore
                rec.forced, rec.probes, rec.subset_reason = sorted(forced), choice.probes, choice.reason
        rec.restore = list(subset)
        rec.planning_s = time.perf_counter() - t0
        self._start_realign(rec, anchor, rejoin, q_star, subset, remainder)

    def _clean_path(self, frame: TraceFrame) -> np.ndarray:
        """The clean rollout's configurations from the frame's policy step on, one chunk."""
        k = min(frame.policy_step, len(self.clean) - 1)
        return self.clean[k : k + self.n_exec]

    def _clean_displaced(self, frame: TraceFrame) -> bool:
        """Some object of the frame is displaced (the probe stage's test) from the clean
        rollout's pose at the same policy step."""
        k = min(frame.policy_step, len(self.clean) - 1)
        ref = {n: ObjectPose(n, v[k, :3], v[k, 3:]) for n, v in self.clean_objects.items()}
        live = {n: o for n, o in frame.scene.objects.items() if n in ref}
        return bool(displaced_set(live, ref, self.config))

    def _score_trace(self) -> list[float]:
        """s_t of the detector's queries from the switch to now (rounded; None: unscored)."""
        start = self.switch_query if self.switch_query is not None else (self.perturb_query or 0)
        return [None if np.isnan(r.score) else round(float(r.score), 3) for r in self.detector.history[start:]]

    def _save(self, rec: RecoveryRecord, what: str, af: TraceFrame, rollout: Rollout) -> None:
        if self.frames_dir is None:
            return
        self.frames_dir.mkdir(parents=True, exist_ok=True)
        path = self.frames_dir / f"recovery{len(self.recoveries)}_{what}.png"
        rec.frames.append(write_strip(path, af.obs.images, rollout.images))

    def _start_realign(self, rec, anchor, rejoin, q_star, subset, remainder) -> None:
        self._current, self._anchor, self._remainder = rec, anchor, remainder
        self.recoveries.append(rec)
        self.recovery = realign(self.emb.prims, list(subset), rejoin, q_star, self.config, self.restore_counts,
                                self.emb.half_extents())

    def _synth_fn(self):
        synth = self.synth

        def fn(q, objects: dict[str, ObjectPose], held):
            return synth.observation(q, objects, held)  # a held object follows the imagined TCP

        return fn

    def _imagine(self, anchor: Anchor, objects: dict[str, ObjectPose]) -> Rollout:
        af = self.trace[anchor.index]
        self.synth.flush()
        self.synth.set_anchor(af.obs.frames, self.labels, af.scene.qpos, dict(af.scene.objects))
        gen = torch.Generator().manual_seed(POLICY_SEED_OFFSET + self.seed + 7919 * len(self.recoveries))
        return imagine(self.policy, self._synth_fn(), self.emb.tcp_of, anchor.q, objects, self.prompt,
                       self.emb.half_extents(), self.config, gen, keep_images=self.frames_dir is not None)

    def _select(self, anchor, rejoin, live, displaced, forced, rollout, rec) -> SubsetChoice:
        def probe(S):
            hybrid = {n: (rejoin[n] if n in S else live[n]) for n in rejoin}
            t = time.perf_counter()
            r = self._imagine(anchor, hybrid)
            rec.imagined_chunk_s.append((time.perf_counter() - t) / max(r.ticks, 1))
            self._save(rec, "probe_" + ("-".join(sorted(S)) or "none"), self.trace[anchor.index], r)
            return r.arm_path()

        return select_subset(displaced, forced, rollout.arm_path(), probe, self.config)

    def _handoff(self, result: RealignResult) -> None:
        self._current.result = result.to_dict()
        self.recovery = None
        # the pending instruction l' is consumed: the policy goes on under self.prompt
        self.gen.set_state(self._rng_at_entry)
        self.trace.truncate(self._anchor.index)
        # a mid-chunk rejoin hands back only the unexecuted remainder of that chunk
        self.queue = [np.asarray(a) for a in self._remainder]
