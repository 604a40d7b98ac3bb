# Does the capture DQN learn when its state can see? capture.state seen (Eq. 2 + framed
# subcells + the scout's detected positives per subcell) vs paper (Eq. 2 unchanged), the
# untrained random capture and the scripted spiral; full system (DQN + ICM + AQR), 5 seeds,
# 1,000 episodes (the seed axis first: a sweep cut short has whole seeds).
#   nice aqr-fly sweep sweeps/capture_state.yaml --out runs/sweeps/capture_state
# early = Table II's episodes 1-200 scaled to the run; converged = the last 1 %, >= 30 episodes.
name: capture_state
kind: train
params:
  episodes: 1000
grid:
  seed: [0, 1, 2, 3, 4]
  capture:
    seen: {capture_state: seen}
    paper: {capture_state: paper}
    random: {capture_dqn: false, icm: false}
    spiral: {capture_dqn: false, capture_baseline: spiral, icm: false}
report:
  group_by: [capture]
  baseline: random
  metrics: [early_mean_aqr, converged_mean_aqr, early_positives_framed,
            converged_positives_framed, converged_dataset_yield]
  plots:
    - {kind: curve, column: mean_aqr, window: 30, title: "mean capture AQR per episode"}
    - {kind: curve, column: positives_framed, window: 30,
       title: "new positives framed per episode"}
    - {kind: bar, metric: converged_mean_aqr}
