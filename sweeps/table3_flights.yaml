# Table III, step 1: the flights that make the dataset (capture + orbit frames, as the demo
# mission flies them) over fresh fields: seeds 0-13 become training fields, 100-103 the
# held-out validation fields (benchmarks/table3_dataset.py assembles and curates them).
#   nice aqr-fly sweep sweeps/table3_flights.yaml --out runs/sweeps/table3_flights
name: table3_flights
kind: fly
params:
  mission: ../missions/demo.yaml
  image_size: 640x360
grid:
  # the held-out fields first: a sweep cut short still has its validation set
  seed: [100, 101, 102, 103, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]
report:
  group_by: []
  metrics: [frames, capture_actions, mean_aqr, mean_orbit_aqr, orbits, detection_rate]
