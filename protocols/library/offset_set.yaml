# First experimental set of the thesis: everything fixed except the stimulation offset.
metadata:
  name: offset_set
  version: "1.0"
  reproduces: >-
    Wongviriyawong 2007, sec. 3.4 (first experimental set) and Fig. 4-11 (hopping height and
    frequency against stimulation offset 0-0.18, simulation and experiment).
  description: >-
    Steps the stimulation offset over 0.02, 0.06, 0.10, 0.14 and 0.18 (the span of Fig. 4-11)
    at a fixed normalised gain G_n = 1, delay 20 ms, drop height 1.2 m, 15 s per trial. The
    thesis does not print the gain of this set; G_n = 1 is the cell docs/design/model.md's coupling study
    found stable (its offsets 0.05 and 0.1 are inside this span). Trials are 5 min apart against
    fatigue and potentiation (sec. 3.4), each preceded by a reference twitch; the run aborts when
    one falls below 70 % of the first.
defaults:
  gain: 1.0
  delay_ms: 20.0
  initial_height_m: 1.2
  duration_s: 15.0
  pulse_width_ms: 0.2
abort:
  force_limit_n: 3.0
  fatigue: {min_fraction: 0.7}
steps:
  - {kind: twitch, reference: true, label: fatigue reference}
  - kind: set
    label: stimulation offset
    values:
      offset: [0.02, 0.06, 0.10, 0.14, 0.18]
    between:
      - {kind: rest, duration_s: 300.0}
      - {kind: twitch, reference: true, label: fatigue reference}
