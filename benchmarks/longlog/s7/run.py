"""Session 7 memory rows: the whole `map` run on Intel x1 and x10 at 5 particles, map.render_every_k=4,
in a fresh child each (bench.longlog.measure_stage, stage map-quiet: no sampler thread in the run, so its forked helpers start; the parent sums the process tree's VmRSS every 0.1 s), serial or (STSOSLAM_PARALLEL=1) --parallel.
Usage: python benchmarks/longlog/s7/run.py 1 10  (appends one JSON line per run to measure_<mode>.jsonl)."""
import json, os, sys, time
from pathlib import Path
from stsoslam_offline.bench import longlog
src = Path('/work/shared/data/intel-lab/intel.orig.bag')
dst = Path('/tmp/ll/intel-x10.bag')
if not dst.exists():
    t = time.perf_counter(); info = longlog.write_repeated_bag(src, dst, 10)
    print('bag', json.dumps(info), time.perf_counter() - t, flush=True)
parallel = os.environ.get('STSOSLAM_PARALLEL') == '1'
ov = ['filter.num_particles=5', 'map.render_every_k=4']
rows = Path(__file__).with_name(f"measure_{'parallel' if parallel else 'serial'}.jsonl")
for n in sys.argv[1:]:
    log = src if n == '1' else dst
    info = longlog.measure_stage('map-quiet', log, Path(f"/tmp/s7ll/{'p' if parallel else 'x'}{n}"), ov)
    keep = {k: info.get(k) for k in ('scans', 'wall_s', 'cpu_s', 'peak_rss_mib', 'peak_source',
                                      'tree_peak_rss_mib', 'stage_peaks_mib', 'timings_s',
                                      'landmarks')}
    keep.update(copies=int(n), mode='parallel' if parallel else 'serial')
    with open(rows, 'a') as f:
        f.write(json.dumps(keep) + '\n')
    print(n, json.dumps(keep), flush=True)
