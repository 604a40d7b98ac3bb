# Table III, the quartiles below Q4, same flights, splits and settings as sweeps/table3.yaml
# (each 406-407 frames, 26 steps an epoch, 12 epochs):
#   nice -n 19 aqr-fly sweep sweeps/table3_quartiles.yaml --out runs/sweeps/table3_quartiles
name: table3_quartiles
kind: detector-train
params:
  imgsz: 256
  batch: 16
  epochs: 12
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
