"""Session 9 memory and storage rows: the whole `map` run on Intel x1 and x10 at 5 particles,
map.render_every_k=4, as session 7's `s7/run.py` (bench.longlog.measure_stage, stage map-quiet: the
parent sums the process tree's VmRSS every 0.1 s), serial, with extra overrides from the
environment (STSOSLAM_SET='k=v k=v'; the label goes into each row).
Usage: STSOSLAM_SET='filter.landmark_occlusion=true' python benchmarks/longlog/s9/run.py LABEL 1 10
(appends one JSON line per run to measure_serial.jsonl)."""
import json, os, sys, time
from pathlib import Path
from stsoslam_offline.bench import longlog
src = Path('/work/shared/data/intel-lab/intel.orig.bag')
dst = Path('/tmp/ll/intel-x10.bag')
if not dst.exists():
    t = time.perf_counter(); info = longlog.write_repeated_bag(src, dst, 10)
    print('bag', json.dumps(info), time.perf_counter() - t, flush=True)
label = sys.argv[1]
ov = ['filter.num_particles=5', 'map.render_every_k=4'] + os.environ.get('STSOSLAM_SET', '').split()
rows = Path(__file__).with_name('measure_serial.jsonl')
for n in sys.argv[2:]:
    log = src if n == '1' else dst
    info = longlog.measure_stage('map-quiet', log, Path(f'/tmp/s9ll/{label}_x{n}'), ov)
    keep = {k: info.get(k) for k in ('scans', 'wall_s', 'cpu_s', 'peak_rss_mib', 'peak_source',
                                      'tree_peak_rss_mib', 'stage_peaks_mib', 'timings_s',
                                      'landmarks')}
    keep.update(copies=int(n), mode='serial', label=label, overrides=ov)
    with open(rows, 'a') as f:
        f.write(json.dumps(keep) + '\n')
    print(n, json.dumps(keep), flush=True)
