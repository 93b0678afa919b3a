import json, os, sys, time
from pathlib import Path
from stsoslam_offline.bench import longlog
src = Path('/work/shared/data/intel-lab/intel.orig.bag')
dst = Path('/tmp/ll/intel-x10.bag')
if not dst.exists():
    t = time.perf_counter(); info = longlog.write_repeated_bag(src, dst, 10)
    print('bag', json.dumps(info), time.perf_counter() - t, flush=True)
ov = ['filter.num_particles=5', 'map.render_every_k=4']
for n in sys.argv[1:]:
    log = src if n == '1' else dst
    info = longlog.measure_stage('map', log, Path(f"/tmp/s6L/ll/{'p' if os.environ.get('STSOSLAM_PARALLEL') == '1' else 'x'}{n}"), ov)
    print(n, json.dumps({k: info.get(k) for k in ('scans','wall_s','cpu_s','peak_rss_mib','peak_source','stage_peaks_mib','timings_s')}), flush=True)
