"""Assemble BENCHMARKS.md from the committed benchmark sections.

Each study writes ``benchmarks/<area>/SECTION.md`` next to its CSV files; this joins
``benchmarks/HEADER.md`` (the summary against the targets) and the sections, in a fixed
order, into ``BENCHMARKS.md``::

    python -m stsoslam_offline.bench.assemble
"""
from __future__ import annotations

import sys
from pathlib import Path

ORDER = ('intel_acceptance', 'intel', 'reading', 'fuzz', 'speed', 'filters', 'paper', 'mismatch', 'frontend', 'mapping',
         'floorplan', 'floorplan_raw_odometry', 'longlog', 'profile')
# further pages of an area, joined after its SECTION.md
EXTRA = {'intel': ('REFINE.md',)}


def assemble(root: Path) -> str:
    bench = root / 'benchmarks'
    parts = [(bench / 'HEADER.md').read_text(encoding='utf-8').rstrip() + '\n']
    names = list(ORDER) + sorted(p.name for p in bench.iterdir()
                                 if p.is_dir() and p.name not in ORDER)
    for name in names:
        for page in ('SECTION.md', *EXTRA.get(name, ())):
            section = bench / name / page
            if section.is_file():
                parts.append(f'\n<!-- from benchmarks/{name}/{page} -->\n'
                             + section.read_text(encoding='utf-8').rstrip() + '\n')
    return '\n'.join(parts)


def main(argv: list[str] | None = None) -> int:
    from stsoslam_offline.atomic import atomic_open
    root = Path(argv[0]) if argv else Path(__file__).resolve().parents[2]
    with atomic_open(root / 'BENCHMARKS.md', 'w') as fh:
        fh.write(assemble(root))
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
