"""Batch inputs: find the logs named by files, folders and manifests (issue 6).

``collect_items(inputs, ...)`` turns the ``batch`` command's INPUTS into one
``BatchItem`` per distinct log, in a stable order:

- a **file** with a log suffix (``.clf``, ``.log``, ``.log.gz``, ``.gz``, ``.bag``,
  ``.mcap``, or whatever ``formats.detect_format`` accepts) is one log;
- a **folder** is searched recursively; a folder holding ``metadata.yaml`` is a
  ROS 2 bag (one log, not searched further);
- a **manifest** (``.csv``, ``.yaml``/``.yml`` other than ``metadata.yaml``) lists
  logs with optional per-log floor plan, relations or ground truth, and config
  overrides. Paths in a manifest are relative to the manifest's folder.

CSV manifest: a header row naming the columns; ``log`` is required, ``floorplan``,
``relations``, ``groundtruth`` and ``config`` are optional. ``config`` holds dotted
``KEY=VALUE`` overrides separated by ``;`` (e.g. ``filter.num_particles=50;filter.seed=3``).

YAML manifest: a list (or a mapping with a ``logs:`` list) whose entries are either a
path or a mapping with the same keys; ``config`` may be a list of ``KEY=VALUE``
strings or a (nested or dotted-key) mapping.

Each run gets a stable folder name: the sanitised stem plus a short hash of the
log's absolute path, so two ``run.bag`` in different folders never collide.
"""
from __future__ import annotations

import csv
import difflib
import hashlib
import io
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from stsoslam_offline.config import SlamConfig, _merge, parse_override, replace
from stsoslam_offline.errors import ConfigError, StsoslamError

# Suffixes of the supported log formats (CONVENTIONS §6); compound ones first.
LOG_SUFFIXES = ('.log.gz', '.clf.gz', '.clf', '.log', '.gz', '.bag', '.mcap')
MANIFEST_SUFFIXES = ('.csv', '.yaml', '.yml')
MANIFEST_KEYS = ('log', 'floorplan', 'relations', 'groundtruth', 'config')
# Archive-like names that end in .gz but are not CARMEN logs.
_NOT_LOGS = ('.tar.gz', '.tgz', '.npz.gz', '.geojson.gz', '.csv.gz')


@dataclass(frozen=True)
class BatchItem:
    """One log of a batch and what goes with it.

    Attributes:
        log: absolute path of the log (file, or ROS 2 bag folder).
        run_name: the output folder's name under the batch root.
        floorplan / relations / groundtruth: optional evaluation inputs.
        overrides: nested config overrides for this log only (``{}``: none).
        origin: where the item came from, for messages (``'manifest.csv:4'``, ``'cli'``).
    """
    log: Path
    run_name: str
    floorplan: Path | None = None
    relations: Path | None = None
    groundtruth: Path | None = None
    overrides: dict = field(default_factory=dict)
    origin: str = 'cli'


def run_name_for(log: Path) -> str:
    """Stable folder name: sanitised stem + 8 hex digits of the absolute path's sha1."""
    absolute = Path(log).expanduser().absolute()
    name = absolute.name
    lower = name.lower()
    for suf in LOG_SUFFIXES:
        if lower.endswith(suf) and len(name) > len(suf):
            name = name[: -len(suf)]
            break
    stem = re.sub(r'[^A-Za-z0-9._-]+', '_', name).strip('._-') or 'log'
    digest = hashlib.sha1(str(absolute).encode('utf-8')).hexdigest()[:8]
    return f'{stem[:48]}-{digest}'


def _detect(path: Path) -> bool:
    """Whether ``path`` (met while searching a folder) is a supported log.

    Folder search goes by the suffixes of the issue (``LOG_SUFFIXES``, plus bare ROS 2
    ``.db3`` files), deliberately narrower than ``formats.detect_format``, which also takes
    ``.txt`` as CARMEN: a campaign folder's ``README.txt`` must not become a failed run.
    A file named on the command line is taken as a log whatever its suffix.
    """
    if path.is_dir():
        return (path / 'metadata.yaml').is_file()
    lower = path.name.lower()
    if lower.startswith('.') or lower.endswith(_NOT_LOGS):
        return False
    return lower.endswith(LOG_SUFFIXES + ('.db3',))


def is_manifest(path: Path) -> bool:
    lower = path.name.lower()
    return path.is_file() and lower.endswith(MANIFEST_SUFFIXES) and lower != 'metadata.yaml'


def find_logs(folder: Path, exclude: Path | None = None) -> list[Path]:
    """Logs under ``folder``, sorted by path; ROS 2 bag folders count as one log.

    Hidden entries and ``exclude`` (the batch's own output root) are skipped.
    """
    out: list[Path] = []
    excl = exclude.resolve() if exclude is not None else None

    def walk(d: Path) -> None:
        try:
            entries = sorted(d.iterdir())
        except OSError as err:
            raise StsoslamError(f'{d}: cannot list the folder: {err.strerror or err}') from err
        for p in entries:
            if p.name.startswith('.'):
                continue
            if excl is not None and p.resolve() == excl:
                continue
            if p.is_dir():
                if (p / 'metadata.yaml').is_file():
                    out.append(p)
                elif not p.name.endswith('.partial'):
                    walk(p)
            elif p.is_file() and _detect(p):
                out.append(p)

    if (folder / 'metadata.yaml').is_file():
        return [folder]
    walk(folder)
    return out


