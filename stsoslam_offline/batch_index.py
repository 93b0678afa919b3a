"""The batch index: ``ROOT/index.csv``, ``ROOT/index.json`` and ``ROOT/index.html``.

One row per log. Every file is written to a temporary name in ROOT and renamed into
place (``mapjob.atomic_write_text``), so a reader never sees half an index.
"""
from __future__ import annotations

import csv
import html
import io
import json
import math
import time
from pathlib import Path

from stsoslam_offline.mapjob import atomic_write_text

# Column order of index.csv (and of the HTML table); rows may hold more keys (JSON keeps all).
COLUMNS = ('log', 'run', 'status', 'reused', 'error', 'duration_s', 'scans', 'updates',
           'landmarks', 'path_length_m', 'checks_found', 'checks_total', 'checks_rmse_mm',
           'relations_trans_m', 'relations_rot_deg', 'groundtruth_ate_m', 'report', 'map')


def _cell(v) -> str:
    if v is None:
        return ''
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return '' if math.isnan(v) else f'{v:.6g}'
    return str(v)


def index_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator='\n')
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in COLUMNS])
    return buf.getvalue()


def _json_safe(v):
    if isinstance(v, float) and (math.isnan(v) or math.isinf(v)):
        return None
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def index_json(rows: list[dict], meta: dict) -> str:
    return json.dumps(_json_safe({**meta, 'rows': rows}), indent=2, default=str) + '\n'


def index_html(rows: list[dict], meta: dict) -> str:
    esc = html.escape
    n_ok = sum(1 for r in rows if r.get('status') == 'ok')
    n_reused = sum(1 for r in rows if r.get('reused'))
    head = ''.join(f'<th>{esc(c)}</th>' for c in COLUMNS if c not in ('report', 'map'))
    body = []
    for r in rows:
        cells = []
        for c in COLUMNS:
            if c in ('report', 'map'):
                continue
            v = _cell(r.get(c))
            cls = ''
            if c == 'status':
                cls = ' class="ok"' if v == 'ok' else ' class="failed"'
            cells.append(f'<td{cls}>{esc(v)}</td>')
        links = []
        if r.get('report'):
            links.append(f'<a href="{esc(r["report"], quote=True)}">report</a>')
        if r.get('map'):
            links.append(f'<a href="{esc(r["map"], quote=True)}"><img src="{esc(r["map"], quote=True)}" '
                         f'alt="map of {esc(str(r.get("run", "")))}" height="80"></a>')
        cells.append(f'<td>{" ".join(links)}</td>')
        body.append('<tr>' + ''.join(cells) + '</tr>')
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>stsoslam-offline batch: {esc(str(meta.get('root', '')))}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; }}
table {{ border-collapse: collapse; font-size: 0.9em; }}
th, td {{ border: 1px solid #bbb; padding: 0.25em 0.5em; vertical-align: middle; }}
th {{ background: #eee; }}
td.ok {{ color: #060; font-weight: bold; }}
td.failed {{ color: #a00; font-weight: bold; }}
</style></head><body>
<h1>Batch index</h1>
<p>{n_ok} of {len(rows)} logs ok, {n_reused} reused from earlier runs; written
{esc(str(meta.get('written', '')))} by stsoslam-offline {esc(str(meta.get('version', '')))}.</p>
<table>
<tr>{head}<th>links</th></tr>
{chr(10).join(body)}
</table>
</body></html>
"""


def write_index(root: Path, rows: list[dict], meta: dict | None = None) -> dict[str, Path]:
    """Write the three index files atomically; returns their paths.

    Raises:
        OutputError: ROOT cannot be written (message names the file).
    """
    from stsoslam_offline import __version__
    root = Path(root)
    meta = {'root': str(root), 'version': __version__,
            'written': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime()), **(meta or {})}
    paths = {'csv': root / 'index.csv', 'json': root / 'index.json', 'html': root / 'index.html'}
    atomic_write_text(paths['csv'], index_csv(rows))
    atomic_write_text(paths['json'], index_json(rows, meta))
    atomic_write_text(paths['html'], index_html(rows, meta))
    return paths
