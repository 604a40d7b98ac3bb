# Table III: a detector trained on each AQR split of the same flights' frames, scored on the
# same held-out fields. First the flights and the splits:
#   nice -n 19 aqr-fly sweep sweeps/table3_flights.yaml --out runs/sweeps/table3_flights
#   python benchmarks/table3_dataset.py runs/sweeps/table3_flights --out runs/table3
#   nice -n 19 aqr-fly sweep sweeps/table3.yaml --out runs/sweeps/table3 --cpus 2
# Equal optimizer steps per split at the same batch: Full (1,626 frames, 102 steps an
# epoch) 3 epochs = 306 steps, each Q4-sized split (406 frames, 26 steps) 12 epochs = 312.
# 256 px wide inputs (the trainer's default is 640 and 30 epochs: not on this CPU).
# Q1-Q3: sweeps/table3_quartiles.yaml (same settings).
name: table3
kind: detector-train
params:
  imgsz: 256
  batch: 16
grid:
  seed: [0, 1, 2]
  split:
    q4: {dataset: ../runs/table3/q4, epochs: 12}
    full: {dataset: ../runs/table3/full, epochs: 3}
    random: {dataset: ../runs/table3/random, epochs: 12}
    q4ns: {dataset: ../runs/table3/q4ns, epochs: 12}   # Q4 ranked by the non-saturating AQR
report:
  group_by: [split]
  baseline: full
  metrics: [ap50, ap50_95, ap50_diseased, ap50_dead, precision, recall, train_frames,
            best_epoch]
  plots:
    - {kind: bar, metric: ap50}
    - {kind: bar, metric: ap50_95}
