"""``corevla``: one console entry point with subcommands."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from corevla.config import CoReConfig


def _csv(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("corevla")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


class UsageError(ValueError):
    """An option's value that no command can run with; :func:`main` prints it as one line,
    ``corevla CMD: ...``, before any work starts."""


def _skills(s: str | None) -> list[str]:
    """``--skills``: a comma list of LangSwitch skills, each checked before any work starts."""
    from corevla.envs.langswitch.instructions import SKILLS

    skills = [] if s is None else _csv(s)
    for k in skills:
        if k not in SKILLS:
            raise UsageError(f"unknown skill {k!r}; valid skills: {', '.join(SKILLS)}")
    return skills


def _timings(s: str) -> list[str]:
    """``--timings``: a comma list of shallow, mid and deep."""
    from corevla.envs.langswitch.pairs import TIMINGS

    timings = _csv(s)
    for t in timings:
        if t not in TIMINGS:
            raise UsageError(f"unknown timing {t!r}; valid timings: {', '.join(TIMINGS)}")
    return timings


def _pair(p: str) -> str:
    """One switch pair's name (``old-new``), checked against LangSwitch's nine."""
    from corevla.envs.langswitch.pairs import parse_pair

    try:
        parse_pair(p)
    except ValueError as e:
        raise UsageError(str(e)) from None
    return p


def _bench(name: str) -> None:
    if name != "langswitch":
        raise UsageError(f"unknown bench {name!r}; available: langswitch")


def _positive(s: str) -> int:
    """An integer option that must be >= 1 (episodes, workers, image size, seed scan)."""
    try:
        n = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"want a whole number >= 1, got {s!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"want a whole number >= 1, got {n}")
    return n


def _query_range(s: str) -> tuple[int, int]:
    """``--takeover-queries``: "N" (1..N) or "LO-HI", 1 <= LO <= HI."""
    try:
        lo, hi = (1, int(s)) if "-" not in s else tuple(int(x) for x in s.split("-", 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want N or LO-HI (query counts), got {s!r}") from None
    if not 1 <= lo <= hi:
        raise argparse.ArgumentTypeError(f"want 1 <= LO <= HI, got {s!r}")
    return lo, hi


def cmd_eval(a: argparse.Namespace) -> int:
    from corevla.bench.manifest import ManifestError
    from corevla.bench.runner import RunError
    from corevla.bench.store import StoreError

    try:
        return _cmd_eval(a)
    except (ManifestError, StoreError, RunError, FileNotFoundError) as e:
        raise SystemExit(f"corevla eval: {e}") from None


def _cmd_eval(a: argparse.Namespace) -> int:
    from corevla.bench.evaluate import EvalCell, evaluate
    from corevla.envs.langswitch.instructions import SKILLS
    from corevla.envs.langswitch.pairs import PAIR_BY_NAME

    if a.manifest:
        return _eval_manifest(a)
    _bench(a.bench)
    cells: list[EvalCell] = []
    skills = _skills(a.skills)
    for s in skills:
        if not a.pairs:
            cells.append(EvalCell(s, None))
    if a.pairs:
        pairs = list(PAIR_BY_NAME) if a.pairs == "all" else [_pair(p) for p in _csv(a.pairs)]
        timings = _timings(a.timings)
        for p in pairs:
            if skills and p.split("-")[0] not in skills:
                continue
            cells += [EvalCell(p, t) for t in timings]
        if a.no_switch:
            cells = [EvalCell(s, None) for s in (skills or SKILLS)] + cells
    if not cells:
        raise UsageError("nothing to evaluate: give --skills and/or --pairs")
    evaluate(
        a.policy, cells, a.episodes, a.seed_start, Path(a.out), method=a.method, camera_size=a.camera_size,
        max_seed_scan=a.seed_scan, workers=a.workers, backend=a.backend, address=a.address, validity=a.validity,
        validity_ref=a.validity_ref, manifest_only=a.manifest_only, quarantine=a.quarantine,
        policy_server=a.policy_server, bank=a.bank, progress=not a.no_progress, record_latents=a.record_latents,
        save_frames=a.save_frames, only_methods=_csv(a.only_method) if a.only_method else None,
    )  # fmt: skip
    if a.manifest_only:
        print(f"manifest written to {Path(a.out) / 'manifest.jsonl'}")
    else:
        print((Path(a.out) / "summary.md").read_text())
    return 0


def _eval_manifest(a: argparse.Namespace) -> int:
    from corevla.bench.evaluate import evaluate

    evaluate(
        "", [], 0, 0, Path(a.out), manifest=Path(a.manifest), workers=a.workers, backend=a.backend,
        address=a.address, quarantine=a.quarantine, policy_server=a.policy_server, progress=not a.no_progress,
        manifest_only=a.manifest_only, bank=a.bank, record_latents=a.record_latents, save_frames=a.save_frames,
        only_methods=_csv(a.only_method) if a.only_method else None,
    )  # fmt: skip
    if not a.manifest_only:
        print((Path(a.out) / "summary.md").read_text())
    return 0


def cmd_report(a: argparse.Namespace) -> int:
    from corevla.bench.report import write_report

    try:
        out = write_report([Path(d) for d in a.dirs], Path(a.out) if a.out else None, title=a.title)
    except FileNotFoundError as e:
        raise SystemExit(f"corevla report: {e}") from None
    print(f"report written to {out / 'index.html'} (tables: {out}/*.md, *.csv; figures: {out}/*.png)")
    return 0


def cmd_compare(a: argparse.Namespace) -> int:
    from corevla.bench.compare import CompareError, compare_runs, write_comparison

    try:
        c = compare_runs(Path(a.a), Path(a.b))
    except (CompareError, FileNotFoundError) as e:
        print(f"corevla compare: {e}", file=sys.stderr)
        return 2
    print(c.table().markdown())
    if a.out:
        write_comparison(c, Path(a.out))
        print(f"written to {a.out}/compare.md, compare.csv and differences.csv")
    return 1 if a.fail_on_difference and not c.identical else 0


def cmd_mincomp(a: argparse.Namespace) -> int:
    from corevla.bench.mincomp import from_run, measure_min_completion

    try:
        if a.from_run:  # FileNotFoundError: report.load_runs, the folder is no eval run
            table = from_run(Path(a.from_run), a.policy, a.episodes, _skills(a.skills), a.fallback)
        else:
            table = measure_min_completion(a.policy, a.episodes, a.seed_start, _skills(a.skills), a.fallback)
    except (FileNotFoundError, ValueError, RuntimeError) as e:  # too few episodes, no success, no fallback M_A
        raise SystemExit(f"corevla mincomp: {e}") from None
    print(json.dumps(table, indent=2))
    return 0


def cmd_perturb(a: argparse.Namespace) -> int:
    from corevla.envs.langswitch.perturb import PerturbationError

    try:
        return _cmd_perturb(a)
    except (PerturbationError, ValueError, RuntimeError, FileNotFoundError) as e:
        raise SystemExit(f"corevla perturb {a.what}: {e}") from None


def _perturb_report(a: argparse.Namespace) -> int:
    """``corevla perturb report --out DIR``: the tables, figures and page of a run folder,
    from its stored records (methods, tasks and timings: the store's, unless given)."""
    from corevla.bench import perturbation
    from corevla.bench.store import ResultStore

    if a.out is None:
        raise ValueError("--out is required: the folder of a `corevla perturb run`")
    path = Path(a.out) / "results.jsonl"
    if not path.is_file():
        raise ValueError(f"no {path}: --out must be the folder of a `corevla perturb run`")
    recs = ResultStore(path).records()
    if not recs:
        raise ValueError(f"{path} holds no records yet")
    methods, tasks, timings = perturbation.store_contents(recs)
    methods = _csv(a.method) if a.method else methods
    tasks, timings = _csv(a.tasks) if a.tasks else tasks, _timings(a.timings) if a.timings else timings
    if "bare" not in methods[:1]:
        raise ValueError(f"methods must start with bare, whose episode decides validity (got {methods})")
    page = perturbation.write_outputs(Path(a.out), recs, methods, tasks, timings)
    print((Path(a.out) / "table.md").read_text())
    print(f"page: {page}")
    return 0


def _cmd_perturb(a: argparse.Namespace) -> int:
    from corevla.bench import perturbation
    from corevla.bench.demo import PERTURB_DEMO
    from corevla.bench.runner import worker_setup

    if a.what == "report":
        return _perturb_report(a)
    demo = a.what == "demo"  # defaults per subcommand
    if a.seed_start is None:
        a.seed_start = 2000 if a.what == "phases" else PERTURB_DEMO[2] if demo else 0
    a.tasks = a.tasks or (PERTURB_DEMO[0] if demo else "pick+displace,place+displace,pick+drop,place+drop")
    a.timings = a.timings or (PERTURB_DEMO[1] if demo else "shallow,mid,deep")
    timings = _timings(a.timings)

    if demo:
        from corevla.bench.demo import run_perturb_demo

        task = _csv(a.tasks)[0]
        path = run_perturb_demo(Path(a.out or "out/perturb_demo"), task=task, timing=timings[0],
                                seed=a.seed_start, policy=a.policy, bank=a.bank)
        print(f"perturbation demo written to {path} (video: {path.parent / 'side_by_side.mp4'})")
        return 0
    if a.what == "phases":
        worker_setup()  # the phases are measured as the eval workers run the policy
        print(json.dumps(perturbation.measure_phases(a.policy, a.episodes, a.seed_start, _skills(a.skills)), indent=2))
        return 0
    from corevla.bench.controllers import check_policy, default_bank

    if a.out is None:
        raise ValueError("--out is required")
    check_policy(a.policy, a.policy_server)  # before the bank lookup, whose miss would mislead
    a.method = a.method or "bare,core"
    methods = _csv(a.method)
    perturbation.check_methods(methods)  # before the bank lookup, whose miss would mislead
    recovery = [m for m in methods if m not in ("bare", perturbation.BARE_AS_CORE)]
    bank = a.bank or (default_bank(a.policy) if recovery else None)
    if bank is None and recovery:
        raise ValueError(f"{a.method} needs a detection bank: pass --bank or make one with `corevla calibrate`")
    perturbation.run_perturbation(a.policy, methods, _csv(a.tasks), timings, a.episodes, Path(a.out),
                                  workers=a.workers, bank=bank, seed_start=a.seed_start,
                                  seed_stop=a.seed_start + a.seed_scan, policy_server=a.policy_server)
    print((Path(a.out) / "table.md").read_text())
    return 0


def cmd_demo(a: argparse.Namespace) -> int:
    from corevla.bench.demo import run_demo
    from corevla.envs.langswitch.pairs import MinCompletionMissing

    _pair(a.pair)
    _timings(a.timing)
    try:
        path = run_demo(Path(a.out), pair=a.pair, timing=a.timing, seed=a.seed, policy=a.policy, bank=a.bank,
                        policy_server=a.policy_server)
    except (FileNotFoundError, MinCompletionMissing) as e:  # no bundled weights, no bank file, no M_A
        raise SystemExit(f"corevla demo: {e}") from None
    print(f"demo report written to {path} (video: {path.parent / 'side_by_side.mp4'})")
    return 0


def cmd_data(a: argparse.Namespace) -> int:
    from corevla.envs.langswitch.demos import record_dataset

    _bench(a.bench)
    counts = record_dataset(
        Path(a.out), a.episodes_per_skill, _skills(a.skills), workers=a.workers, seed_start=a.seed_start,
        camera_size=a.camera_size, takeover_policy=a.takeover_policy, takeover_max_query=a.takeover_queries[1],
        object_masks=a.object_masks, takeover_min_query=a.takeover_queries[0],
        fork_every=a.fork_every, fork_length=a.fork_length, fork_sticky=a.fork_sticky,
        pyramid_face=a.pyramid_face,
    )
    print(f"clean episodes per skill: {counts}; dataset at {a.out}")
    if a.object_masks:
        from corevla.envs.langswitch.object_masks import write_object_masks

        try:
            path = write_object_masks(Path(a.out))
        except ValueError as e:  # takeover episodes recorded earlier without live masks
            raise SystemExit(f"corevla data: {e} (record takeover episodes with --object-masks from the start)")
        print(f"object masks (minivla keypoint labels): {path}")
    return 0


def cmd_calibrate(a: argparse.Namespace) -> int:
    from corevla.bench.calibrate import calibrate

    _bench(a.bench)
    try:
        path = calibrate(a.policy, Path(a.out), a.episodes_per_task, _skills(a.skills), workers=a.workers,
                         max_tries_per_task=a.max_tries_per_task)
    except (ValueError, RuntimeError) as e:  # too few successes to fit (the rollouts are kept), a bad option
        raise SystemExit(f"corevla calibrate: {e}") from None
    print(f"bank written to {path}")
    return 0


def cmd_train(a: argparse.Namespace, rest: list[str]) -> int:
    from corevla.policy.minivla.train import main as train_main

    return train_main(rest)


def cmd_serve(a: argparse.Namespace, rest: list[str]) -> int:
    from corevla.policy.serve import main as serve_main

    return serve_main(rest) or 0


PASSTHROUGH = {"train": cmd_train, "serve": cmd_serve}


def main(argv: list[str] | None = None) -> int:
    from corevla.runtime import pin_cpu_isa

    pin_cpu_isa()  # before any torch operation: episodes repeat on every x86-64 CPU
    p = argparse.ArgumentParser(prog="corevla", description=__doc__)
    p.add_argument("--version", action="version", version=f"corevla {_version()}")
    sub = p.add_subparsers(dest="cmd", required=True)

    e = sub.add_parser("eval", help="evaluate a policy on LangSwitch")
    e.add_argument("--bench", default="langswitch")
    e.add_argument("--policy", default="expert",
                   help="expert, a registered name, a checkpoint, module:factory, or ws://HOST:PORT of `corevla serve`")
    e.add_argument("--method", default="bare", help="comma list; all methods share the manifest's seeds (e.g. bare,core)")
    e.add_argument("--skills", default=None, help="comma list of skills (No-Switch cells, or filter pairs by old skill)")
    e.add_argument("--pairs", default=None, help="'all' or comma list like pick-push,stack-stack")
    e.add_argument("--timings", default="shallow,mid,deep")
    e.add_argument("--no-switch", action="store_true", help="with --pairs, also run the No-Switch skills")
    e.add_argument("--episodes", type=_positive, default=20, help="valid episodes per cell")
    e.add_argument("--seed-start", type=int, default=0)
    e.add_argument("--camera-size", type=_positive, default=128)
    e.add_argument("--seed-scan", type=_positive, default=400, help="seeds scanned per cell from --seed-start (paper: band 0..400)")
    e.add_argument("--out", required=True)
    e.add_argument("--manifest", default=None, help="run this manifest.jsonl instead of building one from the cell options")
    e.add_argument("--manifest-only", action="store_true", help="build OUT/manifest.jsonl (with its validity pass) and stop")
    e.add_argument("--validity", choices=["reference", "static"], default="reference",
                   help="reference: decide invalid seeds by running each episode's prefix up to the switch tick with "
                        "--validity-ref (default: the bare policy); static: only checks that need no simulator")
    e.add_argument("--validity-ref", default=None, help="policy of the validity pass (default: --policy; e.g. expert)")
    e.add_argument("--workers", type=_positive, default=1, help="worker processes / Ray actors (torch threads = 1 each)")
    e.add_argument("--backend", choices=["local", "ray"], default="local")
    e.add_argument("--address", default=None, help="Ray cluster address (default: start one on this machine)")
    e.add_argument("--policy-server", default=None,
                   help="ws://host:port of a shared `corevla serve`: every method queries it, and --policy only names "
                        "the records (and the checkpoint folder whose bank.npz is the default --bank)")
    e.add_argument("--bank", default=None, help="detection bank (.npz from `corevla calibrate`) of the recovery methods")
    e.add_argument("--record-latents", type=int, default=0, metavar="K",
                   help="bare method: query K samples (executing sample 0) and save every query's suffix latents "
                        "to OUT/latents/ for benchmarks/bench_detection.py (paper: K=8)")
    e.add_argument("--only-method", default=None,
                   help="comma list: run only these methods' rows of the manifest now; rerun with the others later")
    e.add_argument("--save-frames", action="store_true",
                   help="recovery methods: keep every recovery's anchor, imagined and probe frames (OUT/frames/)")
    e.add_argument("--quarantine", action="store_true", help="move corrupt/foreign records aside and rerun their episodes")
    e.add_argument("--no-progress", action="store_true")
    e.set_defaults(fn=cmd_eval)

    rp = sub.add_parser("report", help="tables, figures and an HTML page from evaluation folders")
    rp.add_argument("dirs", nargs="+", help="folders written by `corevla eval` (episodes.jsonl, manifest.jsonl)")
    rp.add_argument("--out", default=None, help="report folder (default: DIR/report of the first DIR)")
    rp.add_argument("--title", default="LangSwitch evaluation")
    rp.set_defaults(fn=cmd_report)

    cp = sub.add_parser("compare", help="two evaluation folders episode by episode: did a rerun reproduce?")
    cp.add_argument("a", help="folder written by `corevla eval` (the reference)")
    cp.add_argument("b", help="folder written by `corevla eval` (compared against A)")
    cp.add_argument("--out", default=None, help="also write compare.md, compare.csv and differences.csv here")
    cp.add_argument("--fail-on-difference", action="store_true",
                    help="exit 1 when a matched episode differs or an episode is in one folder only")
    cp.set_defaults(fn=cmd_compare)

    m = sub.add_parser("mincomp", help="measure minimum completion times M_A of a policy")
    m.add_argument("--policy", default="expert")
    m.add_argument("--episodes", type=_positive, default=20)
    m.add_argument("--seed-start", type=int, default=1000)
    m.add_argument("--skills", default="pick,push,pull,place,stack")
    m.add_argument("--from-run", default=None,
                   help="read M_A from the bare No-Switch records of this `corevla eval --out` folder instead")
    m.add_argument("--fallback", default=None, metavar="POLICY",
                   help="for a skill the policy never completes, use POLICY's M_A (e.g. expert), recorded as "
                        "M_A_source; without it such a skill is an error")
    m.set_defaults(fn=cmd_mincomp)

    from corevla.bench.demo import DEMO_PAIR, DEMO_SEED, DEMO_TIMING

    pt = sub.add_parser("perturb", help="physical perturbations on LangSwitch: measure phases, run bare vs CoRe, demo")
    pt.add_argument("what", choices=["phases", "run", "demo", "report"],
                    help="demo: one episode (the first of --tasks and --timings, seed --seed-start), video and HTML; "
                         "report: the tables, figures and index.html of the run folder --out, from its records")
    pt.add_argument("--policy", default="minivla")
    pt.add_argument("--method", default=None,
                    help="comma list starting with bare (it decides validity): bare, bare-k8 (the policy queried as "
                         "CoRe queries it, K=8, sample 0 executed), a CoRe variant (core, core+oracle, core+tcp, ...); "
                         "default: run bare,core, report the store's methods")
    pt.add_argument("--tasks", default=None,
                    help="comma list of SKILL+FAMILY, families displace, drop and rearrange (pick, place, stack) and "
                         "collision (all five skills); default: run pick+displace,place+displace,pick+drop,place+drop, "
                         "demo pick+displace")
    pt.add_argument("--timings", default=None, help="comma list; default: run shallow,mid,deep, demo mid")
    pt.add_argument("--episodes", type=_positive, default=20, help="run: valid seeds per cell; phases: clean rollouts per skill")
    pt.add_argument("--skills", default="pick,place,stack", help="phases: skills to measure")
    pt.add_argument("--seed-start", type=int, default=None,
                    help="default: 0 for run and demo (its episode's seed), 2000 for phases (as mincomp)")
    pt.add_argument("--seed-scan", type=_positive, default=400)
    pt.add_argument("--workers", type=_positive, default=1)
    pt.add_argument("--bank", default=None)
    pt.add_argument("--policy-server", default=None,
                    help="run: ws://host:port of a `corevla serve`; every method queries it, --policy names the records")
    pt.add_argument("--out", default=None)
    pt.set_defaults(fn=cmd_perturb)

    d = sub.add_parser("demo", help="one switch episode, bare and with CoRe: videos, imagined frames, HTML page")
    d.add_argument("--out", default="out/demo")
    d.add_argument("--pair", default=DEMO_PAIR)
    d.add_argument("--timing", default=DEMO_TIMING)
    d.add_argument("--seed", type=int, default=DEMO_SEED)
    d.add_argument("--policy", default="minivla")
    d.add_argument("--bank", default=None, help="detection bank (default: the one shipped with the bundled policy)")
    d.add_argument("--policy-server", default=None,
                   help="ws://host:port of `corevla serve`: query it; --policy then names the policy whose M_A sets "
                        "the switch tick (and whose bank.npz is the default --bank)")
    d.set_defaults(fn=cmd_demo)

    r = sub.add_parser("data", help="record scripted-expert demonstrations (LeRobot v3 dataset)")
    r.add_argument("bench", choices=["langswitch"])
    r.add_argument("--episodes-per-skill", type=_positive, required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--skills", default="pick,push,pull,place,stack")
    r.add_argument("--workers", type=_positive, default=1)
    r.add_argument("--seed-start", type=int, default=100_000)
    r.add_argument("--camera-size", type=_positive, default=128)
    r.add_argument("--object-masks", action="store_true",
                   help="also record the instructed objects' per-frame masks and write DIR/object_masks.npz for "
                        "`corevla train --object-masks` (on a finished clean dataset recorded without them: from "
                        "each seed's reset scene)")
    r.add_argument("--takeover-policy", default=None,
                   help="record takeover episodes: this policy runs first, then the expert takes over (DAgger-style); "
                        "use a --seed-start disjoint from the clean demonstrations'")
    r.add_argument("--takeover-queries", type=_query_range, default=(1, 30), metavar="N|LO-HI",
                   help="the policy runs 1..N (or LO..HI) queries, drawn from the seed, before the takeover; "
                        "with --fork-every: it runs up to HI queries, forking first before its LO-th query")
    r.add_argument("--fork-every", type=int, default=0, metavar="N",
                   help="with --takeover-policy: per-query expert labels instead of one takeover; before every N-th "
                        "query of the policy's rollout, record a --fork-length-step expert snippet from a snapshot "
                        "of the scene and undo it")
    r.add_argument("--fork-length", type=int, default=32, metavar="L",
                   help="steps of each fork snippet (default 32)")
    r.add_argument("--fork-sticky", action="store_true",
                   help="every fork of a rollout sends a pyramid's second base to the face of the first chosen at "
                        "the reset scene, so that the forks agree (default: the face it looks at from where it is)")
    r.add_argument("--pyramid-face", choices=["towards", "robot"], default="towards",
                   help="where the expert puts a pyramid's second base: on the anchor's face towards the mover "
                        "(default) or always on its face towards the robot (a spot that depends on the anchor's "
                        "pose alone); recorded in every episode's metadata")
    r.set_defaults(fn=cmd_data)

    c = sub.add_parser("calibrate", help="fit a detection bank from successful rollouts of a policy")
    c.add_argument("--bench", default="langswitch")
    c.add_argument("--policy", required=True,
                   help="a registered name, a checkpoint, module:factory, or ws://HOST:PORT of `corevla serve`")
    c.add_argument("--episodes-per-task", type=_positive, default=CoReConfig().bank_episodes_per_task,
                   help="successful episodes per task (default: the paper's bank size, CoReConfig)")
    c.add_argument("--skills", default="pick,push,pull,place,stack")
    c.add_argument("--out", required=True)
    c.add_argument("--workers", type=_positive, default=1, help="rollout processes (the bank does not depend on it)")
    c.add_argument("--max-tries-per-task", type=int, default=None, metavar="N",
                   help="roll out at most N seeds per task (default: all of seeds 0-500); a task with fewer "
                        "successes than --episodes-per-task is fitted on what it got, with a warning")
    c.set_defaults(fn=cmd_calibrate)

    sub.add_parser("train", help="train the bundled minivla policy (see `corevla train --help`)", add_help=False)
    sub.add_parser("serve", help="serve a policy over openpi's websocket protocol (see `corevla serve --help`)", add_help=False)

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] in PASSTHROUGH:  # these own their argument parsers
        return PASSTHROUGH[argv[0]](argparse.Namespace(), argv[1:])
    a = p.parse_args(argv)
    from corevla.policy.registry import PolicySpecError

    try:
        return a.fn(a)
    except (PolicySpecError, UsageError) as e:  # a --policy no loader accepts, a bad option value
        raise SystemExit(f"corevla {a.cmd}: {e}") from None


if __name__ == "__main__":
    sys.exit(main())
