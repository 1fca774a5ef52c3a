# The thesis's campaign as one run: the stimulation calibration, then its three experimental sets.
metadata:
  name: thesis_study
  version: "1.0"
  reproduces: >-
    Wongviriyawong 2007, sec. 3.3.2-3.4 and chapter 4: the calibration (Figs. 3-5, 3-6), then the
    initial-height set (Figs. 4-3, 4-8, 4-9), the gain set (Figs. 4-4, 4-10) and the offset set
    (Figs. 4-5, 4-11), with the work loops of Figs. 4-6 and 4-7 taken from their trials.
  description: >-
    One preparation, one run. The stimulation calibration of stimulation_calibration (a twitch,
    tetani at 30-120 pps, an 80 pps amplitude sweep), whose fitted model then predicts every
    trial; a fatigue reference twitch; then the initial-height set (G_n 4, five drop heights
    1.02-1.20 x the landing height, at offset 0.1: the thesis's 0.01 needs more VCM travel than
    the rig's +-3 mm, and a rehearsal ends on vcm_range there), the gain set (G_n 1-8 at offset 0.1) and the offset
    set (offsets 0.02-0.18 at G_n 1), 15 s per trial at delay 20 ms. Trials are 5 min apart, each
    preceded by a reference twitch; the run aborts when one falls below 70 % of the first, or on
    a peak force above 3 N. Edit the sets here; hilctl study runs any protocol of this shape.
defaults:
  delay_ms: 20.0
  duration_s: 15.0
  pulse_width_ms: 0.2
  amplitude_v: 10.0
abort:
  force_limit_n: 3.0
  fatigue: {min_fraction: 0.7}
steps:
  - {kind: twitch, label: nerve contact}
  - {kind: rest, duration_s: 60.0}
  - kind: force_frequency
    label: tetanic fusion
    rates_pps: [30, 50, 70, 100, 110, 120]
    train_s: 0.2
    rest_s: 60.0
  - {kind: rest, duration_s: 120.0}
  - kind: amplitude
    label: amplitude sweep
    amplitudes_v: [1.5, 2, 2.5, 3, 3.5, 4, 4.5, 5, 6, 8, 10]
    rate_pps: 80
    train_s: 0.2
    rest_s: 60.0
  - {kind: rest, duration_s: 300.0}
  - {kind: twitch, reference: true, label: fatigue reference}
  - kind: set
    label: initial height
    gain: 4.0
    offset: 0.1
    values:
      initial_height_m: [1.0098, 1.0395, 1.089, 1.1385, 1.188]
    between: &between
      - {kind: rest, duration_s: 300.0}
      - {kind: twitch, reference: true, label: fatigue reference}
  - {kind: rest, duration_s: 300.0}
  - {kind: twitch, reference: true, label: fatigue reference}
  - kind: set
    label: feedback gain
    offset: 0.1
    initial_height_m: 1.2
    values:
      gain: [1.0, 2.0, 4.0, 6.0, 8.0]
    between: *between
  - {kind: rest, duration_s: 300.0}
  - {kind: twitch, reference: true, label: fatigue reference}
  - kind: set
    label: stimulation offset
    gain: 1.0
    initial_height_m: 1.2
    values:
      offset: [0.02, 0.06, 0.10, 0.14, 0.18]
    between: *between