# --------------------------------------------------------------------------- manifests

def _overrides_from(value: Any, where: str) -> dict:
    """A manifest's ``config`` value → nested override mapping."""
    if value is None or value == '':
        return {}
    items: list
    if isinstance(value, str):
        items = [s for s in re.split(r'[;\n]', value) if s.strip()]
    elif isinstance(value, (list, tuple)):
        items = list(value)
    elif isinstance(value, dict):
        out: dict = {}
        for k, v in value.items():
            if isinstance(v, dict):
                out = _merge(out, {str(k): _overrides_from(v, where)})
            else:
                node: Any = v
                for part in reversed(str(k).split('.')):
                    node = {part: node}
                out = _merge(out, node)
        return out
    else:
        raise StsoslamError(f'{where}: config must be KEY=VALUE text, a list or a mapping, '
                            f'got {value!r}')
    out = {}
    for text in items:
        if not isinstance(text, str):
            raise StsoslamError(f'{where}: config entries must be KEY=VALUE strings, got {text!r}')
        try:
            out = _merge(out, parse_override(text.strip()))
        except ConfigError as err:
            raise ConfigError(f'{where}: {err}') from err
    return out


def _resolve(base: Path, value: Any, key: str, where: str) -> Path | None:
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    if not isinstance(value, (str, Path)):
        raise StsoslamError(f'{where}: {key} must be a path, got {value!r}')
    p = Path(str(value).strip()).expanduser()
    return p if p.is_absolute() else base / p


def _entry_to_item(entry: dict, base: Path, where: str, cfg: SlamConfig) -> BatchItem:
    unknown = [k for k in entry if k not in MANIFEST_KEYS]
    if unknown:
        close = difflib.get_close_matches(str(unknown[0]), MANIFEST_KEYS, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ''
        raise StsoslamError(f"{where}: unknown manifest column '{unknown[0]}'{hint} "
                            f"(known: {', '.join(MANIFEST_KEYS)})")
    log = _resolve(base, entry.get('log'), 'log', where)
    if log is None:
        raise StsoslamError(f'{where}: entry has no log')
    overrides = _overrides_from(entry.get('config'), where)
    if overrides:
        try:   # validate now: a typo should fail before hours of mapping, not in the index
            replace(cfg, **overrides)
        except ConfigError as err:
            raise ConfigError(f'{where}: {err}') from err
        except TypeError as err:
            raise ConfigError(f'{where}: bad config override: {err}') from err
    if log.name == 'metadata.yaml':
        log = log.parent
    return BatchItem(log=log.absolute(), run_name=run_name_for(log),
                     floorplan=_resolve(base, entry.get('floorplan'), 'floorplan', where),
                     relations=_resolve(base, entry.get('relations'), 'relations', where),
                     groundtruth=_resolve(base, entry.get('groundtruth'), 'groundtruth', where),
                     overrides=overrides, origin=where)


def read_manifest(path: Path, cfg: SlamConfig) -> list[BatchItem]:
    """Parse a CSV or YAML manifest into items.

    Raises:
        StsoslamError: unreadable or malformed manifest; the message names file and line.
    """
    try:
        text = path.read_text(encoding='utf-8-sig')
    except (OSError, UnicodeDecodeError) as err:
        raise StsoslamError(f'{path}: cannot read the manifest: {getattr(err, "strerror", None) or err}') from err
    base = path.parent
    if path.suffix.lower() == '.csv':
        return _read_csv_manifest(path, text, base, cfg)
    return _read_yaml_manifest(path, text, base, cfg)


def _read_csv_manifest(path: Path, text: str, base: Path, cfg: SlamConfig) -> list[BatchItem]:
    lines = [ln for ln in text.splitlines()]
    reader = csv.reader(io.StringIO(text))
    header: list[str] | None = None
    items: list[BatchItem] = []
    for row in reader:
        line_no = reader.line_num
        raw = lines[line_no - 1] if 0 < line_no <= len(lines) else ''
        if not row or all(not c.strip() for c in row) or raw.lstrip().startswith('#'):
            continue
        if header is None:
            header = [c.strip().lower() for c in row]
            if 'log' not in header:
                raise StsoslamError(f"{path}:{line_no}: the header needs a 'log' column "
                                    f"(optional: {', '.join(MANIFEST_KEYS[1:])}); got {row}")
            continue
        if len(row) > len(header):
            raise StsoslamError(f'{path}:{line_no}: {len(row)} fields but the header has '
                                f'{len(header)}')
        entry = {k: v.strip() for k, v in zip(header, row) if k}
        items.append(_entry_to_item(entry, base, f'{path}:{line_no}', cfg))
    if header is None:
        raise StsoslamError(f'{path}: empty manifest')
    return items


def _read_yaml_manifest(path: Path, text: str, base: Path, cfg: SlamConfig) -> list[BatchItem]:
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, 'problem_mark', None)
        where = f':{mark.line + 1}' if mark is not None else ''
        raise StsoslamError(f'{path}{where}: invalid YAML: {getattr(err, "problem", err)}') from err
    seq_node = node
    if isinstance(data, dict):
        if set(data) != {'logs'}:
            raise StsoslamError(f"{path}: a YAML manifest is a list of logs or a mapping with "
                                f"one key 'logs'; got keys {sorted(map(str, data))}")
        data = data['logs']
        seq_node = next(v for k, v in node.value if k.value == 'logs')
    if not isinstance(data, list):
        raise StsoslamError(f'{path}: a YAML manifest must list logs, got {type(data).__name__}')
    items = []
    for i, entry in enumerate(data):
        line = seq_node.value[i].start_mark.line + 1
        where = f'{path}:{line}'
        if isinstance(entry, str):
            entry = {'log': entry}
        if not isinstance(entry, dict):
            raise StsoslamError(f'{where}: an entry is a path or a mapping with a log key, '
                                f'got {entry!r}')
        items.append(_entry_to_item(entry, base, where, cfg))
    return items


