"""The run report: ``report.html`` (self-contained) and ``report.md`` from the run summary.

Written for a survey engineer who does not know the tool: first how good the map is
(distance checks passed, RMSE; relations or ground-truth errors when given), then the map,
then the warnings (stretches where the map leans on odometry alone, skipped records,
anomalies in the log), then the details (input, algorithm, configuration, timings).

``report.html`` needs nothing else: images are embedded as base64 ``data:`` URIs, the CSS is
inline, and there is no script and no network reference, so it can be mailed or opened on
an offline laptop underground. ``report.md`` links the images by their file names beside it.

Expected keys of ``run`` (the content of ``run.json``). Every key is optional: a missing key
or section is left out of the report, never guessed::

    title             str       report heading (default: 'Map report: <input file name>')
    tool, version     str       'stsoslam-offline', '0.1.0'
    created           str       when the run finished (ISO 8601)
    input             dict      path, format, sha256, size_bytes, scans, odometry,
                                start_s, end_s, duration_s [s], path_length_m,
                                beams, fov_deg, angular_resolution_deg, min_range_m,
                                max_range_m, scan_topic, odom_topic,
                                reordered (int), anomalies (list[str]),
                                skipped_count (int), skipped_first (list of
                                {'where': 'file:line', 'reason': str} or str)
                                (``skipped`` — the same list — is accepted instead)
    algorithm         str       'stsoslam' | 'cdfastslam' | 'fastslam2' | 'fastslam1'
    particles, seed   int
    odometry_mode     str       'raw' | 'icp'
    config            dict      effective config (nested sections), shown as YAML
    config_sha256     str
    counts            dict      name -> number (scans, updates, landmarks_line, ...)
    timings_s         dict      stage -> seconds
    degenerate_stretches  list of [t_start, t_end] [s] (absolute, same clock as input)
                                (``degenerate`` is accepted as well)
    first_stamp_s     float     first scan stamp [s]: the origin of the relative times in
                                the warnings when ``input.start_s`` is missing
    distance_checks   dict      floor-plan checks (evaluation.floorplan CheckReport.to_dict):
                                plan, total, found, passed, rmse_mm, mae_mm,
                                max_abs_error_mm, mean_error_mm, scale,
                                rmse_scale_removed_mm (at top level or under 'summary'),
                                checks: list of {name, surveyed_mm, measured_mm, error_mm,
                                found, passed?, tolerance_mm?, note?}
    relations         dict      relations metric (evaluation.relations.evaluate_relations):
                                translational_m {mean, std, max, n},
                                rotational_deg {mean, std, max, n}, relations_used,
                                relations_total, unmatched, short {...}, long {...}
    groundtruth       dict      evaluation.trajectory.evaluate_groundtruth: associated,
                                ate {translation_m {rmse, mean, max, ...}, rotation_deg},
                                rpe {translation_m, rotation_deg}
    warnings          list[str] anything else the pipeline wants the reader to see

``images`` maps a name to a PNG: ``'map'`` (shown right after the headline),
``'floorplan'`` (the distance-check overlay, shown with the checks), ``'uncertainty'``
and any other (shown in the details).
"""
from __future__ import annotations

import base64
import html
import math
import os
from pathlib import Path
from typing import Any

import yaml

from stsoslam_offline.errors import OutputError
from stsoslam_offline.atomic import atomic_open

_MAX_LISTED = 10      # warnings list at most this many locations each

_CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1100px;margin:1.5em auto;
padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em;margin-bottom:.2em}h2{border-bottom:2px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
.sub{color:#666;margin-top:0}
.cards{display:flex;flex-wrap:wrap;gap:.8em;margin:1em 0}
.card{border:1px solid #ccc;border-radius:6px;padding:.6em 1em;min-width:9em;background:#fafafa}
.card .v{font-size:1.6em;font-weight:600}.card .k{color:#555;font-size:.85em}
.card.good{border-color:#3a3;background:#f2fbf2}.card.bad{border-color:#c33;background:#fdf2f2}
.card.warn{border-color:#d90;background:#fffaf0}
.note{color:#555;font-style:italic}
.warn-box{border-left:5px solid #d90;background:#fffaf0;padding:.5em 1em;margin:.6em 0}
.ok-box{border-left:5px solid #3a3;background:#f2fbf2;padding:.5em 1em;margin:.6em 0}
table{border-collapse:collapse;margin:.6em 0}th,td{border:1px solid #ccc;padding:.25em .6em;text-align:left}
th{background:#f0f0f0}td.n{text-align:right;font-variant-numeric:tabular-nums}
tr.fail td{background:#fdf2f2}tr.miss td{background:#fffaf0}
img{max-width:100%;border:1px solid #ddd}
pre{background:#f6f6f6;padding:.6em;overflow-x:auto;font-size:.85em}
details{margin:.6em 0}summary{cursor:pointer;font-weight:600}
"""


# --------------------------------------------------------------------------- helpers

def _num(v: Any) -> float | None:
    """``v`` as a finite float, or None (missing, None, NaN, not a number)."""
    if isinstance(v, bool) or v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _fmt(v: Any, nd: int = 1, unit: str = '') -> str:
    f = _num(v)
    if f is None:
        return '—'
    return f'{f:,.{nd}f}{(" " + unit) if unit else ""}'


def _int(v: Any) -> str:
    f = _num(v)
    return '—' if f is None else f'{int(round(f)):,}'


def _stamp(v: Any) -> str:
    f = _num(v)
    return '—' if f is None else f'{f:.3f}'


def _duration(seconds: Any) -> str:
    f = _num(seconds)
    if f is None:
        return '—'
    f = max(f, 0.0)
    h, rem = divmod(int(round(f)), 3600)
    m, s = divmod(rem, 60)
    return f'{h}:{m:02d}:{s:02d}' if h else f'{m}:{s:02d}'


def _d(run: dict, key: str) -> dict:
    v = run.get(key)
    return v if isinstance(v, dict) else {}


def _stat(d: Any, key: str) -> Any:
    """``d[key]``, or ``d[key]['mean']`` when it is a statistics dict."""
    v = d.get(key) if isinstance(d, dict) else None
    if isinstance(v, dict):
        return v.get('mean', v.get('rmse'))
    return v


class _Doc:
    """Builds the HTML and the Markdown side by side from the same calls."""

    def __init__(self) -> None:
        self.h: list[str] = []
        self.m: list[str] = []

    def heading(self, text: str, level: int = 2) -> None:
        self.h.append(f'<h{level}>{html.escape(text)}</h{level}>')
        self.m.append(f'\n{"#" * level} {text}\n')

    def para(self, text: str, cls: str | None = None) -> None:
        c = f' class="{cls}"' if cls else ''
        self.h.append(f'<p{c}>{html.escape(text)}</p>')
        self.m.append(f'{"> " + text if cls == "note" else text}\n')   # no italics: names have _

    def box(self, lines: list[str], kind: str = 'warn') -> None:
        items = ''.join(f'<li>{html.escape(s)}</li>' for s in lines)
        self.h.append(f'<div class="{kind}-box"><ul>{items}</ul></div>')
        self.m.append(''.join(f'- {"⚠ " if kind == "warn" else ""}{s}\n' for s in lines))

    def cards(self, cards: list[tuple[str, str, str]]) -> None:
        """(value, label, css class: '', 'good', 'bad', 'warn')."""
        if not cards:
            return
        body = ''.join(f'<div class="card {c}"><div class="v">{html.escape(v)}</div>'
                       f'<div class="k">{html.escape(k)}</div></div>' for v, k, c in cards)
        self.h.append(f'<div class="cards">{body}</div>')
        self.m.append('| | |\n|---:|---|\n'
                      + ''.join(f'| **{v}** | {k} |\n' for v, k, _ in cards))

    def table(self, header: list[str], rows: list[list[str]], numeric: set[int] = frozenset(),
              row_classes: list[str] | None = None) -> None:
        if not rows:
            return
        th = ''.join(f'<th>{html.escape(h)}</th>' for h in header)
        body = []
        for i, r in enumerate(rows):
            cls = f' class="{row_classes[i]}"' if row_classes and row_classes[i] else ''
            tds = ''.join(f'<td{" class=n" if j in numeric else ""}>{html.escape(str(v))}</td>'
                          for j, v in enumerate(r))
            body.append(f'<tr{cls}>{tds}</tr>')
        self.h.append(f'<table><tr>{th}</tr>{"".join(body)}</table>')
        esc = lambda s: str(s).replace('|', '\\|')   # noqa: E731
        self.m.append('| ' + ' | '.join(map(esc, header)) + ' |\n|'
                      + '|'.join('---:' if j in numeric else '---' for j in range(len(header)))
                      + '|\n' + ''.join('| ' + ' | '.join(map(esc, r)) + ' |\n' for r in rows))

    def image(self, path: Path, alt: str, md_dir: Path) -> None:
        try:
            data = Path(path).read_bytes()
        except OSError as err:
            raise OutputError(f'{path}: cannot read image for the report: '
                              f'{err.strerror or err}', path=str(path)) from err
        mime = 'image/png' if data[:8] == b'\x89PNG\r\n\x1a\n' else (
            'image/svg+xml' if data.lstrip()[:1] == b'<' else 'image/jpeg')
        b64 = base64.b64encode(data).decode('ascii')
        self.h.append(f'<p><img alt="{html.escape(alt, quote=True)}" '
                      f'src="data:{mime};base64,{b64}"></p>')
        rel = os.path.relpath(Path(path).resolve(), Path(md_dir).resolve())
        self.m.append(f'![{alt}]({Path(rel).as_posix()})\n')

    def pre(self, text: str, summary: str | None = None) -> None:
        block = f'<pre>{html.escape(text)}</pre>'
        self.h.append(f'<details><summary>{html.escape(summary)}</summary>{block}</details>'
                      if summary else block)
        self.m.append((f'<details><summary>{summary}</summary>\n\n' if summary else '')
                      + f'```yaml\n{text.rstrip()}\n```\n' + ('\n</details>\n' if summary else ''))


# --------------------------------------------------------------------------- sections

def _checks_summary(dc: dict) -> dict:
    s = dc.get('summary')
    return s if isinstance(s, dict) else dc


def _check_passed(c: dict) -> bool | None:
    if 'passed' in c and c['passed'] is not None:
        return bool(c['passed'])
    tol, err = _num(c.get('tolerance_mm')), _num(c.get('error_mm'))
    if tol is None or err is None:
        return None
    return abs(err) <= tol


def _headline(doc: _Doc, run: dict) -> None:
    doc.heading('How good is this map?')
    cards: list[tuple[str, str, str]] = []
    said: list[str] = []
    verdict: list[str] = []
    dc = _d(run, 'distance_checks')
    if dc:
        s = _checks_summary(dc)
        checks = [c for c in dc.get('checks', []) if isinstance(c, dict)]
        total = _num(s.get('total')) if s.get('total') is not None else len(checks)
        found = _num(s.get('found'))
        if found is None and checks:
            found = sum(bool(c.get('found')) for c in checks)
        passed = _num(s.get('passed'))
        if passed is None and checks:
            verdicts = [_check_passed(c) for c in checks]
            passed = sum(v is True for v in verdicts) if any(v is not None for v in verdicts) else None
        if passed is not None and total:
            ok = passed == total
            cards.append((f'{int(passed)} / {int(total)}', 'distance checks passed',
                          'good' if ok else 'bad'))
        if found is not None and total and found < total:
            cards.append((f'{int(found)} / {int(total)}', 'checks with both walls found', 'warn'))
        if _num(s.get('rmse_mm')) is not None:
            cards.append((_fmt(s.get('rmse_mm'), 0, 'mm'), 'RMSE of surveyed distances', ''))
        if _num(s.get('max_abs_error_mm')) is not None:
            cards.append((_fmt(s.get('max_abs_error_mm'), 0, 'mm'), 'largest distance error', ''))
        if _num(s.get('scale')) is not None:
            cards.append((f'{(_num(s.get("scale")) - 1.0) * 100:+.2f} %', 'map scale vs survey', ''))
        said.append('surveyed distances of the floor plan'
                    + (f' {dc["plan"]}' if dc.get('plan') else ''))
        if checks or total:
            n_fail = sum(1 for c in checks if c.get('found', True) and _check_passed(c) is False)
            n_miss = sum(1 for c in checks if not c.get('found', True))
            verdict.append(f'{_int(passed) if passed is not None else "?"} of {_int(total)} '
                           'surveyed distances agree with the map within tolerance'
                           + (f'; {n_fail} outside tolerance' if n_fail else '')
                           + (f'; {n_miss} could not be measured (wall not found)' if n_miss else '')
                           + '.')
    rel = _d(run, 'relations')
    if rel:
        t, r = _stat(rel, 'translational_m'), _stat(rel, 'rotational_deg')
        if _num(t) is not None:
            cards.append((_fmt(t, 3, 'm'), 'mean relative-pose error (translation)', ''))
        if _num(r) is not None:
            cards.append((_fmt(r, 2, '°'), 'mean relative-pose error (rotation)', ''))
        said.append(f'{_int(rel.get("relations_used"))} benchmark relations')
    gt = _d(run, 'groundtruth')
    if gt:
        ate = gt.get('ate', {}) if isinstance(gt.get('ate'), dict) else {}
        tr = ate.get('translation_m', {})
        v = tr.get('rmse') if isinstance(tr, dict) else tr
        if _num(v) is not None:
            cards.append((_fmt(v, 3, 'm'), 'trajectory error vs ground truth (ATE RMSE)', ''))
        said.append('a ground-truth trajectory')
    inp = _d(run, 'input')
    counts = _d(run, 'counts')
    deg = _degenerate(run)
    if deg:
        total_deg = sum(max(b - a, 0.0) for a, b in deg)
        dur = _log_duration(run)
        share = f' ({100 * total_deg / dur:.0f} % of the log)' if dur else ''
        cards.append((_duration(total_deg), f'(m:s) where the map leans on odometry alone{share}',
                      'warn'))
    if said:
        doc.cards(cards)
        for v in verdict:
            doc.para(v)
        doc.para('Accuracy measured against: ' + '; '.join(said) + '.', cls='note')
    else:
        doc.cards(cards)
        doc.para('No accuracy reference was given (no floor plan, relations or ground truth), '
                 'so this report cannot say how accurate the map is; the numbers below describe '
                 'the run. Run "stsoslam-offline check OUT --floorplan PLAN.geojson" to measure '
                 'surveyed distances in the map.', cls='note')
    facts = []
    scans = _scans(run)
    if scans is not None:
        facts.append((_int(scans), 'scans', ''))
    dur = _log_duration(run)
    if dur is not None:
        facts.append((_duration(dur), 'log duration (m:s)', ''))
        if (_num(inp.get('path_length_m')) or 0.0) > 0.0:      # 0: not computed by the reader
            facts.append((_fmt(inp.get('path_length_m'), 0, 'm'), 'distance driven (odometry)', ''))
    for key, label in (('landmarks_line', 'walls (line landmarks)'),
                       ('landmarks_point', 'corners'),
                       ('landmarks', 'landmarks (walls and corners)')):
        if counts.get(key) is not None:
            facts.append((_int(counts[key]), label, ''))
    doc.cards(facts)


def _scans(run: dict) -> float | None:
    """Scan count: the reader's, else the filter's (``counts.scans``) when the reader's
    streaming metadata was not filled (0 with scans mapped is not a real count)."""
    n_in = _num(_d(run, 'input').get('scans'))
    n_f = _num(_d(run, 'counts').get('scans'))
    if n_in and n_in > 0:
        return n_in
    return n_f if n_f is not None else n_in


def _log_duration(run: dict) -> float | None:
    """Log duration [s], or None when unknown (a 0 s log with several scans is unknown)."""
    inp = _d(run, 'input')
    dur = _num(inp.get('duration_s'))
    if dur is None and _num(inp.get('start_s')) is not None and _num(inp.get('end_s')) is not None:
        dur = _num(inp['end_s']) - _num(inp['start_s'])
    if dur is not None and dur <= 0 and (_scans(run) or 0) > 1:
        return None
    return dur


def _start_stamp(run: dict) -> float | None:
    """The log's first stamp [s] (input.start_s, else first_stamp_s) for relative times."""
    t0 = _num(_d(run, 'input').get('start_s'))
    return t0 if t0 is not None else _num(run.get('first_stamp_s'))


def _degenerate(run: dict) -> list[tuple[float, float]]:
    raw = run.get('degenerate_stretches', run.get('degenerate')) or []
    out = []
    for s in raw:
        try:
            a, b = (float(v) for v in s)
        except (TypeError, ValueError):
            continue
        out.append((a, b))
    return out


def _warnings(doc: _Doc, run: dict) -> None:
    inp = _d(run, 'input')
    t0 = _start_stamp(run)
    lines: list[str] = []
    deg = _degenerate(run)
    if deg:
        total = sum(max(b - a, 0.0) for a, b in deg)
        where = ', '.join(
            (f'{_duration(a - t0)}–{_duration(b - t0)}' if t0 is not None else f'{a:.1f}–{b:.1f} s')
            for a, b in deg[:_MAX_LISTED])
        more = f' and {len(deg) - _MAX_LISTED} more' if len(deg) > _MAX_LISTED else ''
        lines.append(f'{len(deg)} stretch(es), {_duration(total)} (m:s) in total, where the scans '
                     'did not constrain the position along the direction of travel (e.g. a long '
                     'featureless drive): there the map relies on wheel odometry alone and '
                     f'distances along the drive are least reliable. At {where}{more}'
                     + (' (m:s from the start of the log).' if t0 is not None else '.'))
    skipped = inp.get('skipped_first', inp.get('skipped')) or []
    n_skipped = _num(inp.get('skipped_count'))
    if n_skipped is None:
        n_skipped = len(skipped)
    if n_skipped:
        locs = []
        for s in skipped[:_MAX_LISTED]:
            if isinstance(s, dict):
                locs.append(f'{s.get("where", "?")} ({s.get("reason", "")})')
            else:
                locs.append(str(s))
        lines.append(f'{int(n_skipped)} bad record(s) in the log were skipped (--lenient)'
                     + (': first at ' + '; '.join(locs) if locs else '.'))
    anomalies = inp.get('anomalies') or []
    for a in anomalies[:_MAX_LISTED]:
        lines.append(f'Log anomaly: {a}')
    if len(anomalies) > _MAX_LISTED:
        lines.append(f'... and {len(anomalies) - _MAX_LISTED} more log anomalies (see run.json).')
    if _num(inp.get('reordered')):
        lines.append(f'{_int(inp.get("reordered"))} record(s) were out of time order in the log '
                     'and were re-ordered by their time stamps.')
    dc = _d(run, 'distance_checks')
    missing = [str(c.get('name', '?')) for c in dc.get('checks', []) if isinstance(c, dict)
               and not c.get('found', True)]
    if missing:
        lines.append(f'Distance check(s) {", ".join(missing)}: a wall was not found in the map '
                     'near the surveyed end points, so the span could not be measured.')
    for w in run.get('warnings') or []:
        lines.append(str(w))
    doc.heading('Warnings')
    if lines:
        doc.box(lines, 'warn')
    else:
        doc.box(['No warnings: no degenerate stretch, no skipped record, no log anomaly.'], 'ok')


def _distance_table(doc: _Doc, run: dict, images: dict[str, Path], md_dir: Path) -> None:
    dc = _d(run, 'distance_checks')
    if not dc:
        return
    doc.heading('Surveyed distance checks')
    checks = [c for c in dc.get('checks', []) if isinstance(c, dict)]
    rows, classes = [], []
    for c in checks:
        verdict = _check_passed(c)
        found = bool(c.get('found', c.get('measured_mm') is not None))
        rows.append([str(c.get('name', '?')), _fmt(c.get('surveyed_mm'), 0),
                     _fmt(c.get('measured_mm'), 0) if found else 'not found',
                     _fmt(c.get('error_mm'), 0) if found else '—',
                     _fmt(c.get('tolerance_mm'), 0),
                     ('pass' if verdict else 'FAIL') if verdict is not None and found else
                     ('—' if found else 'not measured'),
                     str(c.get('note') or '')])
        classes.append('' if verdict or verdict is None else 'fail')
        if not found:
            classes[-1] = 'miss'
    doc.table(['check', 'surveyed [mm]', 'measured [mm]', 'error [mm]', 'tolerance [mm]',
               'result', 'note'], rows, numeric={1, 2, 3, 4}, row_classes=classes)
    s = _checks_summary(dc)
    srows = [[label, _fmt(s.get(key), nd)] for key, label, nd in (
        ('rmse_mm', 'RMSE [mm]', 1), ('mae_mm', 'mean absolute error [mm]', 1),
        ('max_abs_error_mm', 'largest absolute error [mm]', 1),
        ('mean_error_mm', 'mean signed error [mm] (+: map too long)', 1),
        ('scale', 'scale (measured / surveyed)', 5),
        ('rmse_scale_removed_mm', 'RMSE with the scale removed [mm]', 1)) if key in s]
    doc.table(['summary', 'value'], srows, numeric={1})
    if 'floorplan' in images:
        doc.image(images['floorplan'], 'map registered to the floor plan with the checks', md_dir)


def _relations_table(doc: _Doc, run: dict) -> None:
    rel = _d(run, 'relations')
    if not rel:
        return
    doc.heading('Relations benchmark (relative pose errors)')
    rows = []
    for name, d in (('all', rel), ('short', rel.get('short')), ('long', rel.get('long'))):
        if not isinstance(d, dict):
            continue
        t, r = d.get('translational_m', {}), d.get('rotational_deg', {})
        t = t if isinstance(t, dict) else {'mean': t}
        r = r if isinstance(r, dict) else {'mean': r}
        rows.append([name, _int(d.get('relations_used', t.get('n'))), _fmt(t.get('mean'), 3),
                     _fmt(t.get('std'), 3), _fmt(r.get('mean'), 2), _fmt(r.get('std'), 2)])
    doc.table(['relations', 'used', 'translation mean [m]', 'std [m]', 'rotation mean [°]',
               'std [°]'], rows, numeric={1, 2, 3, 4, 5})
    if rel.get('unmatched'):
        doc.para(f'{_int(rel.get("unmatched"))} of {_int(rel.get("relations_total"))} relations '
                 'did not match a scan time stamp and were not used.', cls='note')


def _groundtruth_table(doc: _Doc, run: dict) -> None:
    gt = _d(run, 'groundtruth')
    if not gt:
        return
    doc.heading('Ground-truth trajectory errors')
    rows = []
    for metric in ('ate', 'rpe'):
        m = gt.get(metric)
        if not isinstance(m, dict):
            continue
        for part, unit, nd in (('translation_m', 'm', 3), ('rotation_deg', '°', 2)):
            st = m.get(part)
            if isinstance(st, dict):
                rows.append([metric.upper(), f'{part.split("_")[0]} [{unit}]',
                             _fmt(st.get('rmse'), nd), _fmt(st.get('mean'), nd),
                             _fmt(st.get('median'), nd), _fmt(st.get('max'), nd)])
    doc.table(['metric', 'component', 'RMSE', 'mean', 'median', 'max'], rows,
              numeric={2, 3, 4, 5})
    if gt.get('associated') is not None:
        doc.para(f'{_int(gt.get("associated"))} poses associated with the reference.', cls='note')


def _products(doc: _Doc, run: dict) -> None:
    """How the map products were thinned (run.json ``map_products``), so nobody takes the
    point cloud for every return of the log."""
    mp = _d(run, 'map_products')
    if not mp:
        return
    grid, cloud = _d(mp, 'grid'), _d(mp, 'cloud')
    rows = []
    if grid:
        shape = grid.get('shape') or []
        rows.append(['occupancy grid', f"{_int(grid.get('scans_rendered'))} of "
                     f"{_int(grid.get('scans_seen'))} scans ray-cast (every "
                     f"{_int(grid.get('every_k'))}), {_int(grid.get('beams_rendered'))} beams"
                     + (f', {shape[1]} × {shape[0]} cells' if len(shape) == 2 else '')])
    if cloud:
        v, v0 = _num(cloud.get('voxel_m')), _num(cloud.get('requested_voxel_m'))
        text = (f"{_int(cloud.get('points'))} points from {_int(cloud.get('returns'))} returns: "
                f"one point (the centroid of its returns) per {_fmt(v * 100 if v else None, 0)} cm voxel")
        if v and v0 and v > v0:
            text += (f' (the voxel side was doubled from {v0 * 100:.0f} cm to stay within '
                     f"{_int(cloud.get('max_points'))} points)")
        rows.append(['cloud.ply', text])
    if (_num(mp.get('png_cells_per_pixel')) or 0) > 1:
        rows.append(['map.png', f"grid reduced to {_fmt(mp['png_cells_per_pixel'], 2)} cells per "
                     'pixel for the picture (a pixel shows occupied if any of its cells is, '
                     'else free if any is); map.pgm has every cell'])
    if _num(mp.get('dxf_occupied_points')) is not None:
        rows.append(['map.dxf', f"{_int(mp['dxf_occupied_points'])} occupied cells as POINTs "
                     '(layer OCCUPIED)'])
    if rows:
        doc.heading('Map products', 3)
        doc.table(['product', 'what it holds'], rows)


def _details(doc: _Doc, run: dict, images: dict[str, Path], md_dir: Path) -> None:
    doc.heading('Details')
    inp = _d(run, 'input')
    if inp:
        doc.heading('Input log', 3)
        fields = (('path', 'file', str), ('format', 'format', str), ('sha256', 'sha256', str),
                  ('size_bytes', 'size [bytes]', _int), ('scans', 'scans', _int),
                  ('odometry', 'odometry records', _int), ('duration_s', 'duration (m:s)', _duration),
                  ('start_s', 'first stamp [s]', lambda v: _stamp(v)),
                  ('end_s', 'last stamp [s]', lambda v: _stamp(v)),
                  ('path_length_m', 'path length [m]', lambda v: _fmt(v, 1)),
                  ('scan_topic', 'scan topic', str), ('odom_topic', 'odometry topic', str),
                  ('beams', 'beams per scan', _int), ('fov_deg', 'field of view [°]', lambda v: _fmt(v, 1)),
                  ('angular_resolution_deg', 'angular resolution [°]', lambda v: _fmt(v, 3)),
                  ('min_range_m', 'min range [m]', lambda v: _fmt(v, 2)),
                  ('max_range_m', 'max range [m]', lambda v: _fmt(v, 2)),
                  ('reordered', 'records re-ordered', _int),
                  ('skipped_count', 'records skipped', _int))
        unfilled = not _num(inp.get('scans')) and (_num(_d(run, 'counts').get('scans')) or 0) > 0
        hide = {'scans', 'odometry', 'duration_s', 'path_length_m'} if unfilled else set()
        doc.table(['', ''], [[label, f(inp[k])] for k, label, f in fields
                             if inp.get(k) is not None and k not in hide])
        if unfilled:
            doc.para('The log reader did not report its record counts, duration or path length '
                     'for this run; the scan count above is the filter\'s.', cls='note')
    algo = [(label, run[k]) for k, label in (('algorithm', 'algorithm'), ('particles', 'particles'),
                                              ('seed', 'seed'), ('odometry_mode', 'odometry'),
                                              ('tool', 'tool'), ('version', 'version'),
                                              ('created', 'finished'),
                                              ('config_sha256', 'config sha256'))
            if run.get(k) is not None]
    if algo:
        doc.heading('Algorithm', 3)
        doc.table(['', ''], [[k, str(v)] for k, v in algo])
    counts = _d(run, 'counts')
    if counts:
        doc.heading('Counts', 3)
        doc.table(['', 'count'], [[str(k), _fmt(v, 0) if isinstance(v, (int, float)) else str(v)]
                                  for k, v in counts.items()], numeric={1})
    _products(doc, run)
    timings = _d(run, 'timings_s')
    if timings:
        doc.heading('Timings', 3)
        doc.table(['stage', 'seconds'], [[str(k), _fmt(v, 2)] for k, v in timings.items()],
                  numeric={1})
    for name, path in images.items():
        if name in ('map', 'floorplan'):
            continue
        doc.heading({'uncertainty': 'Pose uncertainty and particle diversity'}.get(name, name), 3)
        if name == 'uncertainty':
            doc.para('Top: spread of the particles\' positions [m] — it grows where the scans '
                     'do not constrain the pose. Below: effective number of particles; shaded: '
                     'degenerate stretches where the map leans on odometry.', cls='note')
        doc.image(path, name, md_dir)
    cfg = run.get('config')
    if isinstance(cfg, dict) and cfg:
        doc.heading('Configuration', 3)
        doc.pre(yaml.safe_dump(cfg, sort_keys=False, default_flow_style=False),
                summary='effective configuration (config.yaml)')


# --------------------------------------------------------------------------- entry point

def render_report(run: dict, images: dict[str, Path], md_dir: Path) -> tuple[str, str]:
    """The report as (HTML text, Markdown text); see the module docstring for ``run``'s keys."""
    run = run if isinstance(run, dict) else {}
    inp = _d(run, 'input')
    title = str(run.get('title') or ('Map report: ' + Path(str(inp['path'])).name
                                     if inp.get('path') else 'Map report'))
    doc = _Doc()
    doc.heading(title, 1)
    sub = ' · '.join(str(x) for x in (
        run.get('algorithm') and f'algorithm {run["algorithm"]}',
        run.get('particles') and f'{run["particles"]} particles',
        run.get('created'), run.get('tool') and f'{run["tool"]} {run.get("version", "")}'.strip())
        if x)
    if sub:
        doc.h.append(f'<p class="sub">{html.escape(sub)}</p>')
        doc.m.append(f'{sub}\n')
    _headline(doc, run)
    if 'map' in images:
        doc.heading('The map')
        doc.image(images['map'], 'occupancy map with trajectory and landmarks', md_dir)
    _warnings(doc, run)
    _distance_table(doc, run, images, md_dir)
    _relations_table(doc, run)
    _groundtruth_table(doc, run)
    _details(doc, run, images, md_dir)
    page = ('<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            f'<title>{html.escape(title)}</title><style>{_CSS}</style></head>\n<body>\n'
            + '\n'.join(doc.h) + '\n</body></html>\n')
    return page, '\n'.join(doc.m).lstrip() + '\n'


def write_report(out_dir: Path, run: dict, images: dict[str, Path]) -> tuple[Path, Path]:
    """Write ``report.html`` (self-contained) and ``report.md`` into ``out_dir``.

    Args:
        out_dir: the run folder (existing).
        run: the run summary (``run.json`` content); keys in the module docstring, all optional.
        images: name -> PNG path ('map', 'floorplan', 'uncertainty', others).
    Returns:
        (report.html path, report.md path).
    Raises:
        OutputError: an image cannot be read or a report file cannot be written.
    """
    out_dir = Path(out_dir)
    page, md = render_report(run, {k: Path(v) for k, v in images.items()}, out_dir)
    html_path, md_path = out_dir / 'report.html', out_dir / 'report.md'
    with atomic_open(html_path, 'w') as fh:
        fh.write(page)
    with atomic_open(md_path, 'w') as fh:
        fh.write(md)
    return html_path, md_path
