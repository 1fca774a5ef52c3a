# Second experimental set of the thesis: everything fixed except the feedback gain.
metadata:
  name: gain_set
  version: "1.0"
  reproduces: >-
    Wongviriyawong 2007, sec. 3.4 (second experimental set) and Fig. 4-10 (hopping height and
    frequency against normalised feedback gain 1-8, simulation and experiment).
  description: >-
    Steps the normalised gain G_n over 1, 2, 4, 6 and 8 (the span of Fig. 4-10) at a fixed
    stimulation offset 0.1 (the offset of the thesis's experimental work loop, Fig. 4-6), delay
    20 ms, drop height 1.2 m, 15 s per trial. Trials are 5 min apart against fatigue and
    potentiation (sec. 3.4), each preceded by a reference twitch; the run aborts when one falls
    below 70 % of the first.
defaults:
  offset: 0.1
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
    label: feedback gain
    values:
      gain: [1.0, 2.0, 4.0, 6.0, 8.0]
    between:
      - {kind: rest, duration_s: 300.0}
      - {kind: twitch, reference: true, label: fatigue reference}
