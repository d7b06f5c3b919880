"""``corevla report DIR [DIR ...]``: the paper's tables and figures, and one HTML page.

Reads each folder's ``manifest.jsonl`` and ``episodes.jsonl`` (records are verified
against the manifest, see :mod:`corevla.bench.store`; bad ones are listed and left out)
and writes into the report folder (default ``DIR/report``):

* ``langswitch.{md,csv}``: the LangSwitch main table (mean ± sample std across timings);
* ``per_cell.{md,csv}``: per-cell success in the paper's layout (S/M/D per method);
* ``no_switch.{md,csv}``: No-Switch per-skill success;
* ``ablation.{md,csv}`` and ``restored_by_family.{md,csv}``: the mechanism ablation
  (SR, #Restored, post-handoff steps; "–" where records lack the fields);
* ``timing.png``, ``restoration_by_family.png``, ``planning_vs_physical.png`` (each only
  when the records hold its data);
* ``episodes.csv`` (one row per stored episode), ``report.md`` (all tables) and
  ``index.html``, which links everything and embeds the per-episode videos whose
  ``video`` field (a path relative to the run folder) points to an existing file.
"""

from __future__ import annotations

import csv
import html
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

from corevla.bench import plots
from corevla.bench.manifest import Manifest, ManifestError
from corevla.bench.store import ResultStore, StoreProblem, read_records
from corevla.bench.tables import (
    Table,
    ablation_table,
    detection_table,
    langswitch_rows,
    no_switch_table,
    paired_table,
    per_cell_paper_table,
    restored_by_family_table,
)

EPISODE_FIELDS = (
    "episode_id", "policy", "method", "task", "family", "timing", "seed", "policy_seed", "switch_tick", "valid",
    "invalid_reason", "success", "steps", "n_restored", "post_handoff_steps", "wall_s", "video",
)  # fmt: skip
MAX_VIDEOS = 120


@dataclass
class RunInfo:
    folder: Path
    manifest: Manifest | None
    n_records: int
    problems: list[StoreProblem] = field(default_factory=list)

    @property
    def expected(self) -> int | None:
        return len(self.manifest.episodes) if self.manifest else None


def load_runs(dirs: list[Path]) -> tuple[list[tuple[dict, Path]], list[RunInfo]]:
    """(record, its run folder) for every good record, and what was found per folder."""
    out: list[tuple[dict, Path]] = []
    infos: list[RunInfo] = []
    seen: set[str] = set()
    for d in dirs:
        d = Path(d)
        if not (d / "episodes.jsonl").exists():
            raise FileNotFoundError(f"{d} has no episodes.jsonl: pass folders written by `corevla eval --out DIR`")
        man_path = d / "manifest.jsonl"
        if man_path.exists():
            try:
                man = Manifest.read(man_path)
            except ManifestError as e:
                raise ManifestError(f"cannot report {d}: {e}") from None
            good, problems = ResultStore(d / "episodes.jsonl", man).scan()
            recs = [good[e.id] for e in man.episodes if e.id in good]
        else:  # results of the first `corevla eval` version: plain, unverified records
            man, problems = None, []
            recs = read_records(d / "episodes.jsonl")
        info = RunInfo(d, man, 0, problems)
        for r in recs:
            key = r.get("episode_id") or f"{r['policy']}/{r['method']}/{r['task']}/{r.get('timing')}/{r['seed']}"
            if key in seen:
                info.problems.append(StoreProblem(0, "duplicate", f"{key} is also in an earlier folder (that one is used)", ""))
                continue
            seen.add(key)
            out.append((r, d))
            info.n_records += 1
        infos.append(info)
    return out, infos


def _html_table(t: Table, stem: str) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in t.header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in t.rows)
    if not t.rows:
        body = f'<tr><td colspan="{len(t.header)}">(no episodes)</td></tr>'
    notes = "".join(f'<p class="note">{html.escape(n)}</p>' for n in t.notes)
    return (
        f'<section class="table" id="{stem}"><h2>{html.escape(t.title)}</h2>'
        f'<p class="files"><a href="{stem}.md">{stem}.md</a> · <a href="{stem}.csv">{stem}.csv</a></p>'
        f'<div class="scroll"><table class="results"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'
        f"{notes}</section>"
    )


CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2rem auto;max-width:1200px;color:#222;padding:0 1rem}
h1{font-size:1.6rem}h2{font-size:1.15rem;margin-top:2rem;border-bottom:1px solid #ddd;padding-bottom:.2rem}
table.results,table.runs{border-collapse:collapse;font-size:.82rem}
table.results td,table.results th,table.runs td,table.runs th{border:1px solid #ccc;padding:.25rem .45rem;text-align:center;white-space:nowrap}
table.results th,table.runs th{background:#f3f3f3}
.scroll{overflow-x:auto}.note{font-size:.8rem;color:#555;max-width:60rem}.files{font-size:.8rem}
figure{display:inline-block;margin:1rem 1.5rem 1rem 0;vertical-align:top}figure img{max-width:560px;border:1px solid #eee}
figcaption{font-size:.8rem;color:#555}.problem{color:#a00}
.videos{display:flex;flex-wrap:wrap;gap:1rem}.videos figure{margin:0}video{width:256px;background:#000}
"""


def write_report(dirs: list[Path], out: Path | None = None, title: str = "LangSwitch evaluation") -> Path:
    """Write the report of the runs in ``dirs`` into ``out`` (default ``dirs[0]/report``)."""
    if not dirs:
        raise ValueError("give at least one evaluation folder")
    out = Path(out) if out is not None else Path(dirs[0]) / "report"
    out.mkdir(parents=True, exist_ok=True)
    pairs, infos = load_runs([Path(d) for d in dirs])
    records = [r for r, _ in pairs]

    tables = {
        "langswitch": langswitch_rows(records),
        "per_cell": per_cell_paper_table(records),
        "no_switch": no_switch_table(records),
        "ablation": ablation_table(records),
        "paired": paired_table(records),
        "restored_by_family": restored_by_family_table(records),
        "detection": detection_table(records),
    }
    for stem, t in tables.items():
        (out / f"{stem}.md").write_text(t.markdown())
        (out / f"{stem}.csv").write_text(t.csv())
    (out / "report.md").write_text(f"# {title}\n\n" + "\n".join(t.markdown() for t in tables.values()))
    _write_episodes_csv(records, out / "episodes.csv")

    figures = {
        "timing": ("Success per injection timing (mean over pairs), bare vs recovery methods", plots.plot_timing),
        "restoration_by_family": ("#Restored per episode by switch family", plots.plot_restoration_by_family),
        "planning_vs_physical": ("Planning vs physical time per recovery", plots.plot_planning_vs_physical),
        "trigger_timing": ("First trigger step against outcome, per pair, of the first recovery method "
                           "(right of the dotted cap: no trigger)", plots.plot_trigger_timing),
    }
    made = {}
    for stem, (caption, fn) in figures.items():
        path = out / f"{stem}.png"
        if path.exists():
            path.unlink()
        if fn(records, path) is not None:
            made[stem] = caption

    (out / "index.html").write_text(_html(title, infos, tables, figures, made, pairs, out))
    return out


def _file_links(tables, pngs, extra: list[tuple[str, str]]) -> str:
    """The "Files:" line: each table's .md and .csv, each figure's .png, then ``extra``."""
    return " · ".join([f'<a href="{s}.md">{s}.md</a> <a href="{s}.csv">(csv)</a>' for s in tables]
                      + [f'<a href="{s}.png">{s}.png</a>' for s in pngs]
                      + [f'<a href="{href}">{text}</a>' for href, text in extra])


def _page(title: str, body: str) -> str:
    """A whole HTML page: head with the report's CSS, the title as h1, then ``body``."""
    e = html.escape
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{e(title)}</title>
<link rel="icon" href="data:,"><style>{CSS}</style></head>
<body>
<h1>{e(title)}</h1>
{body}
</body></html>
"""


def perturbation_page(title: str, tables: dict[str, Table], figures: dict[str, str], n_records: int,
                      n_valid: int) -> str:
    """``index.html`` of a ``corevla perturb run`` folder: its tables (each beside its .md
    and .csv, written by the caller) and figures (``{stem}.png``, with their captions)."""
    e = html.escape
    figs = "".join(f'<figure><img src="{s}.png" alt="{e(c)}"><figcaption>{e(c)}</figcaption></figure>'
                   for s, c in figures.items())
    links = _file_links(tables, figures, [("table.md", "table.md"), ("results.jsonl", "results.jsonl")])
    return _page(title, f"""<p>{n_records} stored episodes, {n_valid} valid; a seed enters the tables when every method's episode on it is
valid (docs/perturbations.md, "Protocol").</p>
<p class="files">Files: {links}</p>
{"".join(_html_table(t, s) for s, t in tables.items())}
<section id="figures"><h2>Figures</h2>{figs}</section>""")


def _write_episodes_csv(records: list[dict], path: Path) -> None:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(EPISODE_FIELDS)
    for r in records:
        w.writerow(["" if r.get(f) is None else r.get(f) for f in EPISODE_FIELDS])
    path.write_text(buf.getvalue())


def _html(title, infos, tables, figures, made, pairs, out: Path) -> str:
    e = html.escape
    runs = []
    for i in infos:
        m = i.manifest
        exp = i.expected
        status = f"{i.n_records}/{exp}" if exp is not None else f"{i.n_records} (no manifest: unverified)"
        skipped = len(m.header.get("skipped", [])) if m else "–"
        validity = m.header.get("validity", {}).get("mode", "?") if m else "–"
        ref = (m.header.get("validity", {}).get("reference") or "") if m else ""
        runs.append(
            f"<tr><td>{e(str(i.folder))}</td><td>{e(m.hash if m else '–')}</td>"
            f"<td>{e(m.header.get('policy', '') if m else '')}</td><td>{e(','.join(m.header.get('methods', [])) if m else '')}</td>"
            f"<td>{e(status)}</td><td>{e(str(skipped))}</td><td>{e(validity + (' (' + ref + ')' if ref else ''))}</td>"
            f"<td>{len(i.problems)}</td></tr>"
        )
    problems = [f"<li>{e(str(i.folder))}: {e(str(p))}</li>" for i in infos for p in i.problems]
    figs = []
    for stem, (caption, _) in figures.items():
        if stem in made:
            figs.append(f'<figure><img src="{stem}.png" alt="{e(caption)}"><figcaption>{e(caption)}</figcaption></figure>')
        else:
            figs.append(f'<p class="note">{e(caption)}: no data in the records yet.</p>')
    videos, missing = [], 0
    for r, d in pairs:
        v = r.get("video")
        if not v:
            continue
        p = (d / v).resolve()
        if not p.is_file():
            missing += 1
            continue
        if len(videos) >= MAX_VIDEOS:
            continue
        rel = os.path.relpath(p, out.resolve())
        cap = f"{r.get('episode_id', r['task'])}: {'success' if r.get('success') else 'failure'}"
        videos.append(
            f'<figure><video controls preload="metadata" src="{e(rel)}"></video><figcaption>{e(cap)}</figcaption></figure>'
        )
    n_video = sum(1 for r, _ in pairs if r.get("video"))
    video_html = (
        f'<div class="videos">{"".join(videos)}</div>' if videos else '<p class="note">No episode videos were saved.</p>'
    )
    if n_video > len(videos):
        video_html += f'<p class="note">{n_video - len(videos)} more video(s) not embedded ({missing} missing on disk).</p>'
    links = _file_links(tables, made, [("episodes.csv", "episodes.csv"), ("report.md", "report.md")])
    n = len(pairs)
    n_valid = sum(1 for r, _ in pairs if r.get("valid", True))
    return _page(title, f"""<p>{n} stored episodes, {n_valid} valid ({n - n_valid} invalid at run time, left out of the tables).</p>
<p class="files">Files: {links}</p>
<section id="runs"><h2>Runs</h2><div class="scroll"><table class="runs"><thead><tr><th>Folder</th><th>Manifest</th><th>Policy</th>
<th>Methods</th><th>Episodes stored</th><th>Seeds skipped</th><th>Validity pass</th><th>Store problems</th></tr></thead>
<tbody>{"".join(runs)}</tbody></table></div>
{'<ul class="problem">' + "".join(problems) + "</ul>" if problems else ""}</section>
{"".join(_html_table(t, s) for s, t in tables.items())}
<section id="figures"><h2>Figures</h2>{"".join(figs)}</section>
<section id="videos"><h2>Episode videos</h2>{video_html}</section>""")
