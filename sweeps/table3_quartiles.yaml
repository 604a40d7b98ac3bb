# Table III: a detector trained on each AQR split of the same flights' frames, scored on the
# same held-out fields. First the flights and the splits:
#   nice aqr-fly sweep sweeps/table3_flights.yaml --out runs/sweeps/table3_flights
#   python benchmarks/table3_dataset.py runs/sweeps/table3_flights --out runs/table3
#   nice aqr-fly sweep sweeps/table3_quartiles.yaml --out runs/sweeps/table3_quartiles
# Small epochs and inputs (CPU, a shared machine): the comparison, not a good detector.
# Q4, Full, Random: sweeps/table3.yaml (same settings).
name: table3_quartiles
kind: detector-train
params:
  epochs: 4
  imgsz: 128
  batch: 4       # the trainer warms up over 100 steps: small batches give the steps
grid:
  seed: [0, 1, 2]
  split:
    q1: {dataset: ../runs/table3/q1}
    q2: {dataset: ../runs/table3/q2}
    q3: {dataset: ../runs/table3/q3}
report:
  group_by: [split]
  metrics: [ap50, ap50_95, ap50_diseased, ap50_dead, precision, recall, train_frames,
            best_epoch]
  plots:
    - {kind: bar, metric: ap50}
    - {kind: bar, metric: ap50_95}