# --------------------------------------------------------------------------- collection

def _stems(name: str) -> list[str]:
    """'intel.orig.bag' → ['intel.orig.bag', 'intel.orig', 'intel'] (candidate base names)."""
    out = [name]
    while '.' in name.strip('.'):
        name = name.rsplit('.', 1)[0]
        out.append(name)
    return out


def relations_for(log: Path, relations_dir: Path) -> tuple[Path | None, Path | None]:
    """The relations file (``<stem>.relations``) or ground truth (``<stem>.tum``) for a log.

    The log name is shortened one suffix at a time (``intel.orig.bag`` → ``intel.orig``
    → ``intel``) and the first existing match wins; relations are preferred.
    """
    for stem in _stems(log.name)[1:] or [log.name]:
        rel = relations_dir / f'{stem}.relations'
        if rel.is_file():
            return rel, None
    for stem in _stems(log.name)[1:] or [log.name]:
        for cand in (f'{stem}.groundtruth.tum', f'{stem}.gt.tum', f'{stem}.tum'):
            gt = relations_dir / cand
            if gt.is_file():
                return None, gt
    return None, None


def collect_items(inputs: list[Path], cfg: SlamConfig, *, floorplan: Path | None = None,
                  relations_dir: Path | None = None, exclude: Path | None = None
                  ) -> list[BatchItem]:
    """Expand INPUTS into one item per distinct log (first mention wins; order kept).

    Args:
        inputs: files, folders and manifests, as the user gave them.
        cfg: the batch's base config (manifest overrides are validated against it).
        floorplan: a floor plan for every log that does not name its own.
        relations_dir: folder searched for ``<stem>.relations`` / ``<stem>.tum``.
        exclude: a folder never searched (the batch's output root).

    Raises:
        StsoslamError: a malformed manifest, an unreadable folder, an input that does not
            exist, or no logs at all.
    """
    if relations_dir is not None and not Path(relations_dir).is_dir():
        raise StsoslamError(f'{relations_dir}: --relations-dir is not a folder')
    raw: list[BatchItem] = []
    for inp in inputs:
        inp = Path(inp).expanduser()
        if not inp.exists():
            raise StsoslamError(f'{inp}: no such file or folder')
        if inp.is_dir():
            found = find_logs(inp, exclude)
            if not found:
                raise StsoslamError(f'{inp}: no logs found (looked for '
                                    f'{", ".join(LOG_SUFFIXES)} and ROS 2 bag folders)')
            raw.extend(BatchItem(log=p.absolute(), run_name=run_name_for(p), origin=str(inp))
                       for p in found)
        elif is_manifest(inp):
            raw.extend(read_manifest(inp, cfg))
        else:
            p = inp.parent if inp.name == 'metadata.yaml' else inp
            raw.append(BatchItem(log=p.absolute(), run_name=run_name_for(p), origin='cli'))
    seen: dict[str, BatchItem] = {}
    for it in raw:
        key = str(it.log.resolve()) if it.log.exists() else str(it.log)
        if key in seen:
            continue
        fp = it.floorplan if it.floorplan is not None else floorplan
        rel, gt = it.relations, it.groundtruth
        if rel is None and gt is None and relations_dir is not None:
            rel, gt = relations_for(it.log, Path(relations_dir))
        seen[key] = BatchItem(log=it.log, run_name=it.run_name, floorplan=fp, relations=rel,
                              groundtruth=gt, overrides=it.overrides, origin=it.origin)
    if not seen:
        raise StsoslamError('batch: no logs to map in ' + ', '.join(map(str, inputs)))
    return list(seen.values())
