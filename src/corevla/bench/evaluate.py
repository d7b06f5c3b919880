"""``corevla eval``: build (or read) an episode manifest, run it, write summary.md.

Each cell (skill, or pair x timing) collects ``episodes`` valid episodes by scanning seeds
upward from ``seed_start`` (:mod:`corevla.bench.manifest`; the invalid-seed rule is applied
once, by the validity pass, so every method runs the same episodes). The episodes run on
local worker processes or Ray (:mod:`corevla.bench.runner`) into the append-only store
``episodes.jsonl`` (:mod:`corevla.bench.store`). Re-running the same command resumes:
finished episodes are not run again.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from corevla.bench.manifest import SEED_BAND, Cell, Manifest, ManifestError, build_manifest
from corevla.bench.tables import summary_markdown

EvalCell = Cell  # the first version's name


def _methods(method: str | Sequence[str]) -> list[str]:
    ms = [m.strip() for m in method.split(",")] if isinstance(method, str) else list(method)
    ms = [m for m in ms if m]
    if not ms:
        raise ValueError("give at least one method, e.g. --method bare or --method bare,core")
    return ms


def _check_methods(policy: str, methods: list[str], will_run: bool) -> None:
    """Every method known before a manifest is built; when its episodes run now, also no
    recovery method for the scripted expert (a ``--manifest-only`` build only writes the
    lines; running them later checks the bank and builds the controllers)."""
    from corevla.bench.controllers import parse_method
    from corevla.bench.manifest import ManifestError

    for m in methods:
        try:
            parse_method(m)
        except ValueError as e:
            raise ManifestError(str(e)) from None
        if will_run and policy == "expert" and m != "bare":
            raise ManifestError(f"the scripted expert runs bare only, not {m!r}")


def _min_completion(policy: str) -> dict[str, int]:
    """The policy's M_A, which places the switch ticks; a ManifestError before any output when unmeasured."""
    from corevla.envs.langswitch.pairs import MinCompletionMissing, load_min_completion

    try:
        return load_min_completion(policy)
    except MinCompletionMissing as e:
        raise ManifestError(str(e)) from None


def _bank_beside(policy: str, methods: list[str]) -> Path:
    """The recovery methods' bank when --bank is not given: the one shipped beside the
    policy (announced), else a ManifestError before any episode runs."""
    from corevla.bench.controllers import default_bank
    from corevla.bench.manifest import ManifestError
    from corevla.bench.runner import say

    bank = default_bank(policy)
    if bank is None:
        recovery = ",".join(m for m in methods if m != "bare")
        raise ManifestError(f"method(s) {recovery} need a detection bank and none ships beside policy {policy!r}: "
                            f"pass --bank BANK.npz, made by `corevla calibrate --policy {policy} --out BANK.npz`")
    say(f"detection bank: {bank} (shipped beside the policy; pass --bank to use another)")
    return bank


def evaluate(
    policy: str,
    cells: list[Cell],
    episodes: int,
    seed_start: int,
    out: Path,
    method: str | Sequence[str] = "bare",
    max_seed_scan: int = SEED_BAND[1] - SEED_BAND[0],
    camera_size: int = 128,
    *,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    manifest: Path | Manifest | None = None,
    validity: str = "reference",
    validity_ref: str | None = None,
    manifest_only: bool = False,
    quarantine: bool = False,
    policy_server: str | None = None,
    bank: str | Path | None = None,
    progress: bool = True,
    record_latents: int = 0,
    save_frames: bool = False,
    only_methods: list[str] | None = None,
) -> list[dict]:
    """Run the manifest (given, or built from the cells) into ``out``; records in manifest order."""
    from corevla.bench.controllers import check_policy
    from corevla.bench.runner import RunError, make_pool, readable_bank, run_lock, run_manifest, say, validity_pass

    out = Path(out)
    if manifest is None:
        methods = _methods(method)
        _check_methods(policy, methods, will_run=not manifest_only)
        if not manifest_only:
            check_policy(policy, policy_server)
        if bank is None and not manifest_only and any(m != "bare" for m in methods):
            bank = _bank_beside(policy, methods)
        if bank is not None and not manifest_only:
            readable_bank(bank, ManifestError)  # before the validity pass, not in every worker
        m_a = _min_completion(policy) if any(c.timing is not None for c in cells) else None
    pool = make_pool(backend, workers, address, policy_server)
    try:
        with run_lock(out):
            if manifest is None:
                man = build_manifest(
                    policy,
                    methods,
                    [Cell(c.task, c.timing) for c in cells],
                    episodes,
                    m_a=m_a,
                    seed_start=seed_start,
                    seed_stop=seed_start + max_seed_scan,
                    camera_size=camera_size,
                    validity=validity,
                    reference=validity_ref,
                    validity_pass=validity_pass(out, pool, quarantine, progress) if validity == "reference" else None,
                    bank=bank if any(m != "bare" for m in methods) else None,
                )
            else:
                man = manifest if isinstance(manifest, Manifest) else Manifest.read(Path(manifest))
            band = man.header.get("seed_band")
            for label, short in man.header.get("shortfall", {}).items():
                say(f"warning: cell {label} is {short} valid episode(s) short in the seed band {band}")
            if manifest_only:
                from corevla.bench.runner import install_manifest

                install_manifest(man, out)
                return []
            summary = run_manifest(man, out, pool, quarantine=quarantine, progress=progress, bank=bank,
                                   record_latents=record_latents, save_frames=save_frames,
                                   only_methods=only_methods)
            (out / "summary.md").write_text(summary_markdown(summary.records))
            if summary.errors:
                raise RunError(
                    f"{len(summary.errors)} episode(s) raised and are not in the store (see {out / 'errors.log'}); "
                    "rerun the same command to retry them. The first: "
                    + summary.errors[0].strip().splitlines()[-1]
                )
            return summary.records
    finally:
        pool.close()
