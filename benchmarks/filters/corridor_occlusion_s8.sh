#!/bin/bash
# the corridor sample at seeds 0-3 with filter.landmark_occlusion on / off: span RMSE of `check`
echo "landmark_occlusion,seed,span_rmse_mm,found"
for occ in true false; do for sd in 0 1 2 3; do
  stsoslam-offline map sample_logs/corridor.clf -o /tmp/cor_${occ}_$sd --force --seed $sd --set filter.landmark_occlusion=$occ > /dev/null 2>&1
  l=$(stsoslam-offline check /tmp/cor_${occ}_$sd --floorplan sample_logs/corridor.floorplan.geojson 2>&1 | tail -1)
  echo "$occ,$sd,$(echo "$l" | grep -o 'RMSE [0-9]*' | cut -d' ' -f2),$(echo "$l" | grep -o '[0-9]*/[0-9]* found' | cut -d' ' -f1)"
done; done
