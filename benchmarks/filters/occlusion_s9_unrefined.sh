#!/bin/bash
# Session 9 (lead): Intel x1 relations error of the refined path (trajectory.tum) and of the
# filter's own path (trajectory_unrefined.tum) of finished default `map` runs, pruning on / off.
# Usage: bash benchmarks/filters/occlusion_s9_unrefined.sh LABEL=RUN_DIR ... > occlusion_s9_unrefined.csv
R=/work/shared/data/intel-lab/intel.relations
echo "label,run,seed,landmarks,refined_all_m,refined_short_m,refined_long_m,unrefined_all_m,unrefined_short_m,unrefined_long_m"
for arg in "$@"; do
  label=${arg%%=*}; d=${arg#*=}
  row="$label,$(basename $d),$(python -c "import json;r=json.load(open('$d/run.json'));print(r['seed'],r['counts']['landmarks'],sep=',')")"
  for t in trajectory.tum trajectory_unrefined.tum; do
    row="$row,$(stsoslam-offline evaluate $d --relations $R --trajectory $t --json | python -c 'import json,sys; d=json.load(sys.stdin); print(*(round(x, 4) for x in (d["translational_m"]["mean"], d["short"]["translational_m"]["mean"], d["long"]["translational_m"]["mean"])), sep=",")')"
  done
  echo "$row"
done
