# The ablation the paper deferred (was benchmarks/bench_ablation.py): scout only / +DQN /
# +ICM / +AQR, and a scripted capture spiral for reference, over 5 seeds on fresh fields.
#   nice aqr-fly sweep sweeps/ablation.yaml --out runs/sweeps/ablation
# Converged = the last 1 % of episodes (Table II's 3000-3030), at least 30 episodes.
name: ablation
kind: train
params:
  episodes: 300
grid:
  seed: [0, 1, 2, 3, 4]   # first: a sweep cut short has whole seeds
  arm:
    scout-only: {capture_dqn: false, icm: false, aqr: false}
    +DQN: {capture_dqn: true, icm: false, aqr: false}
    +ICM: {capture_dqn: true, icm: true, aqr: false}
    +AQR: {capture_dqn: true, icm: true, aqr: true}
    spiral: {capture_dqn: false, capture_baseline: spiral, icm: false}
report:
  group_by: [arm]
  baseline: scout-only
  metrics: [converged_detection_rate, converged_mean_aqr, converged_dataset_yield,
            converged_orbits, converged_positives_framed]
  plots:
    - {kind: curve, column: mean_aqr, window: 50, title: "capture AQR per episode"}
    - {kind: bar, metric: converged_mean_aqr}
