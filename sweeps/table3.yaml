# Table III: a detector trained on each AQR split of the same flights' frames, scored on the
# same held-out fields. First the flights and the splits:
#   nice aqr-fly sweep sweeps/table3_flights.yaml --out runs/sweeps/table3_flights
#   python benchmarks/table3_dataset.py runs/sweeps/table3_flights --out runs/table3
#   nice aqr-fly sweep sweeps/table3.yaml --out runs/sweeps/table3
# Small epochs and inputs (CPU, a shared machine): the comparison, not a good detector.
# Q1-Q3: sweeps/table3_quartiles.yaml.
name: table3
kind: detector-train
params:
  epochs: 4
  imgsz: 128
  batch: 4       # the trainer warms up over 100 steps: small batches give the steps
grid:
  seed: [0, 1, 2]
  split:
    q4: {dataset: ../runs/table3/q4}
    full: {dataset: ../runs/table3/full}
    random: {dataset: ../runs/table3/random}
    q4ns: {dataset: ../runs/table3/q4ns}    # Q4 ranked by the non-saturating AQR variant
report:
  group_by: [split]
  baseline: full
  metrics: [ap50, ap50_95, ap50_diseased, ap50_dead, precision, recall, train_frames,
            best_epoch]
  plots:
    - {kind: bar, metric: ap50}
    - {kind: bar, metric: ap50_95}
