# The field's memory: a scout table trained on fresh random fields (fresh), on plantations
# drawn around the foci that past flights' detections.geojson point to (history:
# aqr-fly train --history), or around the true foci (oracle), flown over 20 held-out
# fields of the same field with its true foci. First make the past flights:
#   python benchmarks/make_field_history.py --field A --flights 3 --out runs/field_history/A
#   python benchmarks/make_field_history.py --field B --flights 3 --out runs/field_history/B
#   nice aqr-fly sweep sweeps/field_memory.yaml --out runs/sweeps/field_memory
name: field_memory
kind: eval
params:
  episodes: 1000
  held_out: 20
  mission: ../missions/demo.yaml
grid:
  field:
    A:
      field_foci: [[70.0, 55.0, 8.0], [85.0, 20.0, 7.0], [35.0, 65.0, 6.0]]
      history: [../runs/field_history/A/flight0, ../runs/field_history/A/flight1,
                ../runs/field_history/A/flight2]
    B:
      field_foci: [[55.0, 40.0, 9.0], [90.0, 65.0, 6.0], [20.0, 50.0, 7.0]]
      history: [../runs/field_history/B/flight0, ../runs/field_history/B/flight1,
                ../runs/field_history/B/flight2]
  prior: [fresh, history, oracle]
  seed: [0, 1, 2]
report:
  group_by: [prior]
  baseline: fresh
  metrics: [prior_positive_share, prior_enrichment, prior_foci_found, prior_corner_cells,
            audc_value-coverage, audc_lawnmower, audc_ratio_value-coverage,
            detection_value-coverage, training_foci]
  plots:
    - {kind: curve, file: detection_curves.csv, column: value-coverage, xlabel: scout step,
       title: "value-coverage route: detected fraction vs scout step"}
    - {kind: curve, file: detection_curves.csv, column: lawnmower, xlabel: scout step,
       title: "lawnmower: detected fraction vs scout step (the same fields)"}
    - {kind: bar, metric: prior_positive_share}
    - {kind: bar, metric: audc_ratio_value-coverage}
